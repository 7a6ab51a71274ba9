"""Benchmarks: ``python -m bench [NAME ...]`` runs every ``bench/bench_*.py`` main().

Each module prints its figures and ratios against a baseline measured in the same run (the
machine is shared and noisy: absolute numbers are for reading, never pass/fail).
"""
