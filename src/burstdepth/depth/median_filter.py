"""Colour-guided weighted median of an inverse-depth map, to put its steps on the reference's colour edges.

The weighted median of w at pixel p is the value m minimising sum_q k_pq |w_q - m| over a window, with an
edge-aware kernel k that is large where q has p's colour. It is computed in constant time per pixel in the
manner of Ma et al. ("Constant time weighted median filtering for stereo matching and beyond", ICCV 2013):
the window's weighted share of pixels with log w below each of a set of levels is the guided filter (He et
al., 2013) of that level's indicator image, and the median is where that share crosses one half.

**Beyond** the paper. Propagation places a depth step where its colour-guided smoothness lets it, and
without sparse points beside the step (their KLT windows straddle it and most are dropped) that is often
several pixels off; the median moves the step onto the colour edge that the surface's own colour ends at
(docs/init_depth.md, variant "no median"; docs/findings.md).
"""

from dataclasses import dataclass

import cv2
import numpy as np

RADIUS_SHARE = 0.022  # window radius of the guided filter over the image's long side (14 px at 640)
_EPSILON = 1e-4  # regularisation of the guided filter, squared colour units ([0, 1] RGB)
LEVELS = 24  # levels of log w between its 0.1st and 99.9th percentiles
_SUBSAMPLE = 2  # reduction of the guided filter's linear models (ColourGuidedFilter)


@dataclass(frozen=True)
class MedianConfig:
    iterations: int = 2  # passes of the median (0: none)

    def __post_init__(self):
        if self.iterations < 0:
            raise ValueError(f"the median's iterations must be at least 0, got {self.iterations}")


