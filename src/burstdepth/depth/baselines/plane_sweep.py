"""Plane-sweep depth, the Ha et al. 2016 baseline (DfUSMC, "High-quality depth from uncalibrated small motion clip").

For every label, a fronto-parallel plane of inverse depth w_l, each de-rotated
frame is warped into the reference by the plane's homography
``K (I + w_l t'_i e3^T) K^-1`` (bicubic) and the cost of a reference pixel is the
variance across all frames of its colour plus lambda times the variance of
its grey-level gradient,

    C(p, l) = sum_c Var_i I_i,c(p') + lambda * (Var_i gx_i(p') + Var_i gy_i(p')),

box-filtered over 3x3 pixels. The label of least cost wins (winner takes all,
no sub-label interpolation). The confidence of a pixel at its winning label is
``1 - sum_c Var_c / Mean_c``; the least confident share of the pixels is
discarded and an edge-aware refinement fills them in from the rest.

As in the DfUSMC code: lambda = 3, gradients by central differences, the cost
of colours in [0, 1], 10 % of the pixels discarded, a working scale of 0.5 with
64 labels by default (its paper: scale 1 with 256 labels). Differences, each
meant to keep the baseline as good as its description allows:

- the labels span the bundle-adjusted tracks' inverse depths (1st to 99th
  percentile) widened by 10 % on each side, where DfUSMC sweeps from infinity
  to 1.1 times the nearest track; the range is then no wider than the scene;
- samples that fall outside a frame take the value of its nearest border
  pixel (DfUSMC's remap counts them as black);
- the refinement is the colour-guided solve of depth.propagation with the
  kept pixels as data, in place of Yang's tree-based upsampling. Like the tree
  filter it smooths the kept pixels too, not only the discarded ones, with a
  light data weight (REFINEMENT; docs/findings.md).
"""

from dataclasses import dataclass

import cv2
import numpy as np

from ...errors import ReconstructionError
from ...geometry.camera import scaled_intrinsics
from ..derotate import DerotatedBurst
from ..propagation import PropagationConfig, propagate

MAX_LABELS = 1024  # four times DfUSMC's paper's: beyond that a sweep only takes longer
GRADIENT_WEIGHT = 3.0  # lambda
COST_WINDOW_PX = 3  # box filter of the cost
DISCARD_SHARE = 0.1  # the least confident share of the pixels is filled in by the refinement
# an edge-aware smoothing filter in the role of DfUSMC's tree upsampling (see the module docstring)
REFINEMENT = PropagationConfig(data_weight=0.1, smoothness_weight=10.0, colour_sigma=0.1)


@dataclass(frozen=True)
class PlaneSweepConfig:
    labels: int = 64  # planes between the near and far end of the range (DfUSMC's paper: 256), at most MAX_LABELS
    scale: float = 0.5  # working scale of the sweep (DfUSMC's paper: 1.0)
    range_margin: float = 0.1  # the tracks' inverse-depth range is widened by this fraction on each side
    range_percentile: float = 1.0  # ... after dropping this percentage of tracks at each end

    def __post_init__(self):
        if not 2 <= self.labels <= MAX_LABELS:
            raise ValueError(f"a plane sweep takes 2 to {MAX_LABELS} labels, got {self.labels}")
        if not 0.0 < self.scale <= 1.0:
            raise ValueError(f"the plane-sweep scale must be in (0, 1], got {self.scale}")
        if not (self.range_margin >= 0 and 0 <= self.range_percentile < 50):
            raise ValueError(f"the plane sweep's range margin must be at least 0 and its percentile in [0, 50), "
                             f"got {self.range_margin} and {self.range_percentile}")


@dataclass(frozen=True)
class SweptDepth:
    """The winner-takes-all result at the working scale.

    Attributes:
        labels: (L,) float64 inverse depths of the planes, increasing.
        winner: (h, w) float32 inverse depth of the least-cost plane.
        confidence: (h, w) float32 DfUSMC's confidence ``1 - sum_c Var_c / Mean_c`` at the winner (at most 1,
            except where bicubic undershoot leaves a mean below zero).
        kept: (h, w) bool, the pixels the refinement keeps (the confident ones).
    """

    labels: np.ndarray
    winner: np.ndarray
    confidence: np.ndarray
    kept: np.ndarray


def sweep_labels(track_inverse_depth: np.ndarray, config: PlaneSweepConfig = PlaneSweepConfig()) -> np.ndarray:
    """(L,) inverse depths of the planes, evenly spaced over the tracks' range (see the module docstring).

    Raises:
        ReconstructionError: no track in front of the camera.
    """
    in_front = track_inverse_depth[track_inverse_depth > 0]
    if len(in_front) == 0:
        raise ReconstructionError("no track lies in front of the camera: nothing bounds the plane sweep")
    near_w, far_w = (np.percentile(in_front, [100 - config.range_percentile, config.range_percentile]))
    return np.linspace(far_w / (1.0 + config.range_margin), near_w * (1.0 + config.range_margin), config.labels)


def plane_homography(K: np.ndarray, translation: np.ndarray, inverse_depth: float) -> np.ndarray:
    """(3, 3) homography from reference pixels to pixels of a de-rotated frame, for a fronto-parallel plane.

    ``K (I + w t' e3^T) K^-1``: the same mapping as geometry.flow_depth's exact transform at a constant w.
    """
    lift = np.eye(3)
    lift[:, 2] += inverse_depth * np.asarray(translation, np.float64)
    return K @ lift @ np.linalg.inv(K)


