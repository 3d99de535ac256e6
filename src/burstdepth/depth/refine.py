"""Deep multi-view stereo (paper Sec. 2.2, "DMVS"): refine the inverse depth with the residual-flow network.

Frame after frame, the current inverse depth w of the reference predicts the
flow into a de-rotated frame i, ``v'_i = flow_from_inverse_depth(w, K, t'_i)``;
the network, given the reference, frame i warped by v'_i and v'_i, returns a
residual r; the refined flow ``v_i = v'_i + r`` gives frame i's inverse depth
``w_i = inverse_depth_from_flow(v_i, K, t'_i)`` (its component along the
epipolar direction a_i; see geometry.flow_depth).

Two orders (RefineConfig.order):

- "capture", the paper's: frames in capture order, w = w_i after each frame
  (where frame i sees the pixel), the last frame's w is the result. The paper
  passes ``v'_i = T_i T_{i-1}^+ v_{i-1}``, which is the flow predicted from the
  current w.
- "baseline" (**beyond**): frames by increasing baseline (small flows first,
  where the initial depth is most trustworthy), and w is the weighted mean of
  the initial depth and every frame's w_i so far, both to predict the next
  frame and as the result. Frame i's weight at a pixel is ``|a_i|^2`` (the
  least-squares weight of ``w = a.v / |a|^2`` for flow errors of equal size)
  times its quality ``q_i`` (see :func:`refine`); the initial depth weighs like one frame of
  baseline ``prior_baseline_px`` at every pixel.

A frame gives nothing at a pixel whose refined flow lands outside the frame or
on its invalid (de-rotation) border, nor where a_i vanishes (the epipole), nor
within BORDER_PX of the image border, where the network's 7x7 layers see their
zero padding.

**Beyond**: only the ``max_frames`` frames of largest baseline are refined with
(the paper uses every frame). The network's flow error is about the same
whatever the baseline, so the frames of small baseline say least about the
depth, and fewer frames cost less network time in proportion (docs/depth.md,
column "all frames").
"""

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from ..errors import ReconstructionError
from ..geometry.flow_depth import (
    Transform,
    flow_basis,
    flow_basis_at,
    flow_from_inverse_depth,
    inverse_depth_from_flow,
)
from ..types import CLIP_LEVEL
from .derotate import DerotatedBurst

if TYPE_CHECKING:
    import torch

Predictor = Callable[["torch.Tensor"], "torch.Tensor"]  # (B, 8, H, W) float32 -> (B, 2, H, W) residual flow, px
BORDER_PX = 16  # frames give nothing this close to the image border, where the network sees its padding, px
PHOTOMETRIC_WINDOW_PX = 5  # side of the box window that averages the colour residual, px
_SPREAD_SCALE = 0.1  # relative standard error of the fused w at which confidence is 1/e
_ORTHOGONAL_SCALE_PX = 0.5  # RMS refined flow orthogonal to a_i at which confidence is 1/e, px
_PHOTOMETRIC_FACTOR = 3.0  # colour residual, in multiples of the frame's median one, at which confidence is 1/e
_GAIN_STRIDE = 4  # px, sampling step of the pixels that estimate a frame's exposure gain
_MIN_GAIN_SAMPLES = 64  # fewer usable samples: the gain is taken as 1
_BASELINE_STRIDE = 4  # px, sampling step of the pixels whose median |a_i| gives a frame's baseline


@dataclass(frozen=True)
class RefineConfig:
    """How the inverse depth is refined.

    A frame's baseline (px) is the median over the image of |a_i| times the median
    initial inverse depth: the typical flow of frame i at the initial depth.
    """

    order: Literal["baseline", "capture"] = "baseline"  # visiting order and fusion (module docstring)
    transform: Transform = "exact"  # flow-depth transform, "exact" or the paper's constant-vector form
    min_baseline_px: float = 0.2  # frames with a smaller baseline are skipped, px
    max_frames: int | None = 4  # refine with this many frames at most, those of the largest baselines (None: all)
    # "baseline" order: the initial depth weighs like a frame of this baseline, px (docs/depth.md; a lighter prior
    # pays only with a far better network than the shipped one: docs/refine_oracle.md)
    prior_baseline_px: float = 8.0

    def __post_init__(self):
        if self.order not in ("baseline", "capture"):
            raise ValueError(f"unknown refinement order {self.order!r}: use 'baseline' or 'capture'")
        if self.transform not in ("exact", "paper"):
            raise ValueError(f"unknown transform {self.transform!r}: use 'exact' or 'paper'")
        if not (self.min_baseline_px >= 0 and self.prior_baseline_px >= 0):
            raise ValueError("min_baseline_px and prior_baseline_px must be >= 0")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be at least 1 (or None: all frames), got {self.max_frames}")


