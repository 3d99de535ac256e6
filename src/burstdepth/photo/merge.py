"""Photographic results from aligned frames: exposure normalisation, burst denoising, exposure fusion.

Frames are gamma-encoded; light is linear in ``I ** GAMMA`` (an assumed
response curve, that of the generator and close to sRGB). A frame's exposure
gain g_i relative to the reference is the ratio of the EXIF exposure times when
every frame has one, else the median ratio of its linear values to the
reference's over the pixels where both are valid and unclipped (robust to
misaligned or occluded pixels). With exposure times, the denoised linear image
divided by the reference's exposure time is a radiance map (beyond the paper). Normalised frames ``N_i = I_i**GAMMA / g_i``
then all show the reference exposure.

Noise: the variance of a normalised value N of frame i is ``(shot * N + floor) / g_i``, both numbers
fitted to the frames' differences to the reference (estimate_noise), so the merge needs no camera profile.

Denoising: a merge anchored on the reference (in the spirit of Liu et al. 2014's consistent pixels). A
frame's pixel that disagrees with the reference more than its noise explains, over a small window (an
occluded, moving or misaligned pixel, a wrong depth), is left out; where nothing agrees, the reference is
kept, so an object moving in front of the scene stays where the reference shows it. Where the reference
clips, a frame agrees with any value beyond that clipping (a darker frame's highlight), so the merge
recovers what the other exposures saw there. Two passes: the mean of the frames that agree with the
reference, then the mean of those that agree with that first merge (less noisy than the reference, so the
second test tells noise from misalignment better).

``method="tiles"`` (beyond the paper) merges tile by tile in the frequency domain instead (in the spirit of
Hasinoff et al. 2016, "HDR+"), after the same per-pixel test. In each tile (_TILE pixels square,
overlapping by half, raised-cosine windows), every frame weighs g_i at the spatial frequencies where it
agrees with the anchor and less where it differs by more than its noise: a frame misaligned by a fraction
of a pixel still averages its coarse detail, while the fine texture that it would blur comes from the
frames that agree. Its first pass merges the frames' grey against the reference's, the second the colour
frames against that grey merge. It keeps finer detail, at several times the cost (docs/merge.md; the
designs measured: docs/findings.md).

The image is merged a band of rows at a time, so that a 12-megapixel burst needs no float copy of all its
frames. The gains and the noise model are whole-image statistics taken from a sample grid (_SAMPLE_STRIDE,
sparser for large images) before the bands are merged.

Exposure fusion: the merged linear image shown at every exposure level of the burst (frames whose gains
are close form one level), fused by Mertens et al.'s method (noise-free exposure fusion, as the paper's
Fig. 10); as the levels come from one merge, the fusion is as free of noise and ghosts as the merge.
mertens_fusion computes what OpenCV's MergeMertens does with all three weights on (its default leaves
well-exposedness off: ../shared/NOTES.md) from 8-bit levels, holding one level's pyramids at a time.
"""

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
import scipy.fft
from numpy.lib.stride_tricks import sliding_window_view

from ..types import CHI2_MEDIAN, CLIP_LEVEL, GAMMA
from . import MERGE_METHODS
from .align import AlignedBurst

