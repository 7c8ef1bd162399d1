"""Experiments beside the product: ``python -m experiments.NAME`` from the repository root."""
