"""burstdepth: depth, camera motion and better photographs from a hand-held burst."""

__version__ = "0.1.0"

from .errors import BurstDepthError, BurstInputError, ReconstructionError
from .io import load_burst, load_intrinsics
from .pipeline import MotionResult, PipelineConfig, structure_from_small_motion
from .types import Burst, Reconstruction, Tracks

__all__ = [
    "Burst",
    "BurstDepthError",
    "BurstInputError",
    "MotionResult",
    "PipelineConfig",
    "Reconstruction",
    "ReconstructionError",
    "Tracks",
    "load_burst",
    "load_intrinsics",
    "structure_from_small_motion",
]
