"""The pipeline: calls the stages in order and times them, nothing else."""

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

from .stages.bundle_adjust import BundleAdjustConfig, bundle_adjust
from .stages.track import TrackConfig, track
from .types import Burst, Reconstruction, Tracks


@dataclass(frozen=True)
class PipelineConfig:
    track: TrackConfig = field(default_factory=TrackConfig)
    bundle_adjust: BundleAdjustConfig = field(default_factory=BundleAdjustConfig)


@dataclass(frozen=True)
class MotionResult:
    """Structure from small motion: tracks, cameras, sparse points, seconds per stage."""

    tracks: Tracks
    reconstruction: Reconstruction
    timings_s: dict[str, float]


@contextmanager
def _timed(timings_s: dict[str, float], stage: str):
    start = time.perf_counter()
    yield
    timings_s[stage] = time.perf_counter() - start


def structure_from_small_motion(burst: Burst, config: PipelineConfig = PipelineConfig()) -> MotionResult:
    """Camera motion and sparse structure of a burst (paper Sec. 2.1).

    Raises:
        ReconstructionError: the burst has too little texture or motion.
    """
    timings_s: dict[str, float] = {}
    with _timed(timings_s, "track"):
        tracks = track(burst, config.track)
    with _timed(timings_s, "bundle_adjust"):
        reconstruction = bundle_adjust(tracks, burst.K, config.bundle_adjust)
    return MotionResult(tracks, reconstruction, timings_s)