class ColourGuidedFilter:
    """He et al.'s guided filter with a colour guide: q = mean_window(a)^T I + mean_window(b), per pixel.

    With ``subsample`` s > 1 it is their fast form: the linear models a, b come from the guide and the input
    reduced s times (window radius r / s there) and are upsampled bilinearly before they meet the full guide.

    Args:
        guide: (H, W, 3) float32 RGB in [0, 1].
        radius_px: the window is (2 r + 1)^2 px of the full guide.
        epsilon: regularisation of each window's linear model, squared colour units; colour edges of a
            contrast well above sqrt(epsilon) are kept, weaker ones smoothed over.
        subsample: integer reduction for the linear models.
    """

    def __init__(self, guide: np.ndarray, radius_px: int, epsilon: float, subsample: int = 1):
        height, width = guide.shape[:2]
        self._full_size = (width, height)
        self._size = (max(width // subsample, 1), max(height // subsample, 1))
        radius = max(round(radius_px / subsample), 1)
        self._window = (2 * radius + 1, 2 * radius + 1)
        self._full_guide = [np.ascontiguousarray(guide[..., c], dtype=np.float32) for c in range(3)]
        self._guide = [self._reduce(channel) for channel in self._full_guide]
        self._mean = [self._box(channel) for channel in self._guide]
        eps = np.float32(epsilon)

        def covariance(i, j):  # of the guide's channels i and j over each window, regularised
            return self._box(self._guide[i] * self._guide[j]) - self._mean[i] * self._mean[j] + (eps if i == j else 0)

        s00, s01, s02, s11, s12, s22 = (covariance(i, j) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))
        # its inverse by cofactors (symmetric 3x3 per pixel; np.linalg.inv takes ten times as long)
        i00, i01, i02 = s11 * s22 - s12 * s12, s02 * s12 - s01 * s22, s01 * s12 - s02 * s11
        i11, i12, i22 = s00 * s22 - s02 * s02, s01 * s02 - s00 * s12, s00 * s11 - s01 * s01
        determinant = s00 * i00 + s01 * i01 + s02 * i02
        self._inverse = [[x / determinant for x in row] for row in ((i00, i01, i02), (i01, i11, i12), (i02, i12, i22))]

    def _reduce(self, image: np.ndarray) -> np.ndarray:
        if self._size == self._full_size:
            return image
        return cv2.resize(image, self._size, interpolation=cv2.INTER_AREA)

    def _enlarge(self, image: np.ndarray) -> np.ndarray:
        if self._size == self._full_size:
            return image
        return cv2.resize(image, self._full_size, interpolation=cv2.INTER_LINEAR)

    def _box(self, image: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(image, cv2.CV_32F, self._window, borderType=cv2.BORDER_REFLECT)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """(H, W) float32: ``image`` (H, W) float32 filtered."""
        reduced = self._reduce(image)
        mean = self._box(reduced)
        covariance = [self._box(channel * reduced) - channel_mean * mean
                      for channel, channel_mean in zip(self._guide, self._mean)]
        slope = [sum(self._inverse[i][j] * covariance[j] for j in range(3)) for i in range(3)]
        offset = mean - sum(a * channel_mean for a, channel_mean in zip(slope, self._mean))
        return (sum(self._enlarge(self._box(a)) * channel for a, channel in zip(slope, self._full_guide))
                + self._enlarge(self._box(offset)))


def weighted_median(inverse_depth: np.ndarray, reference: np.ndarray,
                    config: MedianConfig = MedianConfig()) -> np.ndarray:
    """The colour-guided weighted median of a positive inverse-depth map, ``config.iterations`` times over.

    A pixel whose median falls in the level interval of its own value keeps its value; elsewhere it takes
    the median, interpolated linearly within the interval where the weighted share crosses one half. So a
    smooth surface moves by at most about one interval (the range of log w over LEVELS), a step by as
    far as the colours say.

    Args:
        inverse_depth: (H, W) float32; pixels that are not positive and finite (unknown) are left as they are
            and count as the smallest known value.
        reference: (H, W, 3) float32 RGB in [0, 1], the guide.
        config: window, regularisation, levels and passes.

    Returns:
        (H, W) float32 inverse depth.
    """
    known = np.isfinite(inverse_depth) & (inverse_depth > 0)
    if not known.any():
        return inverse_depth
    radius_px = round(RADIUS_SHARE * max(inverse_depth.shape))
    if radius_px < 1 or config.iterations < 1:
        return inverse_depth
    guided = ColourGuidedFilter(reference, radius_px, _EPSILON, _SUBSAMPLE)
    filtered = np.where(known, inverse_depth, inverse_depth[known].min()).astype(np.float32)
    for _ in range(config.iterations):
        filtered = _median_pass(filtered, guided, LEVELS)
    return np.where(known, filtered, inverse_depth).astype(np.float32)


def _median_pass(inverse_depth: np.ndarray, guided: ColourGuidedFilter, n_levels: int) -> np.ndarray:
    """One pass of weighted_median: (H, W) float32 in and out."""
    log_w = np.log(inverse_depth.astype(np.float32)).ravel()
    low, high = np.percentile(log_w, [0.1, 99.9])
    if not high > low:
        return inverse_depth  # flat: nothing to move
    levels = np.linspace(low, high, n_levels + 1, dtype=np.float32)
    own_interval = np.clip(np.searchsorted(levels, log_w) - 1, 0, n_levels - 1)
    median = np.full_like(log_w, high)
    median_interval = np.full(log_w.shape, n_levels - 1)
    found = np.zeros(log_w.shape, bool)
    share_below = np.zeros_like(log_w)  # weighted share of each window below the previous level
    for k in range(1, n_levels):
        share = guided((log_w <= levels[k]).astype(np.float32).reshape(inverse_depth.shape)).ravel()
        crossing = np.flatnonzero(~found & (share >= 0.5))
        below, at = share_below[crossing], share[crossing]
        fraction = np.clip((0.5 - below) / np.maximum(at - below, 1e-6), 0.0, 1.0)
        median[crossing] = levels[k - 1] + fraction * (levels[k] - levels[k - 1])
        median_interval[crossing] = k - 1
        found[crossing] = True
        share_below = share
    moved = median_interval != own_interval
    return np.where(moved, np.exp(median), inverse_depth.ravel()).reshape(inverse_depth.shape).astype(np.float32)
