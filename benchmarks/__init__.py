"""Benchmarks: accuracy and speed against ground truth and baselines, written to docs/.

Run each from the repository root as a module, e.g. ``python -m benchmarks.bench_depth``; common.py holds what
they share, report.py renders their pages from their results (templates/), experiments/ holds code the
pipeline does not run.
"""
