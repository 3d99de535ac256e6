"""Photographic results from aligned frames: exposure normalisation, burst denoising, exposure fusion.

Frames are gamma-encoded; light is linear in ``I ** GAMMA`` (an assumed
response curve, that of the generator and close to sRGB). A frame's exposure
gain g_i relative to the reference is the ratio of the EXIF exposure times when
every frame has one, else the median ratio of its linear values to the
reference's over the pixels where both are valid and unclipped (robust to
misaligned or occluded pixels). With exposure times, the denoised linear image
divided by the reference's exposure time is a radiance map (beyond the paper). Normalised frames ``N_i = I_i**GAMMA / g_i``
then all show the reference exposure.

Denoising: a robust, per-pixel weighted mean of the N_i (in the spirit of Liu
et al. 2014). Under signal-dependent noise, Var(N_i) is proportional to N / g_i,
so frame i weighs g_i; clipped and invalid pixels weigh 0; a pixel far from the
current mean, in units of its expected noise, is down-weighted (Cauchy), which
removes occlusions and the remaining misalignments.

The frames are merged a band of rows at a time, so that a 12-megapixel burst
needs no float copy of all its frames. The robust scale of each round (the
median scaled residual) is a whole-image statistic: it is taken from a sample
grid (every 4th pixel of every 4th row, sparser above 1 megapixel) before the
bands are merged, and the bands use it.

Exposure fusion: frames of one exposure level are denoised together first
(their robust mean with the weights of the denoising), then the levels are fused by Mertens et al.'s method (noise-free exposure fusion,
as the paper's Fig. 10). OpenCV's MergeMertens wants 8-bit input and has the
well-exposedness weight off by default (see ../shared/NOTES.md); both are set here.
"""

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import torch

from ..types import CLIP_LEVEL, GAMMA
from .align import AlignedBurst

_SAMPLE_STRIDE = 4  # px: gains and robust scales are taken from every 4th pixel of every 4th row ...
_SAMPLE_PIXELS = 2**16  # ... or a sparser grid of about this many pixels per frame
_BAND_VALUES = 2**22  # frame-pixel-channel values merged at a time (16 MB of float32 per array: cache-friendly)
_ROBUST_SCALE = 3.0  # Cauchy scale of the residuals, in units of their expected noise
_ROUNDS = 2  # robust re-weighting rounds
_LEVEL_GAP_EV = 0.25  # sorted gains further apart than this (stops) start a new exposure level


@dataclass(frozen=True)
class MergedBurst:
    """Attributes:
        gains: (F,) linear exposure gain of every frame relative to the reference.
        denoised: (H, W, 3) float32 gamma-encoded RGB at the reference exposure, in [0, 1].
        fused: (H, W, 3) float32 exposure fusion of the exposure levels, in [0, 1].
        levels_ev: exposure levels used by the fusion, stops relative to the reference.
        gain_source: "exif" (the frames' exposure times) or "estimated".
        radiance: (H, W, 3) float32 linear radiance (linear value per second of exposure, under the
            assumed response), not clipped; None unless the exposure times are known.
    """

    gains: np.ndarray
    denoised: np.ndarray
    fused: np.ndarray
    levels_ev: tuple[float, ...]
    gain_source: str
    radiance: np.ndarray | None


def _linear_table(peak: int) -> np.ndarray:
    """(peak + 1,) float32 linear light ``(code / peak) ** GAMMA`` of every code."""
    return ((np.arange(peak + 1) / peak) ** GAMMA).astype(np.float32)


def _linear(codes: np.ndarray, table: np.ndarray) -> torch.Tensor:
    """Linear light of (..., 3) uint8/uint16 codes by their look-up table (_linear_table), float32."""
    if codes.dtype == np.uint8:  # cv2.LUT: 8-bit codes only, much faster than indexing
        flat = cv2.LUT(codes.reshape(-1, codes.shape[-1]), table[:, None])
        return torch.from_numpy(flat.reshape(codes.shape))
    return torch.from_numpy(table[codes])


