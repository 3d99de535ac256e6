"""burstdepth: depth, camera motion and better photographs from a hand-held burst."""

__version__ = "0.1.0"

import os

# burstdepth runs OpenCV and file-writing threads beside torch's. OpenMP's default active wait keeps torch's
# idle workers spinning on the cores those threads need (a 12-megapixel merge, while the aligned frames are
# written: 26.6 s -> 23.9 s passive). Set before torch is first imported; a user's own setting is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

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
