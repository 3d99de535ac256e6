"""Benchmarks: accuracy and speed against ground truth and baselines, written to docs/.

Run each from the repository root as a module, e.g. ``python -m benchmarks.bench_depth``; common.py holds what
they share, report.py renders their pages from their results (templates/), experiments/ holds code the
pipeline does not run.
"""

import os

# the benchmarks time the library in their own process: with OpenMP's wait policy of the command
# (burstdepth.__main__), set before anything loads torch
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