def _per_frame(values: np.ndarray, ndim: int) -> torch.Tensor:
    """(F,) values as a float32 tensor (F, 1, ...) of ``ndim`` dimensions, to broadcast over each frame."""
    return torch.from_numpy(values.astype(np.float32)).view(-1, *[1] * (ndim - 1))


def _normalised(linear: torch.Tensor, gains: np.ndarray) -> torch.Tensor:
    """(F, 3, ...) normalised frames ``N_i = linear_i / g_i`` of (F, ..., 3) linear frames, channels first
    (the per-pixel sums over frames and channels run faster so), in one pass."""
    frames = linear.movedim(-1, 1)
    return torch.div(frames, _per_frame(gains, frames.ndim), out=torch.empty(frames.shape, dtype=torch.float32))


def _usable(codes: np.ndarray, valid: np.ndarray, level: float, peak: int) -> torch.Tensor:
    """(F, ...) bool: valid and no channel clipped (within ``level`` of 0 or 1).

    One OpenCV range test of all three channels (faster than NumPy's channel minimum and maximum).
    """
    darkest, brightest = math.floor(level * peak) + 1, math.ceil((1.0 - level) * peak) - 1  # unclipped codes
    pixels = codes.reshape(-1, codes.shape[-2], 3)
    unclipped = cv2.inRange(pixels, (darkest,) * 3, (brightest,) * 3)  # 255 where every channel is in range
    usable = cv2.bitwise_and(unclipped, valid.reshape(pixels.shape[:2]).view(np.uint8))  # 0 or 1
    return torch.from_numpy(usable.view(bool).reshape(valid.shape))


def exposure_gains(linear: torch.Tensor, usable: torch.Tensor, reference: int) -> np.ndarray:
    """(F,) linear gain of every frame relative to the reference (1 for the reference itself).

    Args:
        linear: (F, 3, H, W) aligned frames in linear light (a sample of their pixels will do).
        usable: (F, H, W) bool, valid and unclipped.
        reference: index of the reference frame.

    A frame with too few pixels usable in both it and the reference (under 1 %)
    gets the gain of its nearest neighbour in capture order that has one.
    """
    gains = np.full(len(linear), np.nan)
    for i in range(len(linear)):
        both = usable[i] & usable[reference]
        if i == reference:
            gains[i] = 1.0
        elif both.float().mean() >= 0.01:
            ratio = linear[i][:, both] / linear[reference][:, both].clamp(min=1e-6)
            gains[i] = float(np.median(ratio.numpy()))
    known = np.flatnonzero(np.isfinite(gains))
    for i in np.flatnonzero(~np.isfinite(gains)):
        gains[i] = gains[known[np.argmin(np.abs(known - i))]]
    return gains


