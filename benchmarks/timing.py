"""Wall-clock timing shared by the benchmarks (run as scripts: this folder is on sys.path)."""

import os
import platform
import time
from pathlib import Path

import numpy as np


def median_time(function, repeats: int):
    """(result of the last call, median wall seconds over ``repeats`` calls)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return result, float(np.median(times))


def cpu_name() -> str:
    """The CPU's model name from /proc/cpuinfo where there is one, else what Python knows of it."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def bfloat16_network() -> bool:
    """Whether the network takes its bfloat16 fast path on this CPU (AMX), as the pipeline decides it."""
    import torch  # here, not at the top: most benchmarks never load the network

    from burstdepth.nets.model import bfloat16_is_fast

    return bfloat16_is_fast(torch.device("cpu"))


def machine_description() -> str:
    """Where a benchmark ran, for its report: architecture, CPU, cores, and whether the network's
    bfloat16 fast path runs (the network's time differs several-fold between the two)."""
    fast = "bfloat16 network (AMX)" if bfloat16_network() else "float32 network (no AMX)"
    return f"{platform.machine()}, {cpu_name()}, {os.cpu_count()} cores, {fast}"