@dataclass(frozen=True)
class RefinedDepth:
    """The refined inverse depth of the reference view and how far to trust it.

    Attributes:
        inverse_depth: (H, W) float32 inverse z-depth, in the gauge of the translations.
        confidence: (H, W) float32 in [0, 1] (see :func:`refine`); 0 where no frame saw the pixel.
        frames_used: indices of the frames refined with, in the order visited.
        baseline_px: (F,) float64 baseline of every frame (RefineConfig), px; 0 for the reference.
    """

    inverse_depth: np.ndarray
    confidence: np.ndarray
    frames_used: tuple[int, ...]
    baseline_px: np.ndarray


@dataclass(frozen=True)
class _FrameEstimate:
    """What one frame says about every reference pixel, (H, W) float32 each.

    inverse_depth: w_i (0 where the frame gives nothing); weight: |a_i|^2 where
    usable, scaled by the share of unclipped channels of the warped frame, else 0;
    quality: q_i in (0, 1]; orthogonal_px: refined flow orthogonal to a_i, px;
    photometric: gain-normalised colour residual after warping by v_i, relative to its median over the frame.
    """

    inverse_depth: np.ndarray
    weight: np.ndarray
    quality: np.ndarray
    orthogonal_px: np.ndarray
    photometric: np.ndarray


@dataclass(frozen=True)
class _ImageContext:
    """What every frame's estimate shares: pixel-centre coordinates xs, ys (H, W) float32, px; ``inner``
    (H, W) bool, at least BORDER_PX from the image border; ``reference_unclipped`` (H, W) bool."""

    xs: np.ndarray
    ys: np.ndarray
    inner: np.ndarray
    reference_unclipped: np.ndarray


def frame_baselines(
    derotated: DerotatedBurst, K: np.ndarray, initial_inverse_depth: np.ndarray, transform: Transform = "exact"
) -> np.ndarray:
    """(F,) float64 baseline of every frame, px: median |a_i| over the image times median |w| (0 for the reference).

    The median of |a_i| is taken over every ``_BASELINE_STRIDE``-th pixel of every such row: a_i is affine
    in the pixel position, so that sample's median is close to the whole image's (docs/findings.md).
    """
    height, width = initial_inverse_depth.shape
    columns, rows = np.arange(0, width, _BASELINE_STRIDE)[None, :], np.arange(0, height, _BASELINE_STRIDE)[:, None]
    typical_w = float(np.median(np.abs(initial_inverse_depth)))
    baselines = np.zeros(len(derotated.translations))
    for i, translation in enumerate(derotated.translations):
        if i != derotated.reference:
            basis = flow_basis_at(K, translation, columns, rows, transform)  # on the strided grid alone
            baselines[i] = np.median(np.hypot(basis[..., 0], basis[..., 1])) * typical_w
    return baselines


def visiting_order(baseline_px: np.ndarray, reference: int, config: RefineConfig) -> tuple[int, ...]:
    """The frames to refine with, in the order visited; frames without motion or below ``min_baseline_px`` are left
    out, and of the others only the ``max_frames`` of largest baseline are kept.

    "capture": the frames after the reference, then those before it, each in capture order.
    "baseline": by increasing baseline (ties in capture order).

    >>> baseline_px = np.array([0.9, 0.0, 1.5, 0.1, 0.6])
    >>> visiting_order(baseline_px, 1, RefineConfig(order="capture")), visiting_order(baseline_px, 1, RefineConfig())
    ((2, 4, 0), (4, 0, 2))
    >>> visiting_order(baseline_px, 1, RefineConfig(order="capture", max_frames=2))
    (2, 0)
    """
    capture = list(range(reference + 1, len(baseline_px))) + list(range(reference))
    kept = [i for i in capture if baseline_px[i] > 0 and baseline_px[i] >= config.min_baseline_px]
    if config.max_frames is not None and len(kept) > config.max_frames:
        largest = set(sorted(kept, key=lambda i: -baseline_px[i])[:config.max_frames])  # stable: ties by capture
        kept = [i for i in kept if i in largest]
    if config.order == "baseline":
        kept = sorted(kept, key=lambda i: baseline_px[i])
    return tuple(kept)


