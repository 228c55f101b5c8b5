"""Reproducible experiments and benchmarks: ``python -m sb3_dcrl.benchmark <experiment> [options]``."""