_SAMPLE_STRIDE = 4  # px: gains and the noise model are taken from every 4th pixel of every 4th row ...
_SAMPLE_PIXELS = 2**16  # ... or a sparser grid of about this many pixels per frame
_NOISE_BINS = 16  # brightness bins of the noise model's fit ...
_NOISE_SAMPLES = 2**18  # ... of about this many differences
_CONSISTENT = 3.0  # a frame agrees with the anchor up to this mean squared difference, in noise units ...
_CONSISTENCY_WINDOW = 3  # ... over a square of this side, pixels
_TILE = 16  # px: side of the merge's tiles, which overlap by half
_WIENER = 32.0  # a frequency's difference to the anchor weighs a frame down from this many times its noise
_EMPTY_WEIGHT = 1e-6  # the anchor's own weight in a tile: what is kept where every frame is left out
_BAND_VALUES = 2**23  # values merged at a time (frames x channels x pixels, or x tile pixels: 32 MB of float32)
_BLACK = 1e-6  # linear light below which a colour has no hue to keep
# rows around a band of the pixel merge: each of its two consistency windows reaches half a window beyond
# the rows it scores
_MARGIN_ROWS = 2 * (_CONSISTENCY_WINDOW // 2)
_LEVEL_GAP_EV = 0.25  # sorted gains further apart than this (stops) start a new exposure level
_WEIGHT_BAND_ROWS = 64  # rows of an exposure's fusion weight computed at a time (their arrays stay in cache)
_THREADS = 2  # bands of the pixel merge, or chunks of the tile merge's tiles, at once (NumPy releases the GIL)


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
        noise: the noise model estimated from the frames.
    """

    gains: np.ndarray
    denoised: np.ndarray
    fused: np.ndarray
    levels_ev: tuple[float, ...]
    gain_source: str
    radiance: np.ndarray | None
    noise: "NoiseModel"


def _linear_table(peak: int) -> np.ndarray:
    """(peak + 1,) float32 linear light ``(code / peak) ** GAMMA`` of every code."""
    return ((np.arange(peak + 1) / peak) ** GAMMA).astype(np.float32)


def _linear(codes: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Linear light of (..., 3) uint8/uint16 codes by their look-up table (_linear_table), float32."""
    if codes.dtype == np.uint8:  # cv2.LUT: 8-bit codes only, much faster than indexing
        return cv2.LUT(codes.reshape(-1, codes.shape[-1]), table[:, None]).reshape(codes.shape)
    return table[codes]


def _per_frame(values: np.ndarray, ndim: int) -> np.ndarray:
    """(F,) values as float32 (F, 1, ...) of ``ndim`` dimensions, to broadcast over each frame."""
    return values.astype(np.float32).reshape(-1, *[1] * (ndim - 1))


def _normalised(linear: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """(F, 3, ...) normalised frames ``N_i = linear_i / g_i`` of (F, ..., 3) linear frames, channels first
    (the per-pixel sums over frames and channels run faster so), in one pass."""
    frames = np.moveaxis(linear, -1, 1)
    return np.divide(frames, _per_frame(gains, frames.ndim), out=np.empty(frames.shape, np.float32))


def _normalised_codes(codes: np.ndarray, table: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """(F, 3, ...) normalised frames of (F, ..., 3) uint8/uint16 codes, as ``_normalised(_linear(codes, table),
    gains)``; 8-bit codes by one look-up per frame and channel in a table divided by the frame's gain."""
    if codes.dtype != np.uint8:
        return _normalised(_linear(codes, table), gains)
    normalised = np.empty((codes.shape[0], 3, *codes.shape[1:-1]), np.float32)
    for frame, gain, out in zip(codes, gains, normalised):
        frame_table = table[:, None] / np.float32(gain)
        for plane, channel in zip(cv2.split(frame), out):
            cv2.LUT(plane, frame_table, dst=channel)
    return normalised


def _usable(codes: np.ndarray, valid: np.ndarray, level: float, peak: int) -> np.ndarray:
    """(F, ...) bool: seen (``valid``) and no channel clipped (within ``level`` of 0 or 1).

    One OpenCV range test of all three channels (faster than NumPy's channel minimum and maximum).
    """
    darkest, brightest = math.floor(level * peak) + 1, math.ceil((1.0 - level) * peak) - 1  # unclipped codes
    pixels = codes.reshape(-1, codes.shape[-2], 3)
    unclipped = cv2.inRange(pixels, (darkest,) * 3, (brightest,) * 3)  # 255 where every channel is in range
    usable = cv2.bitwise_and(unclipped, valid.reshape(pixels.shape[:2]).view(np.uint8))  # 0 or 1
    return usable.view(bool).reshape(valid.shape)


def exposure_gains(linear: np.ndarray, usable: np.ndarray, reference: int) -> np.ndarray:
    """(F,) linear gain of every frame relative to the reference (1 for the reference itself).

    Args:
        linear: (F, 3, H, W) aligned frames in linear light (a sample of their pixels will do).
        usable: (F, H, W) bool, seen and unclipped.
        reference: index of the reference frame.

    A frame with too few pixels usable in both it and the reference (under 1 %)
    gets the gain of its nearest neighbour in capture order that has one.
    """
    gains = np.full(len(linear), np.nan)
    for i in range(len(linear)):
        both = usable[i] & usable[reference]
        if i == reference:
            gains[i] = 1.0
        elif both.mean() >= 0.01:
            ratio = linear[i][:, both] / np.maximum(linear[reference][:, both], 1e-6)
            gains[i] = float(np.median(ratio))
    known = np.flatnonzero(np.isfinite(gains))
    for i in np.flatnonzero(~np.isfinite(gains)):
        gains[i] = gains[known[np.argmin(np.abs(known - i))]]
    return gains


@dataclass(frozen=True)
class NoiseModel:
    """The burst's noise, estimated from its own frames: a normalised linear value N of a frame of exposure gain
    g has the variance ``(shot * N + floor) / g`` (shot noise, and a floor of read and quantisation noise)."""

    shot: float
    floor: float

    def variance(self, level: np.ndarray, gain: np.ndarray | float) -> np.ndarray:
        """The variance of normalised values ``level`` (any shape, float32) of frames of this gain (broadcast)."""
        return np.maximum(level, 0.0) * (self.shot / gain) + self.floor / gain

    def variance_plus(self, level: np.ndarray, gain: float, plus: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``variance(level, gain) + plus`` written into ``out``, for ``level`` not negative (all (..., W) float32,
        contiguous): two passes (OpenCV's scaled sum, then the floor) instead of variance's four."""
        rows = (-1, level.shape[-1])
        cv2.scaleAdd(level.reshape(rows), self.shot / gain, plus.reshape(rows), dst=out.reshape(rows))
        out += np.float32(self.floor / gain)
        return out


def estimate_noise(normalised: np.ndarray, usable: np.ndarray, gains: np.ndarray, reference: int,
                   peak: int) -> NoiseModel:
    """The noise model of the frames, from their differences to the reference.

    Args:
        normalised: (F, 3, H, W) normalised linear frames (a sample of their pixels will do).
        usable: (F, H, W) bool, seen and unclipped.
        gains: (F,) exposure gains.
        reference: index of the reference frame.
        peak: the code of full scale (the floor is at least one code's quantisation noise at mid-grey).

    Where a frame and the reference are both usable, their difference has the variance of both. Its median
    in each of _NOISE_BINS brightness bins (robust to misaligned and moving pixels) is fitted by
    ``shot * N + floor``, least squares, neither below its least value.
    """
    least_floor = (GAMMA * 0.5 ** (GAMMA - 1.0) / peak) ** 2 / 12.0
    levels, scaled = [], []
    for i in range(len(normalised)):
        both = usable[i] & usable[reference]
        if i != reference and both.any():
            difference = normalised[i][:, both] - normalised[reference][:, both]
            levels.append(normalised[reference][:, both].reshape(-1))
            scaled.append(np.square(difference).reshape(-1) / float(1.0 / gains[i] + 1.0))
    if not levels:
        return NoiseModel(0.0, least_floor)
    level, value = np.concatenate(levels), np.concatenate(scaled) / CHI2_MEDIAN
    stride = max(1, level.size // _NOISE_SAMPLES)
    level, value = level[::stride], value[::stride]
    order = np.argsort(level, kind="stable")
    bins = [chunk for chunk in np.array_split(order, _NOISE_BINS) if chunk.size > 0]
    centres = np.array([float(np.median(level[chunk])) for chunk in bins])
    variances = np.array([float(np.median(value[chunk])) for chunk in bins])
    if len(bins) < 2 or np.ptp(centres) <= 0:
        return NoiseModel(float(max(np.median(variances / np.maximum(centres, 1e-6)), 0.0)), least_floor)
    shot, floor = np.linalg.lstsq(np.stack([centres, np.ones_like(centres)], axis=1), variances, rcond=None)[0]
    return NoiseModel(float(max(shot, 0.0)), float(max(floor, least_floor)))


def _weighted_sum(weights: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Per-pixel weighted sum (3, ...) of (F, 3, ...) frames with (F, ...) weights (broadcast against a frame).

    Accumulated a frame at a time: the running sum stays in cache, and each frame is read once (faster
    than multiplying all frames and summing the products).
    """
    summed = frames[0] * weights[0]
    product = np.empty_like(summed)
    for frame, weight in zip(frames[1:], weights[1:]):
        summed += np.multiply(frame, weight, out=product)
    return summed


def _weighted_mean(weights: np.ndarray, normalised: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel weighted mean (3, ...) of (F, 3, ...) frames with (F, ...) weights, and the weights' sum (...)."""
    total = weights.sum(axis=0)
    summed = _weighted_sum(weights, normalised)
    summed /= np.maximum(total, 1e-12)
    return summed, total


def _consistent(normalised: np.ndarray, gains: np.ndarray, anchor: np.ndarray, anchor_share: float,
                noise: NoiseModel) -> np.ndarray:
    """(F, H, W) bool: where each of the (F, 3, H, W) normalised frames agrees with the anchor (3, H, W).

    Agrees: the squared difference in units of its expected variance (the frame's, and the anchor's as
    ``anchor_share`` of a reference frame's), averaged over the channels and a _CONSISTENCY_WINDOW square,
    is at most _CONSISTENT. Both are clamped to the reference's unclipped range first, so that a clipped
    anchor agrees with any value beyond its clipping (a darker frame's highlight) and with nothing inside
    its range (an object moving in front of it).
    """
    low, high = CLIP_LEVEL**GAMMA, (1.0 - CLIP_LEVEL) ** GAMMA
    anchor_variance = noise.variance(anchor, 1.0)
    anchor_variance *= anchor_share
    clamped_anchor = np.clip(anchor, low, high)
    scores = np.empty(normalised.shape[:1] + normalised.shape[2:], np.float32)
    window = (_CONSISTENCY_WINDOW, _CONSISTENCY_WINDOW)
    difference, variance = np.empty_like(anchor), np.empty_like(anchor)
    for i, frame in enumerate(normalised):
        np.clip(frame, low, high, out=difference)
        difference -= clamped_anchor
        np.square(difference, out=difference)
        difference /= noise.variance_plus(frame, float(gains[i]), anchor_variance, out=variance)
        score = np.add(difference[0], difference[1], out=scores[i])  # the channels' mean, as np.mean sums it
        score += difference[2]
        score /= np.float32(3.0)
        cv2.blur(score, window, dst=score, borderType=cv2.BORDER_REPLICATE)
    return scores <= _CONSISTENT


def _tile_window() -> np.ndarray:
    """(T, T) float32 raised-cosine window of a _TILE-pixel tile; tiles overlapping by half sum to 1."""
    ramp = (0.5 - 0.5 * np.cos(2.0 * math.pi * (np.arange(_TILE) + 0.5) / _TILE)).astype(np.float32)
    return ramp[:, None] * ramp[None, :]


def _squared_difference(spectra: np.ndarray, anchor_spectra: np.ndarray) -> np.ndarray:
    """(F, rows, columns, T, T // 2 + 1) squared magnitude of every frame's spectral difference to the anchor,
    summed over the channels, of complex spectra (F, C, rows, columns, T, T // 2 + 1) and (C, ...); a frame at
    a time."""
    distance = np.empty(spectra.shape[:1] + spectra.shape[2:], np.float32)
    for frame, out in zip(spectra, distance):
        difference = frame - anchor_spectra
        np.sum(np.square(difference.real) + np.square(difference.imag), axis=0, out=out)
    return distance


@dataclass
class _Band:
    """A band of rows of the frames, ready to merge: which image rows it holds (replicated beyond the image's
    edges), the normalised frames, where they are usable and the per-pixel first merge."""

    rows: np.ndarray  # (h,) image rows of the band's pixels
    normalised: np.ndarray  # (F, 3, h, w) normalised linear frames
    unclipped: np.ndarray  # (F, h, w) bool: seen and unclipped
    usable: np.ndarray  # (F, h, w) bool: seen, unclipped and consistent with the reference
    mean: np.ndarray  # (3, h, w): the usable frames' mean (weights g_i), the reference where none is usable


def _tiles(image: np.ndarray) -> np.ndarray:
    """(..., rows, columns, T, T) view of the tiles of (..., h, w) images, overlapping by half."""
    half = _TILE // 2
    return sliding_window_view(image, (_TILE, _TILE), axis=(-2, -1))[..., ::half, ::half, :, :]


def _overlap_added(tiles: np.ndarray) -> np.ndarray:
    """(C, h, w) sum of (C, rows, columns, T, T) tiles overlapping by half, h = (rows + 1) * T / 2 (w alike)."""
    half = _TILE // 2
    channels, rows, columns = tiles.shape[:3]
    blocks = np.zeros((channels, rows + 1, columns + 1, half, half), np.float32)  # the image in half tiles
    for down in (0, 1):
        for right in (0, 1):
            blocks[:, down: down + rows, right: right + columns] += tiles[
                ..., down * half: (down + 1) * half, right * half: (right + 1) * half]
    return blocks.transpose(0, 1, 3, 2, 4).reshape(channels, (rows + 1) * half, (columns + 1) * half)


def _band(aligned: AlignedBurst, table: np.ndarray, gains: np.ndarray, noise: NoiseModel, rows: np.ndarray,
          columns: np.ndarray | None = None) -> _Band:
    """The band of the aligned frames at these image rows and columns (indices, replicated at the edges; None:
    every column as it is)."""
    codes = np.take(aligned.codes, rows, axis=1)  # C-contiguous, as cv2 wants
    seen = aligned.seen_rows(rows)
    if columns is not None:
        codes, seen = np.take(codes, columns, axis=2), np.take(seen, columns, axis=2)
    normalised = _normalised_codes(codes, table, gains)
    unclipped = _usable(codes, seen, CLIP_LEVEL, aligned.peak)
    reference = normalised[aligned.reference]
    consistent = _consistent(normalised, gains, reference, 1.0, noise)
    consistent[aligned.reference] = True
    usable = unclipped & consistent
    mean, total = _weighted_mean(usable * _per_frame(gains, 3), normalised)
    return _Band(rows, normalised, unclipped, usable, np.where(total > 0, mean, reference))


def _pixel_merge(aligned: AlignedBurst, table: np.ndarray, gains: np.ndarray, noise: NoiseModel) -> np.ndarray:
    """The frames merged pixel by pixel, (3, H, W) normalised linear light, in two passes.

    First the mean of the frames consistent with the reference (the band's mean), then the mean of the frames
    consistent with that first merge (its noise about 1 / sum(g_i) of the reference's, so this test tells
    noise from misalignment better); the reference is always in where usable. A band of rows at a time
    (_THREADS bands at once), each with _MARGIN_ROWS rows around it for the consistency windows.
    """
    n_frames, height, width = aligned.codes.shape[:3]
    merged = np.empty((3, height, width), np.float32)
    share = 1.0 / float(np.sum(gains))
    rows_per_band = max(1, _BAND_VALUES // (n_frames * 3 * width))

    def merge_band(top: int) -> None:
        bottom = min(height, top + rows_per_band)
        rows = np.clip(np.arange(top - _MARGIN_ROWS, bottom + _MARGIN_ROWS), 0, height - 1)
        band = _band(aligned, table, gains, noise, rows)
        agree = band.unclipped & _consistent(band.normalised, gains, band.mean, share, noise)
        agree[aligned.reference] = band.unclipped[aligned.reference]
        mean, total = _weighted_mean(agree * _per_frame(gains, 3), band.normalised)
        own = slice(_MARGIN_ROWS, _MARGIN_ROWS + bottom - top)
        merged[:, top:bottom] = np.where(total > 0, mean, band.mean)[:, own]

    with ThreadPoolExecutor(max_workers=_THREADS) as pool:
        list(pool.map(merge_band, range(0, height, rows_per_band)))
    return merged


def _wiener_tiles(frame_tiles: np.ndarray, usable_share: np.ndarray, anchor_tiles: np.ndarray, gains: np.ndarray,
                  noise: NoiseModel, anchor_share: float, channel_noise: float) -> np.ndarray:
    """Tiles of frames merged against an anchor's: (C, rows, columns, T, T).

    Args:
        frame_tiles: (F, C, rows, columns, T, T) tiles of normalised linear frames (colour or grey), showing the
            anchor where not usable.
        usable_share: (F, rows, columns): the share of each frame's tile that is usable.
        anchor_tiles: (C, rows, columns, T, T) what the frames are compared with (the first anchor, or the first
            merge).
        gains: (F,) exposure gains (a frame's weight, and its noise).
        anchor_share: the anchor's noise variance as a share of a reference frame's.
        channel_noise: the noise variance of the C channels together, in units of one colour channel's.

    In each windowed tile, a frame's weight at a spatial frequency is g_i times the share of its usable
    pixels times ``a / (|D|^2 + a)``: |D|^2 is the frame's squared difference to the anchor there, summed
    over the channels, and a is _WIENER times the expected noise energy of that difference. Frequencies
    where a frame is misaligned or moves are left out of its contribution; where every frame is left out,
    the anchor's own spectrum is kept.
    """
    window = _tile_window()
    spectra = scipy.fft.rfft2(frame_tiles * window)  # (F, C, rows, columns, T, T // 2 + 1)
    anchor_spectra = scipy.fft.rfft2(anchor_tiles * window)
    level = anchor_tiles.mean(axis=(0, -2, -1))  # (rows, columns)
    gains_column = _per_frame(gains, 3)
    noise_energy = (noise.variance(level, gains_column) + anchor_share * noise.variance(level, 1.0)) * float(
        channel_noise * np.square(window).sum())  # (F, rows, columns), of the difference, in the window's spectrum
    allowed = (_WIENER * noise_energy)[..., None, None]
    weights = _squared_difference(spectra, anchor_spectra)
    weights += allowed  # |D|^2 + a, then a / (|D|^2 + a) times g_i and the usable share
    np.divide(allowed, weights, out=weights)
    weights *= (gains_column * usable_share)[..., None, None]
    weights = weights[:, None]  # (F, 1, rows, columns, T, T // 2 + 1): the same for every channel
    merged = _weighted_sum(weights, spectra)
    merged += _EMPTY_WEIGHT * anchor_spectra
    merged /= weights.sum(axis=0) + _EMPTY_WEIGHT
    return scipy.fft.irfft2(merged, s=(_TILE, _TILE))


def _wiener_merge(frames: np.ndarray, usable_share: np.ndarray, anchor: np.ndarray, gains: np.ndarray,
                  noise: NoiseModel, anchor_share: float, channel_noise: float) -> np.ndarray:
    """(C, h, w): (F, C, h, w) frames merged tile by tile against the anchor (C, h, w) (_wiener_tiles), the
    tiles overlap-added; h and w whole numbers of half tiles. The tiles' columns go in _THREADS chunks at once."""
    frame_tiles, anchor_tiles = _tiles(frames), _tiles(anchor)
    bounds = np.linspace(0, frame_tiles.shape[3], _THREADS + 1).round().astype(int)
    chunks = [slice(start, end) for start, end in zip(bounds[:-1], bounds[1:])]

    def merge_chunk(chunk: slice) -> np.ndarray:
        return _wiener_tiles(frame_tiles[:, :, :, chunk], usable_share[:, :, chunk], anchor_tiles[:, :, chunk], gains,
                             noise, anchor_share, channel_noise)

    with ThreadPoolExecutor(max_workers=_THREADS) as pool:
        return _overlap_added(np.concatenate(list(pool.map(merge_chunk, chunks)), axis=2))


def _coloured(grey: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """(3, h, w): the colour (3, h, w) brought to the grey level (1, h, w) (channel mean); grey where it is black."""
    colour_grey = colour.mean(axis=0, keepdims=True)
    return np.where(colour_grey > _BLACK, colour * grey / np.maximum(colour_grey, _BLACK), grey)


def _tile_merge(aligned: AlignedBurst, table: np.ndarray, gains: np.ndarray, noise: NoiseModel) -> np.ndarray:
    """The frames merged, (3, H, W) normalised linear light, in two passes.

    First, the frames' grey (channel mean) against the reference's (the first anchor); then the colour frames
    against that grey merge, coloured by the usable frames' mean. Each pass goes a band of tile rows at a
    time, each band with half a tile of the image around it (replicated beyond the image's edges); a band's
    second pass waits for the next band's first (the first merge of its rows is complete only then).
    """
    n_frames, height, width = aligned.codes.shape[:3]
    half = _TILE // 2
    tile_rows, tile_columns = (height - 1) // half + 2, (width - 1) // half + 2  # every pixel in two tiles
    padded_shape = ((tile_rows + 1) * half, (tile_columns + 1) * half)
    columns = np.clip(np.arange(-half, padded_shape[1] - half), 0, width - 1)
    first, second = np.zeros((1, *padded_shape), np.float32), np.zeros((3, *padded_shape), np.float32)
    first_image = first[:, half: half + height, half: half + width]  # a view: complete once its bands are in
    second_share = 1.0 / float(np.sum(gains))  # the first merge's noise as a share of the reference's (about)

    def first_pass(band: _Band, tile_rows: slice, usable_share: np.ndarray) -> None:
        # the first anchor: the reference, or where it is unusable (clipped) the usable frames' mean
        anchor = np.where(band.usable[aligned.reference][None], band.normalised[aligned.reference], band.mean)
        frames = np.where(band.usable[:, None], band.normalised, anchor[None]).mean(axis=1, keepdims=True)
        first[:, tile_rows] += _wiener_merge(frames, usable_share, anchor.mean(axis=0, keepdims=True), gains, noise,
                                             1.0, 1.0 / 3.0)

    def second_pass(band: _Band, tile_rows: slice, usable_share: np.ndarray) -> None:
        anchor = _coloured(first_image[:, band.rows][:, :, columns], band.mean)
        frames = np.where(band.usable[:, None], band.normalised, anchor[None])
        second[:, tile_rows] += _wiener_merge(frames, usable_share, anchor, gains, noise, second_share, 3.0)

    rows_per_band = max(1, _BAND_VALUES // (n_frames * 3 * tile_columns * _TILE * _TILE))
    waiting = None
    for start in range(0, tile_rows, rows_per_band):
        end = min(tile_rows, start + rows_per_band)
        rows = np.clip(np.arange((start - 1) * half, end * half), 0, height - 1)
        band = _band(aligned, table, gains, noise, rows, columns)
        tiled = (band, slice(start * half, (end + 1) * half), _tiles(band.usable.astype(np.float32)).mean(axis=(-2, -1)))
        first_pass(*tiled)
        if waiting is not None:
            second_pass(*waiting)
        waiting = tiled
    second_pass(*waiting)
    return second[:, half: half + height, half: half + width]


def _level_image(encoded: np.ndarray, scale: float) -> np.ndarray:
    """The 8-bit codes (H, W, 3) of a gamma-encoded image (not negative) scaled by ``scale``: OpenCV scales,
    rounds and saturates at 255 in one pass."""
    return cv2.convertScaleAbs(encoded, alpha=255.0 * scale)


def _mertens_weight(codes: np.ndarray) -> np.ndarray:
    """Mertens et al.'s weight (H, W) float32 of an exposure's (H, W, 3) RGB 8-bit codes: contrast (the grey's
    absolute Laplacian) times saturation (the channels' deviation from their mean) times well-exposedness
    (a Gaussian of sigma 0.2 about mid-grey, per channel), each to the power 1, as OpenCV's MergeMertens.

    Computed in bands of _WEIGHT_BAND_ROWS rows, each with the row on either side that its Laplacian reads: the
    same values as of the whole image, with every array of a band in cache (docs/findings.md).
    """
    height = codes.shape[0]
    weight = np.empty(codes.shape[:2], np.float32)
    for top in range(0, height, _WEIGHT_BAND_ROWS):
        bottom = min(height, top + _WEIGHT_BAND_ROWS)
        start, stop = max(0, top - 1), min(height, bottom + 1)
        weight[top:bottom] = _band_weight(codes[start:stop])[top - start:bottom - start]
    return weight


def _band_weight(codes: np.ndarray) -> np.ndarray:
    """_mertens_weight of (rows, W, 3) codes as a whole image."""
    image = codes.astype(np.float32)
    image *= np.float32(1.0 / 255.0)
    weight = np.abs(cv2.Laplacian(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.CV_32F))
    channels = cv2.split(image)
    del image
    mean = channels[0] + channels[1]
    mean += channels[2]
    mean *= np.float32(1.0 / 3.0)
    saturation, exposedness, term = np.zeros_like(mean), np.zeros_like(mean), np.empty_like(mean)
    for channel in channels:  # (the same operations as OpenCV's, in its order: a grey pixel's weights tie)
        np.subtract(channel, mean, out=term)
        saturation += np.square(term, out=term)
        np.subtract(channel, np.float32(0.5), out=term)
        exposedness += np.square(term, out=term)
    weight *= np.sqrt(saturation, out=saturation)
    exposedness *= np.float32(-1.0 / 0.08)
    weight *= cv2.exp(exposedness, dst=exposedness)
    weight += np.float32(1e-12)
    return weight


def _gaussian_pyramid(image: np.ndarray, top: int) -> list[np.ndarray]:
    """The image and its ``top`` halvings by OpenCV's pyrDown (its buildPyramid; the first is the image itself)."""
    levels = [image]
    for _ in range(top):
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def mertens_fusion(encoded: np.ndarray, scales: list[float]) -> np.ndarray:
    """Mertens et al.'s exposure fusion (H, W, 3) float32 in [0, 1] of a gamma-encoded image (H, W, 3) float32,
    not negative, shown at several exposures (its values times each of ``scales``, as 8-bit codes).

    OpenCV's MergeMertens (weights 1, 1, 1), one exposure at a time: that holds every exposure's pyramids at
    once (docs/findings.md, "The exposure fusion's memory"). The 8-bit exposures are made from ``encoded`` when
    needed. The weights are normalised over the exposures; the exposures' Laplacian pyramids, times their
    weights' Gaussian pyramids, are summed level by level and the sum collapsed.
    """
    height, width = encoded.shape[:2]
    weights = [_mertens_weight(_level_image(encoded, scale)) for scale in scales]
    weight_sum = weights[0].copy()
    for weight in weights[1:]:
        weight_sum += weight
    top = int(math.log2(min(width, height)))  # the pyramids' coarsest level
    fused = None
    for scale, weight in zip(scales, weights):
        image = _level_image(encoded, scale).astype(np.float32)
        image *= np.float32(1.0 / 255.0)
        laplacian = _gaussian_pyramid(image, top)
        del image
        weight /= weight_sum
        weight_levels = _gaussian_pyramid(weight, top)
        for level in range(top + 1):
            if level < top:  # the level above is still Gaussian
                laplacian[level] -= cv2.pyrUp(laplacian[level + 1], dstsize=laplacian[level].shape[1::-1])
            cv2.multiply(laplacian[level], cv2.merge([weight_levels[level]] * 3), dst=laplacian[level])
        if fused is None:
            fused = laplacian
        else:
            for level in range(top + 1):
                fused[level] += laplacian[level]
        del laplacian, weight_levels
    for level in range(top, 0, -1):
        fused[level - 1] += cv2.pyrUp(fused[level], dstsize=fused[level - 1].shape[1::-1])
    image = fused[0]
    np.clip(image, 0.0, 1.0, out=image)
    return image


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


def merge(aligned: AlignedBurst, exposure_times_s: tuple[float, ...] | None = None,
          on_denoised: Callable[[np.ndarray], None] = lambda denoised: None, method: str = "pixels") -> MergedBurst:
    """Exposure gains, the noise model, the denoised reference, the exposure fusion and (with exposure times)
    the radiance.

    Args:
        aligned: the aligned frames.
        exposure_times_s: every frame's exposure time (EXIF), or None: the gains are then estimated.
        on_denoised: called with the denoised image (H, W, 3) as soon as it is made, before the fusion
            (e.g. to start work on it beside the fusion).
        method: "pixels" (each pixel's frames merged, two passes) or "tiles" (tile by tile and frequency by
            frequency: finer detail where frames are misaligned by a fraction of a pixel, several times slower).
    """
    if method not in MERGE_METHODS:
        raise ValueError(f"unknown merge method {method!r}: use one of {', '.join(MERGE_METHODS)}")
    n_frames, height, width = aligned.codes.shape[:3]
    peak, reference = aligned.peak, aligned.reference
    table = _linear_table(peak)

    stride = max(_SAMPLE_STRIDE, int(np.ceil(np.sqrt(height * width / _SAMPLE_PIXELS))))
    sample = (slice(None), slice(None, None, stride), slice(None, None, stride))
    sample_codes = np.ascontiguousarray(aligned.codes[sample])
    sample_seen = aligned.seen_rows(sample[1])[..., sample[2]]
    sample_linear = _linear(sample_codes, table)
    sample_usable = _usable(sample_codes, sample_seen, CLIP_LEVEL, peak)
    if exposure_times_s is not None:
        times = np.asarray(exposure_times_s, np.float64)
        gains, gain_source = times / times[reference], "exif"
    else:
        gains, gain_source = exposure_gains(np.moveaxis(sample_linear, -1, 1), sample_usable, reference), "estimated"
    noise = estimate_noise(_normalised(sample_linear, gains), sample_usable, gains, reference, peak)

    # (H, W, 3); the merge's (3, H, W) image is freed at once (12 megapixels: 144 MB less under the fusion)
    linear = np.ascontiguousarray(np.moveaxis((_pixel_merge if method == "pixels" else _tile_merge)(
        aligned, table, gains, noise), 0, -1))
    radiance = None if exposure_times_s is None else linear / np.float32(exposure_times_s[reference])
    # gamma-encoded and not clipped above (in place: the linear image is not needed again): every exposure level
    # is this image scaled, (2**level * x) ** (1 / GAMMA) = 2**(level / GAMMA) * x ** (1 / GAMMA)
    encoded = cv2.pow(np.maximum(linear, 0.0, out=linear), 1.0 / GAMMA, dst=linear)
    denoised = np.minimum(encoded, 1.0)
    on_denoised(denoised)
    levels = tuple(sorted(set(exposure_levels(gains, _LEVEL_GAP_EV).tolist())))
    if len(levels) == 1:  # one exposure level: the fusion is the denoised image
        return MergedBurst(gains, denoised, denoised, levels, gain_source, radiance, noise)
    # the merged radiance shown at every level's exposure: as noise-free as the merge, and ghost-free with it
    fused = mertens_fusion(encoded, [2.0 ** (level / GAMMA) for level in levels])
    return MergedBurst(gains, denoised, fused, levels, gain_source, radiance, noise)
