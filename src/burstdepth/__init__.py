"""burstdepth: depth, camera motion and better photographs from a hand-held burst."""

__version__ = "0.1.0"

from .errors import BurstDepthError, BurstInputError, ReconstructionError
from .io import load_burst, load_intrinsics
from .pipeline import DepthResult, MotionResult, PipelineConfig, estimate_depth, structure_from_small_motion
from .types import Burst, Reconstruction, Tracks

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
    "load_burst",
    "load_intrinsics",
    "structure_from_small_motion",
]
