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

Exposure fusion: frames of one exposure level are denoised together first,
then the levels are fused by Mertens et al.'s method (noise-free exposure fusion,
as the paper's Fig. 10). OpenCV's MergeMertens wants 8-bit input and has the
well-exposedness weight off by default (see ../shared/NOTES.md); both are set here.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from .align import AlignedBurst, valid_mean

GAMMA = 2.2
_SAMPLE_STRIDE = 4  # px: gains and noise scales are medians over every 4th pixel of every 4th row


@dataclass(frozen=True)
class MergeConfig:
    clip_level: float = 0.02  # a channel within this of 0 or 1 (gamma-encoded) is clipped
    robust_scale: float = 3.0  # Cauchy scale of the residuals, in units of their expected noise
    rounds: int = 2  # robust re-weighting rounds
    level_gap_ev: float = 0.25  # sorted gains further apart than this (stops) start a new exposure level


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


def _usable(images: np.ndarray, valid: np.ndarray, level: float) -> np.ndarray:
    """(F, H, W) bool: valid and no channel clipped."""
    unclipped = np.all((images > level) & (images < 1.0 - level), axis=-1)
    return valid & unclipped


def exposure_gains(linear: np.ndarray, usable: np.ndarray, reference: int) -> np.ndarray:
    """(F,) linear gain of every frame relative to the reference (1 for the reference itself).

    Args:
        linear: (F, H, W, 3) aligned frames in linear light.
        usable: (F, H, W) bool, valid and unclipped.
        reference: index of the reference frame.

    A frame with too few pixels usable in both it and the reference (under 1 %)
    gets the gain of its nearest neighbour in capture order that has one.
    """
    sample = (slice(None, None, _SAMPLE_STRIDE), slice(None, None, _SAMPLE_STRIDE))
    gains = np.full(len(linear), np.nan)
    for i in range(len(linear)):
        both = usable[i][sample] & usable[reference][sample]
        if i == reference:
            gains[i] = 1.0
        elif both.mean() >= 0.01:
            ratio = linear[i][sample][both] / np.maximum(linear[reference][sample][both], 1e-6)
            gains[i] = float(np.median(ratio))
    known = np.flatnonzero(np.isfinite(gains))
    for i in np.flatnonzero(~np.isfinite(gains)):
        gains[i] = gains[known[np.argmin(np.abs(known - i))]]
    return gains


def _robust_mean(normalised: np.ndarray, weights: np.ndarray, gains: np.ndarray, fallback: np.ndarray,
                 config: MergeConfig) -> np.ndarray:
    """Per-pixel robust weighted mean (H, W, 3) of normalised linear frames (F, H, W, 3).

    Args:
        weights: (F, H, W) prior weights (g_i where usable, else 0).
        gains: (F,) exposure gains (for each frame's expected noise).
        fallback: (H, W, 3) used where no frame has weight.
    """
    gains = gains.astype(np.float32)
    total = weights.sum(axis=0)
    mean = np.einsum("fhw,fhwc->hwc", weights, normalised) / np.maximum(total, 1e-12)[..., None]
    for _ in range(config.rounds):
        # residual in units of the expected shot noise: sqrt(N / g_i) up to the unknown sigma
        noise = np.sqrt(np.maximum(mean.mean(axis=-1), 1e-4))  # (H, W), for g = 1
        difference = np.sqrt(np.sum((normalised - mean[None]) ** 2, axis=-1))  # (F, H, W)
        scaled = difference * np.sqrt(gains)[:, None, None] / noise[None]
        sample = scaled[:, ::_SAMPLE_STRIDE, ::_SAMPLE_STRIDE][weights[:, ::_SAMPLE_STRIDE, ::_SAMPLE_STRIDE] > 0]
        typical = float(np.median(sample)) if sample.size else 1.0
        robust = weights / (1.0 + (scaled / (config.robust_scale * max(typical, 1e-12))) ** 2)
        total = robust.sum(axis=0)
        mean = np.einsum("fhw,fhwc->hwc", robust, normalised) / np.maximum(total, 1e-12)[..., None]
    return np.where(total[..., None] > 0, mean, fallback)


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


def merge(aligned: AlignedBurst, config: MergeConfig = MergeConfig(),
          exposure_times_s: tuple[float, ...] | None = None) -> MergedBurst:
    """Exposure gains, the denoised reference, the exposure fusion and (with exposure times) the radiance.

    Args:
        aligned: the aligned frames.
        exposure_times_s: every frame's exposure time (EXIF), or None: the gains are then estimated.
    """
    linear = aligned.images.astype(np.float32) ** np.float32(GAMMA)
    usable = _usable(aligned.images, aligned.valid, config.clip_level)
    if exposure_times_s is not None:
        times = np.asarray(exposure_times_s, np.float64)
        gains, gain_source = times / times[aligned.reference], "exif"
    else:
        gains, gain_source = exposure_gains(linear, usable, aligned.reference), "estimated"
    normalised = linear / gains[:, None, None, None].astype(np.float32)
    weights = usable * gains[:, None, None].astype(np.float32)
    reference_linear = linear[aligned.reference]
    denoised_linear = _robust_mean(normalised, weights, gains, reference_linear, config)
    denoised = (np.clip(denoised_linear, 0.0, 1.0) ** (1.0 / GAMMA)).astype(np.float32)
    radiance = None
    if exposure_times_s is not None:
        radiance = (denoised_linear / np.float32(exposure_times_s[aligned.reference])).astype(np.float32)

    level_of = exposure_levels(gains, config.level_gap_ev)
    levels = sorted(set(level_of.tolist()))
    if len(levels) == 1:
        return MergedBurst(gains, denoised, denoised, (0.0,), gain_source, radiance)
    level_images = []
    for level in levels:
        members = np.flatnonzero(level_of == level)
        # denoise within the level, then show it at the level's own exposure (its clipped pixels stay clipped);
        # where no member is unclipped: the members' mean where they saw the pixel, else the reference
        seen = aligned.valid[members]
        fallback = np.where(seen.any(axis=0)[..., None], valid_mean(normalised[members], seen), reference_linear)
        merged = _robust_mean(normalised[members], weights[members], gains[members], fallback, config)
        level_image = np.clip(merged * np.float32(2.0**level), 0.0, 1.0) ** (1.0 / GAMMA)
        level_images.append(np.round(255.0 * level_image).astype(np.uint8))
    mertens = cv2.createMergeMertens(contrast_weight=1.0, saturation_weight=1.0, exposure_weight=1.0)
    fused = np.clip(mertens.process(level_images), 0.0, 1.0).astype(np.float32)
    return MergedBurst(gains, denoised, fused, tuple(levels), gain_source, radiance)
