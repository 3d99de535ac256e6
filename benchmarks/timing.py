"""Wall-clock timing shared by the benchmarks (run as scripts: this folder is on sys.path)."""

import time

import numpy as np


def median_time(function, repeats: int):
    """(result of the last call, median wall seconds over ``repeats`` calls)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return result, float(np.median(times))