def residual_flow(predictor: Predictor, reference: np.ndarray, image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """The network's residual flow (H, W, 2) float32, px, for the initial flow ``flow`` (H, W, 2) px."""
    from ..nets import input_from_numpy

    residual = predictor(input_from_numpy(reference, image, flow)).float().cpu().numpy()[0]  # (2, H, W)
    return np.ascontiguousarray(residual.transpose(1, 2, 0))


def _clipped_share(image: np.ndarray, level: float) -> np.ndarray:
    """(H, W) float32 share of the channels of an (H, W, 3) image within ``level`` of 0 or 1."""
    clipped = (image <= level) | (image >= 1.0 - level)
    return clipped.mean(axis=-1, dtype=np.float32)


def photometric_residual(reference: np.ndarray, warped: np.ndarray, measurable: np.ndarray,
                          window: int) -> np.ndarray:
    """Box-averaged colour residual ``mean_c |I_ref - g I_i(p + v_i)|`` after an exposure gain g, (H, W) float32.

    g is the median ratio reference / warped frame over a sparse grid of the
    measurable pixels: an exposure change is a gain on linear values, hence on
    gamma-encoded ones too, wherever neither image clips. The residual is
    averaged over the measurable pixels of a ``window``-sided box (normalised
    convolution); 0 where the box holds none.

    Args:
        reference: (H, W, 3) float32 in [0, 1].
        warped: (H, W, 3) float32 frame i sampled at p + v_i.
        measurable: (H, W) bool, usable and unclipped in both images.
        window: box side, px.
    """
    sample = measurable[::_GAIN_STRIDE, ::_GAIN_STRIDE]
    ratios = reference[::_GAIN_STRIDE, ::_GAIN_STRIDE][sample] / warped[::_GAIN_STRIDE, ::_GAIN_STRIDE][sample]
    gain = np.float32(np.median(ratios)) if ratios.size >= _MIN_GAIN_SAMPLES else np.float32(1.0)
    mask = measurable.astype(np.float32)
    difference = np.abs(reference - gain * warped).mean(axis=-1) * mask
    box = (window, window)
    total = cv2.blur(mask, box, borderType=cv2.BORDER_CONSTANT)
    residual = cv2.blur(difference, box, borderType=cv2.BORDER_CONSTANT)
    return np.where(total > 0, residual / np.maximum(total, 1e-6), 0.0).astype(np.float32)


def _estimate_frame(predictor: Predictor, derotated: DerotatedBurst, frame: int, K: np.ndarray,
                    inverse_depth: np.ndarray, context: _ImageContext, config: RefineConfig) -> _FrameEstimate:
    """Refine the flow into one frame from the current inverse depth (H, W) and measure it (see _FrameEstimate)."""
    translation = derotated.translations[frame]
    reference, image = derotated.images[derotated.reference], derotated.images[frame]
    a = flow_basis(K, translation, inverse_depth.shape, config.transform).astype(np.float32)  # (H, W, 2) px per unit w
    predicted = flow_from_inverse_depth(inverse_depth, K, translation, config.transform)
    flow = predicted + residual_flow(predictor, reference, image, predicted)
    w = inverse_depth_from_flow(flow, K, translation, config.transform)

    squared = np.einsum("hwk,hwk->hw", a, a)
    orthogonal_px = np.abs(a[..., 0] * flow[..., 1] - a[..., 1] * flow[..., 0]) / np.sqrt(np.maximum(squared, 1e-30))
    map_x, map_y = context.xs + flow[..., 0], context.ys + flow[..., 1]
    lands = cv2.remap(derotated.valid[frame].astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    usable = lands & np.isfinite(w) & (squared > 0) & context.inner
    warped = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    target_clipped = _clipped_share(warped, CLIP_LEVEL)
    measurable = usable & (target_clipped == 0) & context.reference_unclipped
    photometric = photometric_residual(reference, warped, measurable, PHOTOMETRIC_WINDOW_PX)
    typical = float(np.median(photometric[measurable])) if measurable.any() else 0.0
    photometric = photometric / max(typical, 1e-6)  # relative: the noise level and exposure change cancel
    quality = np.exp(-(orthogonal_px / _ORTHOGONAL_SCALE_PX) ** 2 - (photometric / _PHOTOMETRIC_FACTOR) ** 2)
    return _FrameEstimate(
        inverse_depth=np.where(usable, w, 0.0).astype(np.float32),
        weight=np.where(usable, squared * (1.0 - target_clipped), 0.0).astype(np.float32),
        quality=quality.astype(np.float32),
        orthogonal_px=orthogonal_px.astype(np.float32),
        photometric=photometric,
    )


def _check_inputs(derotated: DerotatedBurst, K: np.ndarray, initial_inverse_depth: np.ndarray) -> None:
    """Raise ReconstructionError when the arrays do not fit together."""
    images, valid, translations = derotated.images, derotated.valid, derotated.translations
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ReconstructionError(f"the de-rotated frames must be (F, H, W, 3), got {images.shape}")
    n_frames, height, width, _ = images.shape
    if n_frames < 2:
        raise ReconstructionError(f"refinement needs the reference and at least one other frame, got {n_frames}")
    if valid.shape != (n_frames, height, width) or translations.shape != (n_frames, 3):
        raise ReconstructionError(f"{n_frames} frames of {width}x{height} px need validity masks "
                                  f"({n_frames}, {height}, {width}) and translations ({n_frames}, 3), got "
                                  f"{valid.shape} and {translations.shape}")
    if not 0 <= derotated.reference < n_frames:
        raise ReconstructionError(f"reference frame {derotated.reference} is not one of the {n_frames} frames")
    if np.shape(K) != (3, 3):
        raise ReconstructionError(f"the calibration matrix K must be 3x3, got {np.shape(K)}")
    if initial_inverse_depth.shape != (height, width):
        raise ReconstructionError(f"the initial inverse depth is {initial_inverse_depth.shape[::-1]} px, "
                                  f"the frames are {width}x{height} px")
    if not np.all(np.isfinite(initial_inverse_depth)):
        raise ReconstructionError("the initial inverse depth has non-finite values")


def refine(
    derotated: DerotatedBurst,
    K: np.ndarray,
    initial_inverse_depth: np.ndarray,
    predictor: Predictor,
    config: RefineConfig = RefineConfig(),
) -> RefinedDepth:
    """Refine the reference's inverse depth with the residual-flow network over the de-rotated frames.

    Confidence, per pixel, from the frames that saw it (geometric weight b_i:
    |a_i|^2 where frame i is usable, times the share of unclipped channels of
    frame i at p + v_i; 0 elsewhere)::

        c = exp(-(s / _SPREAD_SCALE)^2 - O / _ORTHOGONAL_SCALE_PX^2 - P / _PHOTOMETRIC_FACTOR^2) * (1 - k)

    with s the error of the fused w relative to |w|: the standard error of the
    frames' mean m (their weighted spread ``sqrt(sum b_i q_i (w_i - m)^2 / sum b_i q_i)``
    over the square root of the effective number of frames
    ``(sum b_i q_i)^2 / sum (b_i q_i)^2``) and the offset m - w (where the
    frames disagree with the initial depth that the result keeps), added in
    quadrature and divided by |w|; O and P the b_i-weighted
    means of the squared orthogonal flow (px^2) and of the squared photometric
    residual p_i (relative to frame i's median residual, so that noise and
    exposure differences cancel), and k the share of the reference's channels
    that clip. Each frame's
    quality ``q_i = exp(-(o_i / _ORTHOGONAL_SCALE_PX)^2 - (p_i / _PHOTOMETRIC_FACTOR)^2)``
    weights it in the "baseline" fusion. c is 0 where no frame saw the pixel
    (e.g. within BORDER_PX of the border, where w stays the initial one).

    Args:
        derotated: the de-rotated frames (F, H, W, 3), their validity and translations t'_i
            (de-rotated with the same ``transform`` as ``config.transform``).
        K: (3, 3) calibration matrix, pixels.
        initial_inverse_depth: (H, W) inverse z-depth of the reference, in the gauge of t'_i.
        predictor: the residual-flow network (burstdepth.nets.load_default()), or any
            callable from a (B, 8, H, W) float32 torch tensor to a (B, 2, H, W) residual flow, px.
        config: order, transform and frame selection.

    Returns:
        The refined inverse depth (H, W) float32, its confidence, the frames used and
        every frame's baseline. The inverse depth may be <= 0 where the network's flow
        runs against a_i (no clamping).

    Raises:
        ReconstructionError: the arrays do not fit together, the initial depth is not
            finite, or no frame's baseline reaches ``config.min_baseline_px``.
    """
    initial = np.asarray(initial_inverse_depth, np.float32)
    _check_inputs(derotated, K, initial)
    height, width = initial.shape
    baseline_px = frame_baselines(derotated, K, initial, config.transform)
    frames = visiting_order(baseline_px, derotated.reference, config)
    if not frames:
        raise ReconstructionError(
            f"no frame moved enough to refine the depth: the largest baseline is {baseline_px.max():.3f} px, "
            f"below the {config.min_baseline_px} px needed")

    typical_w = float(np.median(np.abs(initial)))  # > 0, or no frame would have a baseline
    prior_weight = (config.prior_baseline_px / typical_w) ** 2 if config.order == "baseline" else 0.0  # of w_init
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    margin = BORDER_PX
    inner = (xs >= margin) & (xs <= width - 1 - margin) & (ys >= margin) & (ys <= height - 1 - margin)
    reference_clipped = _clipped_share(derotated.images[derotated.reference], CLIP_LEVEL)
    context = _ImageContext(xs, ys, inner, reference_clipped == 0)
    geometric = np.zeros((height, width))  # sum b_i
    orthogonal = np.zeros((height, width))  # sum b_i o_i^2
    photometric = np.zeros((height, width))  # sum b_i p_i^2
    fused = np.zeros((height, width))  # sum b_i q_i
    fused_w = np.zeros((height, width))  # sum b_i q_i w_i
    fused_w2 = np.zeros((height, width))  # sum b_i q_i w_i^2
    fused_sq = np.zeros((height, width))  # sum (b_i q_i)^2, for the effective number of frames
    w = initial
    for frame in frames:
        estimate = _estimate_frame(predictor, derotated, frame, K, w, context, config)
        b = estimate.weight.astype(np.float64)
        geometric = geometric + b
        orthogonal = orthogonal + b * estimate.orthogonal_px**2
        photometric = photometric + b * estimate.photometric**2
        bq = b * estimate.quality
        fused = fused + bq
        fused_sq = fused_sq + bq**2
        fused_w = fused_w + bq * estimate.inverse_depth
        fused_w2 = fused_w2 + bq * estimate.inverse_depth.astype(np.float64) ** 2
        if config.order == "capture":
            w = np.where(b > 0, estimate.inverse_depth, w)
        else:
            total = prior_weight + fused
            w_next = (prior_weight * initial + fused_w) / np.maximum(total, 1e-300)
            w = np.where(total > 0, w_next, initial).astype(np.float32)

    seen = geometric > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_w, mean_w2 = fused_w / fused, fused_w2 / fused
        spread = np.where(fused > 0, np.maximum(mean_w2 - mean_w**2, 0.0), 0.0)  # of the w_i around their mean
        offset = np.where(fused > 0, mean_w - w, 0.0)  # of their mean from the result (the prior pulls it)
        effective_frames = np.where(fused_sq > 0, fused**2 / fused_sq, 1.0)  # (sum b q)^2 / sum (b q)^2
        error2 = spread / effective_frames + offset**2
        relative_spread2 = np.where(seen, error2 / np.maximum(w.astype(np.float64) ** 2, 1e-12), 0.0)
        mean_orthogonal2 = np.where(seen, orthogonal / geometric, 0.0)
        mean_photometric2 = np.where(seen, photometric / geometric, 0.0)
    exponent = (relative_spread2 / _SPREAD_SCALE**2 + mean_orthogonal2 / _ORTHOGONAL_SCALE_PX**2
                + mean_photometric2 / _PHOTOMETRIC_FACTOR**2)
    confidence = np.where(seen, np.exp(-exponent) * (1.0 - reference_clipped), 0.0).astype(np.float32)
    return RefinedDepth(w.astype(np.float32), confidence, frames, baseline_px)
