"""What tests and benchmarks share (the repository's development kit; not installed with the package)."""
