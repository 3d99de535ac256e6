"""burstdepth: depth, camera motion and better photographs from a hand-held burst.

The pipeline's names (estimate_depth and its results) load on first use: ``import burstdepth``
itself stays light, so that the command can set its process-wide options first (burstdepth.__main__).
"""

import importlib

from .errors import BurstDepthError, BurstInputError, ReconstructionError
from .io import load_burst, load_intrinsics
from .types import Burst, Reconstruction, Tracks

__version__ = "0.1.0"

_PIPELINE_NAMES = ("DepthResult", "MotionResult", "PipelineConfig", "estimate_depth", "structure_from_small_motion")
_BATCH_NAMES = ("find_bursts", "run_batch")

__all__ = [
    "Burst",
    "BurstDepthError",
    "BurstInputError",
    "DepthResult",
    "MotionResult",
    "PipelineConfig",
    "Reconstruction",
    "ReconstructionError",
    "Tracks",
    "estimate_depth",
    "find_bursts",
    "load_burst",
    "load_intrinsics",
    "run_batch",
    "structure_from_small_motion",
]


def __getattr__(name: str):
    if name in _PIPELINE_NAMES:
        return getattr(importlib.import_module(".pipeline", __name__), name)
    if name in _BATCH_NAMES:
        return getattr(importlib.import_module(".batch", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_PIPELINE_NAMES, *_BATCH_NAMES})
