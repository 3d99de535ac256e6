"""The pipeline: calls the stages in order and times them, nothing else."""

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Literal, get_args

import numpy as np

from .stages.bundle_adjust import BundleAdjustConfig, bundle_adjust
from .stages.init_depth import InitialDepth, InitialDepthConfig, propagate, sparse_points
from .stages.track import TrackConfig, track
from .types import Burst, Reconstruction, Tracks

Method = Literal["propagation"]
METHODS: tuple[str, ...] = get_args(Method)  # the first is the default


@dataclass(frozen=True)
class PipelineConfig:
    track: TrackConfig = field(default_factory=TrackConfig)
    bundle_adjust: BundleAdjustConfig = field(default_factory=BundleAdjustConfig)
    initial_depth: InitialDepthConfig = field(default_factory=InitialDepthConfig)


@dataclass(frozen=True)
class MotionResult:
    """Structure from small motion: tracks, cameras, sparse points, seconds per stage."""

    tracks: Tracks
    reconstruction: Reconstruction
    timings_s: dict[str, float]


@dataclass(frozen=True)
class DepthResult:
    """Depth of the reference view and everything it was computed from.

    Attributes:
        motion: tracks and cameras.
        initial: the propagated initial depth and its sparse points.
        inverse_depth: (H, W) float32 final inverse depth, gauge of the reconstruction.
        confidence: (H, W) float32 in [0, 1], or None where the method gives none.
        method: which method made ``inverse_depth``.
        timings_s: seconds per stage, in the order run.
    """

    motion: MotionResult
    initial: InitialDepth
    inverse_depth: np.ndarray
    confidence: np.ndarray | None
    method: Method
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


def estimate_depth(
    burst: Burst,
    config: PipelineConfig = PipelineConfig(),
    method: Method = "propagation",
    progress: Callable[[str], None] = lambda stage: None,
) -> DepthResult:
    """Depth of the reference view: structure from small motion, then the dense stages.

    Args:
        burst: the frames and intrinsics.
        config: settings of every stage.
        method: "propagation" stops after the colour-guided propagation of the
            sparse points (the Im et al. 2015 baseline).
        progress: called with a short description before each stage.

    Raises:
        ReconstructionError: too little texture or motion.
    """
    progress("tracking features and adjusting the cameras")
    motion = structure_from_small_motion(burst, config)
    timings_s = dict(motion.timings_s)
    progress("triangulating depth samples and propagating them")
    with _timed(timings_s, "sample_depths"):
        points, n_tracks = sparse_points(burst, motion.reconstruction, config.initial_depth, config.track.equalization)
    with _timed(timings_s, "propagate"):
        dense = propagate(burst.images[burst.reference], points.xy, points.inverse_depth, config.initial_depth.propagation)
    initial = InitialDepth(dense, points, n_tracks)
    return DepthResult(motion, initial, initial.inverse_depth, None, method, timings_s)
