"""Reproducible benchmark runs (DESIGN.md §2)."""