def _weighted_sum(weights: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """Per-pixel weighted sum (3, ...) of (F, 3, ...) frames with (F, ...) weights.

    Accumulated a frame at a time: the running sum stays in cache, and each frame is read once (faster
    than multiplying all frames and summing the products).
    """
    summed = frames[0] * weights[0]
    for frame, weight in zip(frames[1:], weights[1:]):
        summed.addcmul_(frame, weight)
    return summed


def _weighted_mean(weights: torch.Tensor, normalised: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel weighted mean (3, ...) of (F, 3, ...) frames with (F, ...) weights, and the weights' sum (...)."""
    total = weights.sum(dim=0)
    return _weighted_sum(weights, normalised).div_(total.clamp(min=1e-12)), total


def _squared_residuals(normalised: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """(F, ...) squared distance of every frame's colour (F, 3, ...) to the mean (3, ...), summed a channel at
    a time (its temporaries stay in cache: faster than differencing all channels at once)."""
    squared = torch.zeros(normalised.shape[:1] + normalised.shape[2:])
    for channel, channel_mean in zip(normalised.unbind(1), mean):
        difference = channel - channel_mean
        squared.addcmul_(difference, difference)
    return squared


def _robust_weights(normalised: torch.Tensor, weights: torch.Tensor, gains: np.ndarray,
                    scales: tuple[float, ...] | None = None) -> tuple[torch.Tensor, tuple[float, ...]]:
    """The robust weights (F, H, W) of the frames' last round, and the robust scale of every round.

    Args:
        normalised: (F, 3, H, W) normalised linear frames.
        weights: (F, H, W) prior weights (g_i where usable, else 0).
        gains: (F,) exposure gains (for each frame's expected noise).
        scales: the robust scale of every round, or None: each the median scaled residual of these pixels.
    """
    gains_column = _per_frame(gains, weights.ndim)
    robust, used = weights, []
    for round_index in range(_ROUNDS):
        mean, _ = _weighted_mean(robust, normalised)
        # squared residual in units of the expected shot-noise variance N / g_i, up to the unknown sigma^2
        variance = mean.mean(dim=0).clamp_(min=1e-4)  # (H, W), for g = 1
        squared = _squared_residuals(normalised, mean).mul_(gains_column).div_(variance)  # (F, H, W)
        if scales is None:
            sample = squared[weights > 0]  # the median of the scaled residuals is the root of this median
            used.append(float(sample.median().sqrt()) if sample.numel() else 1.0)
        else:
            used.append(scales[round_index])
        robust = weights / squared.div_((_ROBUST_SCALE * max(used[-1], 1e-12)) ** 2).add_(1.0)
    return robust, tuple(used)


def exposure_levels(gains: np.ndarray, gap_ev: float) -> np.ndarray:
    """(F,) exposure level of every frame, stops: the mean log2 gain of its cluster.

    Frames whose sorted log2 gains lie within ``gap_ev`` of each other form one level.

    >>> exposure_levels(np.array([1.0, 0.5, 2.02, 1.98, 1.03]), 0.25).round(2).tolist()
    [0.02, -1.0, 1.0, 1.0, 0.02]
    """
    stops = np.log2(gains)
    order = np.argsort(stops)
    cluster = np.concatenate([[0], np.cumsum(np.diff(stops[order]) > gap_ev)])
    levels = np.empty_like(stops)
    for label in np.unique(cluster):
        members = order[cluster == label]
        levels[members] = stops[members].mean()
    return levels


def _level_image(summed: torch.Tensor, total: torch.Tensor, normalised: torch.Tensor, seen: torch.Tensor,
                 reference_linear: torch.Tensor, level_ev: float) -> torch.Tensor:
    """One exposure level's members merged and shown at the level's exposure, (H, W, 3) uint8 gamma-encoded.

    Args:
        summed, total: the members' robustly weighted sum (3, H, W) and their weights' sum (H, W).
        normalised, seen: the members' normalised frames (F_l, 3, H, W) and where they are valid (F_l, H, W).
        reference_linear: (3, H, W).

    Its clipped pixels stay clipped; where no member is unclipped: the members' mean where they saw the
    pixel, else the reference.
    """
    merged = summed / total.clamp(min=1e-12)
    unmerged = total == 0
    if unmerged.any():
        seen_mean, seen_count = _weighted_mean(seen[:, unmerged].float(), normalised[:, :, unmerged])
        merged[:, unmerged] = torch.where(seen_count > 0, seen_mean, reference_linear[:, unmerged])
    image = merged.mul_(2.0**level_ev).clamp_(0.0, 1.0).pow_(1.0 / GAMMA)
    return image.mul_(255.0).round_().to(torch.uint8).movedim(0, -1)


def merge(aligned: AlignedBurst, exposure_times_s: tuple[float, ...] | None = None,
          on_denoised: Callable[[np.ndarray], None] = lambda denoised: None) -> MergedBurst:
    """Exposure gains, the denoised reference, the exposure fusion and (with exposure times) the radiance.

    Args:
        aligned: the aligned frames.
        exposure_times_s: every frame's exposure time (EXIF), or None: the gains are then estimated.
        on_denoised: called with the denoised image (H, W, 3) as soon as it is made, before the fusion
            (e.g. to start work on it beside the fusion).
    """
    n_frames, height, width = aligned.valid.shape
    peak, reference = aligned.peak, aligned.reference
    table = _linear_table(peak)

    stride = max(_SAMPLE_STRIDE, int(np.ceil(np.sqrt(height * width / _SAMPLE_PIXELS))))
    sample = (slice(None), slice(None, None, stride), slice(None, None, stride))
    sample_codes, sample_valid = np.ascontiguousarray(aligned.codes[sample]), aligned.valid[sample]
    sample_linear = _linear(sample_codes, table)
    sample_usable = _usable(sample_codes, sample_valid, CLIP_LEVEL, peak)
    if exposure_times_s is not None:
        times = np.asarray(exposure_times_s, np.float64)
        gains, gain_source = times / times[reference], "exif"
    else:
        gains, gain_source = exposure_gains(sample_linear.movedim(-1, 1), sample_usable, reference), "estimated"
    _, scales = _robust_weights(_normalised(sample_linear, gains), sample_usable * _per_frame(gains, 3), gains)

    level_of = exposure_levels(gains, _LEVEL_GAP_EV)
    levels = sorted(set(level_of.tolist()))
    # the bands hold the frames grouped by exposure level (each level a slice), so that the levels' sums are
    # views and add up to the denoising's sum
    order = np.argsort(level_of, kind="stable")
    starts = np.cumsum([0] + [np.count_nonzero(level_of == level) for level in levels])
    level_slices = [slice(start, end) for start, end in zip(starts[:-1], starts[1:])]
    reference_at = int(np.flatnonzero(order == reference)[0])
    ordered_gains = gains[order]
    ordered_gains_column = _per_frame(ordered_gains, 3)
    fusing = len(levels) > 1  # one exposure level: the fusion is the denoised image
    denoised_linear = np.empty((height, width, 3), np.float32)
    denoised = np.empty((height, width, 3), np.float32)
    level_images = np.empty((len(levels) if fusing else 0, height, width, 3), np.uint8)
    rows_per_band = max(1, _BAND_VALUES // (n_frames * width * 3))
    for top in range(0, height, rows_per_band):
        rows = slice(top, top + rows_per_band)
        codes, valid = aligned.codes[order, rows], aligned.valid[order, rows]
        normalised = _normalised(_linear(codes, table), ordered_gains)  # the reference's: its linear light (g = 1)
        weights = _usable(codes, valid, CLIP_LEVEL, peak) * ordered_gains_column
        robust, _ = _robust_weights(normalised, weights, ordered_gains, scales)
        sums = [_weighted_sum(robust[members], normalised[members]) for members in level_slices]
        totals = [robust[members].sum(dim=0) for members in level_slices]
        total = sum(totals)
        mean = torch.where(total > 0, sum(sums) / total.clamp(min=1e-12), normalised[reference_at])
        # back to channels last: torch's copy transposes several times faster than NumPy's assignment
        torch.from_numpy(denoised_linear[rows]).copy_(mean.movedim(0, -1))
        torch.from_numpy(denoised[rows]).copy_(mean.clamp_(0.0, 1.0).pow_(1.0 / GAMMA).movedim(0, -1))
        seen = torch.from_numpy(valid)
        for index, (level, members) in enumerate(zip(levels, level_slices) if fusing else ()):
            torch.from_numpy(level_images[index, rows]).copy_(_level_image(
                sums[index], totals[index], normalised[members], seen[members], normalised[reference_at], level))
    on_denoised(denoised)
    radiance = None
    if exposure_times_s is not None:
        radiance = denoised_linear / np.float32(exposure_times_s[reference])
    if not fusing:
        return MergedBurst(gains, denoised, denoised, (0.0,), gain_source, radiance)
    mertens = cv2.createMergeMertens(contrast_weight=1.0, saturation_weight=1.0, exposure_weight=1.0)
    fused = np.clip(mertens.process(list(level_images)), 0.0, 1.0).astype(np.float32)
    return MergedBurst(gains, denoised, fused, tuple(levels), gain_source, radiance)