def _working_frames(derotated: DerotatedBurst, scale: float) -> list[np.ndarray]:
    """Per frame at the working scale: RGB and grey stacked, (h, w, 4) float32."""
    frames = []
    for image in derotated.images:
        if scale != 1.0:
            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        frames.append(np.dstack([image, cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)]).astype(np.float32))
    return frames


def _gradients(grey: np.ndarray) -> np.ndarray:
    """Central-difference gradients (gx, gy) of a grey image (h, w), (h, w, 2) float32."""
    kernel = np.array([[-0.5, 0.0, 0.5]], np.float32)
    return cv2.merge([cv2.filter2D(grey, cv2.CV_32F, kernel, borderType=cv2.BORDER_REPLICATE),
                      cv2.filter2D(grey, cv2.CV_32F, kernel.T, borderType=cv2.BORDER_REPLICATE)])


def sweep(derotated: DerotatedBurst, K: np.ndarray, labels: np.ndarray,
          config: PlaneSweepConfig = PlaneSweepConfig()) -> SweptDepth:
    """Winner-takes-all plane sweep over all frames (see the module docstring).

    The gradients are taken of the warped grey image (DfUSMC warps the
    gradient images; for these near-identity homographies the two agree and
    one 4-channel warp per frame and plane is half the work).

    Args:
        derotated: the de-rotated frames and their translations t'_i.
        K: (3, 3) intrinsics of the full-resolution frames.
        labels: (L,) inverse depths of the planes (:func:`sweep_labels`).
        config: settings.

    Returns:
        The winning inverse depth and its confidence at the working scale.
    """
    frames = _working_frames(derotated, config.scale)
    height, width = frames[0].shape[:2]
    K_work = scaled_intrinsics(K, config.scale)
    others = [i for i in range(len(frames)) if i != derotated.reference]
    n_frames = np.float32(len(frames))
    reference = frames[derotated.reference]
    reference_gradient = _gradients(np.ascontiguousarray(reference[..., 3]))
    cubic = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP
    best_cost = np.full((height, width), np.inf, np.float32)
    winner = np.zeros((height, width), np.int32)
    confidence = np.zeros((height, width), np.float32)
    for label, w in enumerate(labels):
        # sums over the frames: colour + grey (h, w, 4), gradients (h, w, 2)
        colour_sum, colour_squares = reference.copy(), reference**2
        gradient_sum, gradient_squares = reference_gradient.copy(), reference_gradient**2
        for i in others:
            H = plane_homography(K_work, derotated.translations[i], w)
            warped = cv2.warpPerspective(frames[i], H, (width, height), flags=cubic, borderMode=cv2.BORDER_REPLICATE)
            gradient = _gradients(cv2.extractChannel(warped, 3))
            cv2.accumulate(warped, colour_sum)
            cv2.accumulateSquare(warped, colour_squares)
            cv2.accumulate(gradient, gradient_sum)
            cv2.accumulateSquare(gradient, gradient_squares)
        colour_mean = colour_sum[..., :3] / n_frames
        colour_variance = np.maximum(colour_squares[..., :3] / n_frames - colour_mean**2, 0.0)
        gradient_variance = np.maximum(gradient_squares / n_frames - (gradient_sum / n_frames)**2, 0.0)
        cost = colour_variance.sum(axis=-1) + GRADIENT_WEIGHT * gradient_variance.sum(axis=-1)
        cost = cv2.blur(cost, (COST_WINDOW_PX, COST_WINDOW_PX), borderType=cv2.BORDER_REPLICATE)
        better = cost < best_cost
        best_cost[better] = cost[better]
        winner[better] = label
        confidence[better] = 1.0 - np.sum(colour_variance / (colour_mean + 1e-16), axis=-1)[better]
    kept = confidence >= np.quantile(confidence, DISCARD_SHARE)
    return SweptDepth(labels, labels[winner].astype(np.float32), confidence, kept)


def refine_sweep(reference: np.ndarray, swept: SweptDepth) -> tuple[np.ndarray, np.ndarray]:
    """Fill the discarded pixels edge-aware and bring the result to the reference's resolution.

    Args:
        reference: (H, W, 3) float32 RGB in [0, 1], the reference frame at full resolution.
        swept: the winner-takes-all result.

    Returns:
        (H, W) float32 inverse depth and (H, W) float32 confidence in [0, 1] (0 where the sweep was discarded).

    Raises:
        ReconstructionError: no pixel was kept.
    """
    if not swept.kept.any():
        raise ReconstructionError("the plane sweep kept no pixel: the frames do not overlap")
    height, width = reference.shape[:2]
    small = swept.winner.shape
    guide = reference if small == (height, width) else cv2.resize(reference, small[::-1], interpolation=cv2.INTER_AREA)
    rows, cols = np.nonzero(swept.kept)
    filled = propagate(guide, np.stack([cols, rows], axis=1).astype(np.float64), swept.winner[rows, cols],
                       REFINEMENT)
    confidence = np.where(swept.kept, np.clip(swept.confidence, 0.0, 1.0), 0.0).astype(np.float32)
    if small != (height, width):
        filled = cv2.resize(filled, (width, height), interpolation=cv2.INTER_LINEAR)
        confidence = cv2.resize(confidence, (width, height), interpolation=cv2.INTER_LINEAR)
    return filled.astype(np.float32), confidence
