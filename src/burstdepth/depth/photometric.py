"""Dense photometric depth: the propagated depth corrected by what every pixel of every frame shows.

Beyond the paper. The sparse points miss surfaces the tracks cannot follow (a weakly textured wall behind near
objects), and the propagation spreads the near objects' depth over them. Here the frames decide there:

1. The frames at a working scale (:func:`working_frames`): linearised (types.GAMMA), brought to the reference's
   exposure by a gain (the median ratio of linear values unclipped in both, after de-rotation), re-encoded
   (after the gain, gamma encoding leaves signal-dependent noise nearly constant) and lightly blurred, so that
   the warps' interpolation smooths them little more.
2. A cost volume over fronto-parallel inverse depths from 0 (infinity) to beyond the nearest sparse points
   (:func:`pixel_cost`). At inverse depth w, every frame is sampled where the de-rotated flow of
   geometry.flow_depth puts the reference pixel, composed with the de-rotation (one bilinear interpolation). Each
   sample's residual is taken to the noise-weighted mean of all the frames' samples there (the reference's among
   them: against the reference alone every frame would share its noise), in multiples of the frame's noise,
   Huber-weighted and capped (an occluded sample, far off, then costs no more than one a little off: without
   the cap the occluded background beside a near object or a thin pole prefers the nearer depth), and averaged
   over the frames that see the pixel, then over 3x3 px.
3. Semi-global aggregation of the volume along 8 directions (Hirschmueller 2008, :func:`semi_global`), winner
   takes all, refined by a parabola through the neighbouring labels.
4. The propagation's energy (depth.propagation) with that depth as a second, dense data term beside the sparse
   points' (:func:`fused_depth`), then the propagation's weighted median: near each sparse point the point
   decides, between and away from them the frames do.

Confidence is the winner's distinctness in the aggregated volume, times the agreement of the fused depth with
the winner, times the frames' fit at the fused depth (low where they disagree beyond their noise: an object that
moves, a reflection). Never worse than the start: where the result's photometric cost is above the propagated depth's,
the propagated depth is kept and a note says so.
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..geometry.camera import scaled_intrinsics
from ..types import CLIP_LEVEL, GAMMA, Burst, Reconstruction
from .derotate import derotation_homography
from .median_filter import MedianConfig, weighted_median
from .propagation import PropagationConfig, solve_coarse_to_fine, splat

_BLUR_PX = 0.7  # sigma of the blur of the working frames, px
_GAIN_STRIDE = 2  # px, sampling step of the pixels that estimate a frame's gain
_MIN_GAIN_PIXELS = 256  # fewer pixels unclipped in both a frame and the reference: the gain is taken as 1
_MIN_NOISE = 1e-3  # floor of a frame's residual spread, encoded units
_MAD_TO_SIGMA = 1.4826
_REACH = 1  # px: a bilinear sample reaches the 2x2 pixels around it, within 1 px of the nearest
HUBER = 2.0  # residuals beyond this many noise sigmas weigh less
_THREADS = 2  # the cost volume's labels are computed on this many threads
_POOL_PX = 3  # the per-pixel cost is box-averaged over this square before the aggregation
_LABEL_MARGIN = 0.15  # the labels reach this share of the sparse points' range beyond their nearest
# the confidence's three factors (their scales measured on bursts apart from the benchmarks':
# benchmarks/bench_photometric_confidence.py, docs/photometric_confidence.md)
_DISTINCT_SCALE = 0.25  # a runner-up this much above the winner in the aggregated volume: distinctness 1 - 1/e
_AGREEMENT_LABELS = 1.0  # a fused depth this many label steps from the semi-global winner: confidence x exp(-1/2)
_MISFIT_ONSET = 0.6  # a mean sample cost at the fused depth above this (frames that disagree: a moving object) ...
_MISFIT_WIDTH = 0.1  # ... lowers the confidence, by exp(-1/2) this much above it
_FAR_OUTLIER_SHARE = 0.005  # the result's farthest pixels, this share of them, are brought to the next nearest


@dataclass(frozen=True)
class PhotometricConfig:
    scale: float = 0.5  # working scale of the cost volume and its aggregation
    labels: int = 64  # fronto-parallel inverse depths
    small_step: float = 0.15  # P1: a label step of one between neighbours, in units of the per-pixel cost
    large_step: float = 1.5  # P2: a larger step
    edge_contrast: float = 0.04  # colour difference (RGB in [0, 1]) across which P2 is halved
    dense_weight: float = 1.0  # weight of the semi-global depth per pixel in the fused energy (a sparse point: c1)
    cost_cap: float = 1.0  # a sample's cost at most this (the Huber cost of sqrt(2) noise sigmas)
    # where the tracks miss much of the image, the pixels farther than this share of the long side from every sparse
    # point are taken as one plane (depth.plane_fill, docs/plane_fill.md); 0: no fill
    plane_fill_radius: float = 0.05

    def __post_init__(self):
        if not 0.0 < self.scale <= 1.0:
            raise ValueError(f"the photometric working scale must be in (0, 1], got {self.scale}")
        if self.labels < 3:
            raise ValueError(f"the photometric refinement needs at least 3 labels, got {self.labels}")
        if not (0.0 <= self.small_step <= self.large_step and self.edge_contrast > 0 and self.dense_weight > 0
                and self.cost_cap > 0):
            raise ValueError("the photometric penalties need 0 <= P1 <= P2, and a positive edge contrast, dense "
                             f"weight and cost cap, got {self.small_step}, {self.large_step}, {self.edge_contrast}, "
                             f"{self.dense_weight}, {self.cost_cap}")
        if not 0.0 <= self.plane_fill_radius < 1.0:
            raise ValueError(f"the photometric plane fill's radius must be in [0, 1) of the long side, got {self.plane_fill_radius}")


@dataclass(frozen=True)
class Frames:
    """The frames at the working scale, brought to the reference's exposure.

    Attributes:
        encoded: (F, h, w) float32 grey, gamma-encoded after the exposure gain, blurred.
        usable: (F, h, w) float32 1 where unclipped, else 0.
        sample_mask: (F, h, w) uint8 255 where a bilinear sample nearest to the pixel reaches only usable pixels
            inside the frame, else 0 (sampled at the nearest pixel, it tells a bilinear sample's usability).
        derotations: (F, 3, 3) homographies K R_i K^-1 from de-rotated to frame pixels.
        translations: (F, 3) de-rotated translations t'_i.
        K: (3, 3) intrinsics at the working scale.
        reference: index of the reference frame.
        noise: (F,) each frame's residual spread (1 until :func:`with_noise_levels`), encoded units.
    """

    encoded: np.ndarray
    usable: np.ndarray
    sample_mask: np.ndarray
    derotations: np.ndarray
    translations: np.ndarray
    K: np.ndarray
    reference: int
    noise: np.ndarray

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) px."""
        return self.encoded.shape[2], self.encoded.shape[1]


def working_frames(burst: Burst, reconstruction: Reconstruction, scale: float) -> Frames:
    """Reduce, linearise, gain-normalise, re-encode and blur the frames (see the module docstring)."""
    width, height = burst.size
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    K = scaled_intrinsics(burst.K, (size[0] / width, size[1] / height))
    kernel = np.ones((2 * _REACH + 1,) * 2, np.uint8)
    inner = (slice(_REACH, -_REACH),) * 2

    def reduced(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # linear grey, usable, sample mask
        image = cv2.resize(burst.frame(i), size, interpolation=cv2.INTER_AREA)
        usable = np.all((image > CLIP_LEVEL) & (image < 1.0 - CLIP_LEVEL), axis=-1).astype(np.float32)
        sample_mask = np.zeros(usable.shape, np.uint8)
        sample_mask[inner] = cv2.erode((usable * 255).astype(np.uint8), kernel)[inner]
        return np.power(np.clip(image, 0.0, 1.0), np.float32(GAMMA)).mean(axis=-1), usable, sample_mask

    with ThreadPoolExecutor(max_workers=_THREADS) as pool:  # NumPy and OpenCV release the GIL
        linear, usable, sample_mask = (np.stack(arrays) for arrays in zip(*pool.map(reduced, range(burst.n_frames))))
    frames = Frames(linear, usable, sample_mask, *_camera_geometry(K, reconstruction), K, burst.reference,
                    np.ones(burst.n_frames))
    at_infinity = np.float32(0.0)  # de-rotated: near enough for a gain
    reference = linear[burst.reference][::_GAIN_STRIDE, ::_GAIN_STRIDE]

    def encoded(i: int) -> np.ndarray:  # brought to the reference's exposure, gamma-encoded, blurred
        gain = 1.0
        if i != burst.reference:
            value, both = sample_frame(frames, i, at_infinity)
            both = both[::_GAIN_STRIDE, ::_GAIN_STRIDE] > 0
            if both.sum() >= _MIN_GAIN_PIXELS:
                gain = np.median(reference[both] / np.maximum(value[::_GAIN_STRIDE, ::_GAIN_STRIDE][both], 1e-6))
        return cv2.GaussianBlur(np.power(np.maximum(linear[i] * np.float32(gain), 0.0), np.float32(1.0 / GAMMA)),
                                (0, 0), _BLUR_PX)

    with ThreadPoolExecutor(max_workers=_THREADS) as pool:
        return replace(frames, encoded=np.stack(list(pool.map(encoded, range(burst.n_frames)))))


def _camera_geometry(K: np.ndarray, reconstruction: Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3, 3) de-rotations K R_i K^-1 and (F, 3) de-rotated translations R_i^T t_i of the reconstruction's
    cameras, for intrinsics K."""
    derotations = np.stack([derotation_homography(K, R) for R in reconstruction.cam_from_world_R])
    translations = np.stack([R.T @ t for R, t in zip(reconstruction.cam_from_world_R,
                                                      reconstruction.cam_from_world_t)])
    return derotations, translations


def with_cameras(frames: Frames, reconstruction: Reconstruction) -> Frames:
    """The frames with the de-rotations and de-rotated translations of the reconstruction's cameras."""
    derotations, translations = _camera_geometry(frames.K, reconstruction)
    return replace(frames, derotations=derotations, translations=translations)


def others_of(frames: Frames) -> list[int]:
    """The frames other than the reference."""
    return [i for i in range(len(frames.encoded)) if i != frames.reference]


def flow_coefficients(frames: Frames, i: int, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.float32]:
    """The terms of the de-rotated flow of frame i over the reference pixels of an (h, w) ``shape``: at inverse
    depth w a pixel (x, y) moves to ``(x + w ax / (1 + tz w), y + w ay / (1 + tz w))``; (ax (1, w), ay (h, 1),
    tz), float32, px."""
    height, width = shape
    tx, ty, tz = (np.float32(c) for c in frames.translations[i])
    K = frames.K.astype(np.float32)
    ax = K[0, 0] * tx + (K[0, 2] - np.arange(width, dtype=np.float32)[None, :]) * tz
    ay = K[1, 1] * ty + (K[1, 2] - np.arange(height, dtype=np.float32)[:, None]) * tz
    return ax, ay, tz


def derotated_positions(frames: Frames, i: int, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """De-rotated positions (x, y) of the reference pixels at inverse depths w (h, w) in frame i; each (h, w)
    float32, px."""
    w = np.asarray(w, np.float32)
    ax, ay, tz = flow_coefficients(frames, i, w.shape)
    denominator = 1.0 + tz * w
    x = np.arange(w.shape[1], dtype=np.float32)[None, :]
    y = np.arange(w.shape[0], dtype=np.float32)[:, None]
    return x + w * ax / denominator, y + w * ay / denominator


def warped(frames: Frames, i: int, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame i sampled where inverse depths w (h, w) put the reference pixels: value (h, w) and usability
    (h, w), 1 where usable in both the frame and the reference."""
    derotated_x, derotated_y = derotated_positions(frames, i, w)
    H = frames.derotations[i].astype(np.float32)
    projective = H[2, 0] * derotated_x + H[2, 1] * derotated_y + H[2, 2]
    map_x = (H[0, 0] * derotated_x + H[0, 1] * derotated_y + H[0, 2]) / projective
    map_y = (H[1, 0] * derotated_x + H[1, 1] * derotated_y + H[1, 2]) / projective
    value = cv2.remap(frames.encoded[i], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return value, _usable(frames, cv2.remap(frames.sample_mask[i], map_x, map_y, cv2.INTER_NEAREST,
                                            borderMode=cv2.BORDER_CONSTANT, borderValue=0))


def _usable(frames: Frames, sampled_mask: np.ndarray) -> np.ndarray:
    """(h, w) float32 1 where a sampled frame's (h, w) sample mask and the reference are usable, else 0."""
    return (sampled_mask == 255) * frames.usable[frames.reference]


def with_noise_levels(frames: Frames, w: np.ndarray) -> Frames:
    """The frames with each one's noise: the robust spread of its residual to the reference at w (h, w)."""
    noise = np.ones(len(frames.encoded))
    reference = frames.encoded[frames.reference]
    for i in others_of(frames):
        value, usable = warped(frames, i, w)
        residual = (value - reference)[usable > 0]
        if residual.size:
            noise[i] = max(_MAD_TO_SIGMA * float(np.median(np.abs(residual - np.median(residual)))), _MIN_NOISE)
    noise[frames.reference] = float(np.median(noise[others_of(frames)])) / np.sqrt(2.0)  # one image's share
    return replace(frames, noise=noise)


def plane_homography(frames: Frames, i: int, w: float) -> np.ndarray:
    """(3, 3) the map from reference pixels to frame i's pixels of the fronto-parallel plane at inverse depth w:
    the de-rotated flow of :func:`flow_coefficients` at a constant w is a scaling and a shift, composed with the de-rotation."""
    tx, ty, tz = frames.translations[i]
    (fx, _, cx), (_, fy, cy), _ = frames.K
    s = 1.0 / (1.0 + tz * w)
    scaled_and_shifted = np.array([[s, 0.0, w * (fx * tx + cx * tz) * s], [0.0, s, w * (fy * ty + cy * tz) * s],
                                   [0.0, 0.0, 1.0]])
    return frames.derotations[i] @ scaled_and_shifted


def sample_frame(frames: Frames, i: int, w: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`warped` at an (h, w) inverse depth map, or at one inverse depth everywhere (a plane, one homography)."""
    if np.ndim(w):
        return warped(frames, i, w)
    homography = plane_homography(frames, i, float(w))
    value = cv2.warpPerspective(frames.encoded[i], homography, frames.size,
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return value, _usable(frames, cv2.warpPerspective(frames.sample_mask[i], homography, frames.size,
                                                      flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0))


def huber(magnitude: np.ndarray) -> np.ndarray:
    """The Huber cost of residual magnitudes in noise units (0 at 0)."""
    inner = np.minimum(magnitude, HUBER)
    return 0.5 * inner**2 + HUBER * (magnitude - inner)


def pixel_cost(frames: Frames, w: np.ndarray | float, cap: float = np.inf) -> np.ndarray:
    """(h, w) float32 the mean Huber cost, each sample's at most ``cap``, over the frames that see each reference
    pixel at inverse depths w ((h, w), or one for every pixel): each sample's residual to the noise-weighted mean
    of all the samples there, the reference's among them, in units of its frame's noise."""
    reference = frames.reference
    samples = [(frames.encoded[reference], frames.usable[reference], frames.noise[reference])]
    samples += [(*sample_frame(frames, i, w), frames.noise[i]) for i in others_of(frames)]
    weighted_sum = np.zeros(frames.encoded.shape[1:], np.float32)
    total_weight = np.zeros_like(weighted_sum)
    for value, usable, noise in samples:  # frame by frame: each (h, w) array stays in the cache
        weight = usable * np.float32(1.0 / noise**2)
        total_weight += weight
        weighted_sum += weight * value
    mean = weighted_sum / np.maximum(total_weight, np.float32(1e-12))
    cost = np.zeros_like(weighted_sum)
    seen = np.zeros_like(weighted_sum)
    for value, usable, noise in samples:
        cost += np.minimum(huber(np.abs(value - mean) * np.float32(1.0 / noise)), np.float32(cap)) * usable
        seen += usable
    return cost / np.maximum(seen, np.float32(1.0))


_DIRECTIONS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))  # (dy, dx) of the paths


def semi_global(volume: np.ndarray, guide: np.ndarray, config: PhotometricConfig) -> np.ndarray:
    """(h, w, L) float32: per-pixel costs (h, w, L) summed over the 8 directions' paths, each path's cost
    ``C(p, l) + min(L(p - r, l), L(p - r, l +- 1) + P1, min_k L(p - r, k) + P2(p)) - min_k L(p - r, k)`` with P2
    lowered across the (h, w, 3) guide's colour edges."""
    total = np.zeros_like(volume)
    p1 = np.float32(config.small_step)
    for dy, dx in _DIRECTIONS:
        previous_colour = np.roll(guide, (dy, dx), axis=(0, 1))  # the colour of each pixel's predecessor
        contrast = np.sqrt(np.sum((guide - previous_colour) ** 2, axis=-1))
        p2 = (config.large_step / (1.0 + contrast / config.edge_contrast)).astype(np.float32)
        along_rows = dy == 0  # a path along the rows; else along the columns, shifted by dx per step
        cost = volume if along_rows else volume.transpose(1, 0, 2)
        penalty = p2 if along_rows else p2.T
        step, shift = (dx, 0) if along_rows else (dy, dx)
        paths = np.empty_like(cost)
        previous = None
        for column in range(cost.shape[1]) if step > 0 else range(cost.shape[1] - 1, -1, -1):
            if previous is None:
                paths[:, column] = cost[:, column]
            else:
                if shift:
                    previous = np.roll(previous, shift, axis=0)
                    previous[0 if shift > 0 else -1] = 0.0  # a path entering at the border starts afresh
                best = previous.min(axis=1, keepdims=True)
                candidates = np.minimum(previous, best + penalty[:, column, None])
                candidates[:, 1:] = np.minimum(candidates[:, 1:], previous[:, :-1] + p1)
                candidates[:, :-1] = np.minimum(candidates[:, :-1], previous[:, 1:] + p1)
                paths[:, column] = cost[:, column] + candidates - best
            previous = paths[:, column]
        total += paths if along_rows else paths.transpose(1, 0, 2)
    return total


def sub_label_winner(volume: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(h, w) float32 the least-cost label of an (h, w, L) volume, refined by a parabola through its neighbours."""
    n_labels = len(labels)
    best = np.argmin(volume, axis=-1)
    inner = np.clip(best, 1, n_labels - 2)
    left, centre, right = (np.take_along_axis(volume, (inner + k)[..., None], axis=-1)[..., 0] for k in (-1, 0, 1))
    curvature = np.maximum(left + right - 2.0 * centre, 1e-9)
    offset = np.where(best == inner, np.clip(0.5 * (left - right) / curvature, -0.5, 0.5), 0.0)
    return (labels[best] + offset * (labels[1] - labels[0])).astype(np.float32)


def distinctness(volume: np.ndarray, scale: float = _DISTINCT_SCALE) -> np.ndarray:
    """(h, w) float32 in [0, 1): ``1 - exp(-m / scale)`` for the margin m by which the runner-up label, two or
    more labels from the winner, is above the winner in the aggregated (h, w, L) volume."""
    best = np.argmin(volume, axis=-1)[..., None]
    winner = np.take_along_axis(volume, best, axis=-1)[..., 0]
    others = volume.copy()
    for step in (-1, 0, 1):  # the winner and its neighbours out
        np.put_along_axis(others, np.clip(best + step, 0, volume.shape[-1] - 1), np.inf, axis=-1)
    margin = others.min(axis=-1) - winner
    return (1.0 - np.exp(-np.maximum(margin, 0.0) / scale)).astype(np.float32)


def photometric_confidence(aggregated: np.ndarray, winner: np.ndarray, fused: np.ndarray, sample_cost: np.ndarray,
                           label_step: float, distinct_scale: float = _DISTINCT_SCALE,
                           misfit_onset: float = _MISFIT_ONSET) -> np.ndarray:
    """(h, w) float32 in [0, 1] at the working scale (see the module docstring), from the aggregated (h, w, L)
    volume, its (h, w) sub-label winner, the (h, w) fused inverse depth, the (h, w) :func:`pixel_cost` at it and
    the labels' inverse-depth step; the scales of :func:`distinctness` and of the misfit as given."""
    apart = (fused - winner) / (_AGREEMENT_LABELS * label_step)
    misfit = np.maximum(cv2.blur(sample_cost, (_POOL_PX, _POOL_PX), borderType=cv2.BORDER_REFLECT) - misfit_onset,
                        0.0) / _MISFIT_WIDTH
    return (distinctness(aggregated, distinct_scale) * np.exp(-0.5 * (apart**2 + misfit**2))).astype(np.float32)


def fused_depth(reference: np.ndarray, sparse_xy: np.ndarray, sparse_inverse_depth: np.ndarray,
                dense_inverse_depth: np.ndarray, dense_weight: float,
                propagation: PropagationConfig = PropagationConfig(),
                median: MedianConfig = MedianConfig()) -> np.ndarray:
    """(H, W) float32: the (P, 2) sparse points' (P,) inverse depths and an (h, w) dense inverse depth (resized to
    the (H, W, 3) reference) propagated together, then median-filtered as the pipeline's initial depth."""
    height, width = reference.shape[:2]
    count, mean = splat(sparse_xy, sparse_inverse_depth, (height, width), 1.0)
    dense = cv2.resize(dense_inverse_depth, (width, height), interpolation=cv2.INTER_LINEAR).astype(np.float64)
    weight = propagation.data_weight * count + dense_weight
    value = (propagation.data_weight * count * mean + dense_weight * dense) / weight
    unit = replace(propagation, data_weight=1.0)  # the data weights are in ``weight`` already
    return weighted_median(solve_dense(reference, weight, value, unit), reference, median)


def solve_dense(guide: np.ndarray, data_weight: np.ndarray, data_value: np.ndarray,
                config: PropagationConfig) -> np.ndarray:
    """Minimise ``c1 sum_p d_p (w_p - v_p)^2`` plus the propagation's colour-guided smoothness over the (H, W, 3)
    guide, for (H, W) data weights d and values v; (H, W) float32."""
    weight = data_weight.astype(np.float64)
    weighted = weight * data_value

    def level_data(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        cells = weight.size / (shape[0] * shape[1])  # a coarse pixel carries the data of the pixels it covers
        total = cv2.resize(weight, shape[::-1], interpolation=cv2.INTER_AREA) * cells
        weighted_total = cv2.resize(weighted, shape[::-1], interpolation=cv2.INTER_AREA) * cells
        return total, np.divide(weighted_total, total, out=np.zeros(shape), where=total > 0)

    return solve_coarse_to_fine(guide, level_data, config)


def aggregated_costs(burst: Burst, reconstruction: Reconstruction, sparse_inverse_depth: np.ndarray,
                     initial: np.ndarray, config: PhotometricConfig) -> tuple[Frames, np.ndarray, np.ndarray]:
    """The working frames (noise levels at the (H, W) initial inverse depth), the (L,) inverse-depth labels from 0
    to beyond the nearest of the (P,) sparse points, and the semi-global aggregated cost volume (h, w, L)."""
    frames = working_frames(burst, reconstruction, config.scale)
    frames = with_noise_levels(frames, cv2.resize(initial, frames.size, interpolation=cv2.INTER_AREA))
    guide = cv2.resize(burst.frame(burst.reference), frames.size, interpolation=cv2.INTER_AREA)
    far, near = np.percentile(sparse_inverse_depth[sparse_inverse_depth > 0], [1, 99])
    labels = np.linspace(0.0, near + _LABEL_MARGIN * (near - far), config.labels)

    return frames, labels, semi_global(pooled_costs(frames, labels, config.cost_cap), guide, config)


def pooled_costs(frames: Frames, labels: np.ndarray, cap: float) -> np.ndarray:
    """(h, w, L) :func:`pixel_cost` at each of the (L,) inverse-depth labels, box-averaged over _POOL_PX."""
    def pooled_cost(label: float) -> np.ndarray:
        return cv2.blur(pixel_cost(frames, float(label), cap), (_POOL_PX, _POOL_PX), borderType=cv2.BORDER_REFLECT)

    with ThreadPoolExecutor(max_workers=_THREADS) as pool:  # NumPy and OpenCV release the GIL
        return np.stack(list(pool.map(pooled_cost, labels)), axis=-1)


@dataclass(frozen=True)
class PhotometricDepth:
    """The photometric refinement's result.

    Attributes:
        inverse_depth: (H, W) float32, the reference's resolution (the propagated depth where it was kept).
        confidence: (H, W) float32 in [0, 1]; None where the propagated depth was kept (it has none).
        note: one sentence where the propagated depth was kept, else None.
        frames: the working frames the depth was read from (noise levels at the propagated depth).
    """

    inverse_depth: np.ndarray
    confidence: np.ndarray | None
    note: str | None
    frames: Frames


def photometric_depth(burst: Burst, reconstruction: Reconstruction, sparse_xy: np.ndarray,
                      sparse_inverse_depth: np.ndarray, initial: np.ndarray,
                      config: PhotometricConfig = PhotometricConfig(),
                      propagation: PropagationConfig = PropagationConfig(),
                      median: MedianConfig = MedianConfig()) -> PhotometricDepth:
    """The propagated inverse depth corrected by the frames (see the module docstring).

    Args:
        burst: the frames (float) and intrinsics of ``reconstruction``.
        reconstruction: its cameras.
        sparse_xy, sparse_inverse_depth: (P, 2) the sparse points' reference pixels and (P,) inverse depths.
        initial: (H, W) float32 the propagated inverse depth they gave.
    """
    frames, labels, aggregated = aggregated_costs(burst, reconstruction, sparse_inverse_depth, initial, config)
    winner = sub_label_winner(aggregated, labels)
    reference = burst.frame(burst.reference)
    fused = fused_depth(reference, sparse_xy, sparse_inverse_depth, winner, config.dense_weight, propagation, median)
    nearest_far = max(float(np.quantile(fused, _FAR_OUTLIER_SHARE)), float(labels[1]))
    fused = np.maximum(fused, np.float32(nearest_far))  # no depth near infinity

    working_fused = cv2.resize(fused, frames.size, interpolation=cv2.INTER_AREA)
    sample_cost = pixel_cost(frames, working_fused, config.cost_cap)
    cost_fused = float(sample_cost.mean())
    working_initial = cv2.resize(initial, frames.size, interpolation=cv2.INTER_AREA)
    cost_initial = float(pixel_cost(frames, working_initial, config.cost_cap).mean())
    if not cost_fused <= cost_initial:
        note = (f"the photometric refinement did not lower the frames' disagreement ({cost_fused:.3g} against "
                f"{cost_initial:.3g} for the propagated depth), so the propagated depth is kept")
        return PhotometricDepth(initial, None, note, frames)
    confidence = photometric_confidence(aggregated, winner, working_fused, sample_cost, float(labels[1] - labels[0]))
    confidence = cv2.resize(confidence, burst.size, interpolation=cv2.INTER_LINEAR)
    return PhotometricDepth(fused, np.clip(confidence, 0.0, 1.0), None, frames)
