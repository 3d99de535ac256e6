"""Self-calibration of the focal length and radial distortion from the tracks (Ha et al. 2016 calibrate too).

Small hand-held motion turns the camera by a fraction of a degree, and a wrong
focal length cannot explain both the rotational and the translational image
motion at once: the bundle adjustment's reprojection error is smallest at the
true focal length (docs/calibration.md).
The focal length (fx and fy scaled together, principal point kept) is found by a
golden-section search on its logarithm, each candidate scored by the robust
reprojection RMS of a bundle adjustment of a fixed subset of the tracks without
outlier rounds, so that every candidate is judged on the same observations.

Radial distortion (k1, k2) is estimated inside the bundle adjustment, started
from this focal length (motion.bundle_adjust.bundle_adjust_lens); the tracks are
then carried into the pinhole image (undistorted_tracks).
"""

from dataclasses import dataclass, replace

import numpy as np

from ..errors import ReconstructionError
from ..geometry.distortion import Distortion, undistort_pixels
from ..types import Tracks
from .bundle_adjust import BundleAdjustConfig, bundle_adjust

_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0
_SEARCH_RANGE = (0.6, 1.6)  # focal lengths searched, times the starting one
_TOLERANCE = 0.002  # stop when the bracket is narrower than this (relative)
_SCORING_TRACKS = 400  # tracks the candidates are scored on (a fixed random subset) ...
_SCORING_SEED = 0  # ... drawn with this seed


@dataclass(frozen=True)
class FocalCalibration:
    """The calibrated K (3, 3), the focal lengths tried (px) and their reprojection RMS (px)."""

    K: np.ndarray
    tried_px: tuple[float, ...]
    rms_px: tuple[float, ...]


def calibrate_focal(tracks: Tracks, K: np.ndarray,
                    bundle_adjust_config: BundleAdjustConfig = BundleAdjustConfig()) -> FocalCalibration:
    """The focal length that the tracks fit best, starting from K's.

    Raises:
        ReconstructionError: no candidate focal length gives a reconstruction (the bundle adjustment's reason).
    """
    sample = _scoring_sample(tracks, _SCORING_TRACKS, _SCORING_SEED)
    scoring = replace(bundle_adjust_config, outlier_rounds=0)
    tried, scores, failures = [], [], []

    def score(log_scale: float) -> float:
        candidate = np.array(K, np.float64)
        candidate[0, 0] *= np.exp(log_scale)
        candidate[1, 1] *= np.exp(log_scale)
        try:
            rms = bundle_adjust(sample, candidate, scoring).reprojection_rms_px
        except ReconstructionError as error:
            rms = np.inf
            failures.append(error)
        tried.append(float(candidate[0, 0]))
        scores.append(float(rms))
        return rms

    low, high = np.log(_SEARCH_RANGE[0]), np.log(_SEARCH_RANGE[1])
    inner_low, inner_high = high - _GOLDEN * (high - low), low + _GOLDEN * (high - low)
    score_low, score_high = score(inner_low), score(inner_high)
    while high - low > _TOLERANCE:
        if score_low <= score_high:
            high, inner_high, score_high = inner_high, inner_low, score_low
            inner_low = high - _GOLDEN * (high - low)
            score_low = score(inner_low)
        else:
            low, inner_low, score_low = inner_low, inner_high, score_high
            inner_high = low + _GOLDEN * (high - low)
            score_high = score(inner_high)
    if not np.isfinite(min(scores)):
        raise failures[-1]  # every candidate failed alike (e.g. the camera did not move): the reason is the solver's
    best = int(np.argmin(scores))
    calibrated = np.array(K, np.float64)
    calibrated[0, 0] *= tried[best] / K[0, 0]
    calibrated[1, 1] *= tried[best] / K[0, 0]
    return FocalCalibration(calibrated, tuple(tried), tuple(scores))


def _scoring_sample(tracks: Tracks, n_tracks: int, seed: int) -> Tracks:
    """A fixed random subset of the tracks."""
    subset = np.sort(np.random.default_rng(seed).permutation(tracks.n_points)[:n_tracks])
    return Tracks(tracks.xy[:, subset], tracks.visible[:, subset], tracks.reference)


def undistorted_tracks(tracks: Tracks, K: np.ndarray, distortion: Distortion) -> Tracks:
    """The tracks with their positions in the pinhole image (geometry.distortion)."""
    return Tracks(undistort_pixels(K, distortion, tracks.xy), tracks.visible, tracks.reference)
