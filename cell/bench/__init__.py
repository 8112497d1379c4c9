"""Benchmarks behind ``layup bench``."""
