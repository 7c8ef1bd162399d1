"""Benchmarks: each prints figures measured side by side in one run and asserts nothing.

Run one as ``python -m bench.NAME``."""
