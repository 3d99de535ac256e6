"""The initial depth's sparse points: the bundle-adjusted tracks and the grid samples, less those that disagree
with their neighbours; the pipeline then propagates them (depth.propagation) and takes the result's weighted
median (depth.median_filter).
"""

from dataclasses import dataclass

import numpy as np

from ..errors import ReconstructionError
from ..types import Burst, Reconstruction, SparseDepth
from .median_filter import MedianConfig
from .point_filters import agree_with_neighbours
from .propagation import PropagationConfig
from .samples import SAMPLE_SPACING_PX, SampleConfig, triangulate_samples


@dataclass(frozen=True)
class InitialDepthConfig:
    samples: SampleConfig = SampleConfig()
    propagation: PropagationConfig = PropagationConfig()
    use_samples: bool = True  # False: propagate the bundle-adjusted tracks alone, as the paper
    # with the grid samples, points whose inverse depth differs by more than this share from what the propagation
    # of the other points gives at them are dropped (beyond; point_filters.agree_with_neighbours; 0: keep all)
    max_disagreement: float = 0.1
    # the propagated depth's colour-guided weighted median (beyond; depth.median_filter; iterations=0: off)
    median: MedianConfig = MedianConfig()

    def __post_init__(self):
        if not self.max_disagreement >= 0:
            raise ValueError(f"max_disagreement must be at least 0, got {self.max_disagreement}")


@dataclass(frozen=True)
class InitialDepth:
    """The dense initial inverse depth and the sparse points it was propagated from.

    Attributes:
        inverse_depth: (H, W) float32, gauge of the reconstruction.
        points: the sparse points (tracks first, then grid samples).
        n_tracks: how many of the points are bundle-adjusted tracks.
    """

    inverse_depth: np.ndarray
    points: SparseDepth
    n_tracks: int


def sparse_points(
    burst: Burst, reconstruction: Reconstruction, config: InitialDepthConfig = InitialDepthConfig(),
    equalization: str = "global",
) -> tuple[SparseDepth, int]:
    """The points to propagate: the tracks in front of the camera, then the grid samples unless disabled;
    with the samples, less the points that disagree with the others (``max_disagreement``; the tracks alone
    are too sparse to predict one another).

    Args:
        burst: the frames (F, H, W, 3) and K.
        reconstruction: the bundle-adjusted cameras and tracks.
        config: which points, and the cross-check's settings.
        equalization: of the samples' tracking copies, as motion.track's.

    Returns:
        The points and how many of them (the first) are bundle-adjusted tracks.

    Raises:
        ReconstructionError: no point with a positive inverse depth.
    """
    in_front = reconstruction.inverse_depth > 0
    xy = [reconstruction.reference_xy[in_front]]
    values = [reconstruction.inverse_depth[in_front]]
    rms = [np.zeros(int(in_front.sum()))]
    if config.use_samples:
        samples = triangulate_samples(burst, reconstruction, config.samples, equalization)
        xy.append(samples.xy)
        values.append(samples.inverse_depth)
        rms.append(samples.rms_px)
    points = SparseDepth(np.concatenate(xy), np.concatenate(values), np.concatenate(rms))
    if len(points.xy) == 0:
        raise ReconstructionError("no sparse point lies in front of the camera: the camera motion is unreliable")
    n_tracks = int(in_front.sum())
    if config.use_samples and config.max_disagreement > 0:
        keep = agree_with_neighbours(burst.frame(burst.reference), points, SAMPLE_SPACING_PX,
                                     config.max_disagreement, config.propagation)
        points = SparseDepth(points.xy[keep], points.inverse_depth[keep], points.rms_px[keep])
        n_tracks = int(keep[:n_tracks].sum())
    return points, n_tracks
