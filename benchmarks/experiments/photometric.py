"""Dense photometric depth from every pixel of every frame: three designs measured against the propagation
(not in the pipeline; benchmarks/bench_photometric.py, docs/photometric.md).

What they share: the frames reduced to a working scale, linearised (types.GAMMA), brought to the reference's
exposure by a gain (the median ratio of linear values unclipped in both, after de-rotation), re-encoded (after
the gain, gamma encoding leaves signal-dependent noise nearly constant) and lightly blurred, so that the warps'
interpolation smooths them little more. A reference pixel p at inverse depth w is sampled in frame i where
the de-rotated flow of geometry.flow_depth puts it, composed with the de-rotation (one bicubic interpolation).
The residual of frame i at p is its sample minus the noise-weighted mean of all the frames' samples there (the
reference's among them; against the reference alone every frame would share its noise and w would fit it),
in multiples of the frame's noise (the robust spread of its residual at the initial depth); Huber-weighted; a
sample far above the frames' typical residual at p (an occlusion) is left out.

The designs:

- **gauss_newton_depth**: Gauss-Newton on w per pixel, poses fixed, the normal equations box-averaged over
  a window, with the colour-guided smoothness of depth.propagation, a pull towards the initial depth and
  Levenberg-Marquardt damping; each step one sparse solve of the propagation's structure, at most half a pixel
  of flow; coarse to fine.
- **swept_depth**: a global search: per-pixel cost of L fronto-parallel inverse depths, aggregated by a
  colour-guided filter (depth.median_filter.ColourGuidedFilter), winner takes all with a parabola through
  the neighbouring labels.
- **candidate_depth**: the initial depth map shifted by up to 16 px in 8 directions as candidates at every
  pixel, chosen by the same aggregated cost: moves depth edges onto where the frames put them.
"""

from dataclasses import dataclass, replace

import cv2
import numpy as np

from burstdepth.depth.derotate import derotation_homography
from burstdepth.depth.median_filter import ColourGuidedFilter
from burstdepth.depth.propagation import PropagationConfig, solve_coarse_to_fine
from burstdepth.geometry.camera import scaled_intrinsics
from burstdepth.types import CLIP_LEVEL, GAMMA, Burst, Reconstruction

_BLUR_PX = 0.7  # sigma of the blur of the working frames, px
_GAIN_STRIDE = 2  # px, sampling step of the pixels that estimate a frame's gain
_MIN_GAIN_PIXELS = 256  # fewer pixels unclipped in both a frame and the reference: the gain is taken as 1
_MIN_NOISE = 1e-3  # floor of a frame's residual spread, encoded units
_MAD_TO_SIGMA = 1.4826
HUBER = 2.0  # residuals beyond this many noise sigmas weigh less
OCCLUSION_FACTOR = 3.0  # a sample's residual above this many times the frames' median at the pixel: left out


@dataclass(frozen=True)
class Frames:
    """The frames at the working scale, brought to the reference's exposure.

    Attributes:
        encoded: (F, h, w) float32 grey, gamma-encoded after the exposure gain, blurred.
        usable: (F, h, w) float32 1 where unclipped, else 0.
        derotations: (F, 3, 3) homographies K R_i K^-1 from de-rotated to frame pixels.
        translations: (F, 3) de-rotated translations t'_i.
        K: (3, 3) intrinsics at the working scale.
        reference: index of the reference frame.
        noise: (F,) each frame's residual spread (1 until :func:`with_noise_levels`), encoded units.
    """

    encoded: np.ndarray
    usable: np.ndarray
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
    linear = np.empty((burst.n_frames, size[1], size[0]), np.float32)
    usable = np.empty_like(linear)
    for i in range(burst.n_frames):
        image = cv2.resize(burst.frame(i), size, interpolation=cv2.INTER_AREA)
        usable[i] = np.all((image > CLIP_LEVEL) & (image < 1.0 - CLIP_LEVEL), axis=-1)
        linear[i] = np.power(np.clip(image, 0.0, 1.0), np.float32(GAMMA)).mean(axis=-1)
    derotations = np.stack([derotation_homography(K, R) for R in reconstruction.cam_from_world_R])
    translations = np.stack([R.T @ t for R, t in zip(reconstruction.cam_from_world_R,
                                                      reconstruction.cam_from_world_t)])
    frames = Frames(linear, usable, derotations, translations, K, burst.reference, np.ones(burst.n_frames))
    at_infinity = np.zeros((size[1], size[0]), np.float32)  # de-rotated: near enough for a gain
    reference = linear[burst.reference][::_GAIN_STRIDE, ::_GAIN_STRIDE]
    for i in others_of(frames):
        value, both = warped(frames, i, at_infinity)
        both = both[::_GAIN_STRIDE, ::_GAIN_STRIDE] > 0
        if both.sum() >= _MIN_GAIN_PIXELS:
            ratio = reference[both] / np.maximum(value[::_GAIN_STRIDE, ::_GAIN_STRIDE][both], 1e-6)
            linear[i] *= np.float32(np.median(ratio))
    encoded = np.power(np.maximum(linear, 0.0), np.float32(1.0 / GAMMA))
    for i in range(burst.n_frames):
        encoded[i] = cv2.GaussianBlur(encoded[i], (0, 0), _BLUR_PX)
    return replace(frames, encoded=encoded)


def others_of(frames: Frames) -> list[int]:
    """The frames other than the reference."""
    return [i for i in range(len(frames.encoded)) if i != frames.reference]


def _flow(frames: Frames, i: int, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """De-rotated positions (x, y) of the reference pixels at inverse depths w (h, w) in frame i, and the
    flow's derivative (dx/dw, dy/dw); each (h, w) float32, px."""
    height, width = w.shape
    tx, ty, tz = (np.float32(c) for c in frames.translations[i])
    K = frames.K.astype(np.float32)
    x = np.arange(width, dtype=np.float32)[None, :]
    y = np.arange(height, dtype=np.float32)[:, None]
    ax = K[0, 0] * tx + (K[0, 2] - x) * tz
    ay = K[1, 1] * ty + (K[1, 2] - y) * tz
    denominator = 1.0 + tz * w
    return x + w * ax / denominator, y + w * ay / denominator, ax / denominator**2, ay / denominator**2


def warped(frames: Frames, i: int, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame i sampled where inverse depths w (h, w) put the reference pixels: value (h, w) and usability
    (h, w), 1 where usable in both the frame and the reference."""
    derotated_x, derotated_y, _, _ = _flow(frames, i, w)
    H = frames.derotations[i].astype(np.float32)
    projective = H[2, 0] * derotated_x + H[2, 1] * derotated_y + H[2, 2]
    map_x = (H[0, 0] * derotated_x + H[0, 1] * derotated_y + H[0, 2]) / projective
    map_y = (H[1, 0] * derotated_x + H[1, 1] * derotated_y + H[1, 2]) / projective
    both = np.dstack([frames.encoded[i], frames.usable[i]])
    out = cv2.remap(both, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out[..., 0], (out[..., 1] > 0.999).astype(np.float32) * frames.usable[frames.reference]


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


@dataclass(frozen=True)
class Linearised:
    """The robust photometric cost at w and its Gauss-Newton normal equations, per pixel (h, w) each."""

    pixel_cost: np.ndarray  # mean over the samples seen of the Huber cost
    hessian: np.ndarray  # sum_i weight_i J_i^2
    gradient: np.ndarray  # sum_i weight_i J_i r_i

    @property
    def cost(self) -> float:
        return float(self.pixel_cost.mean())


def linearised(frames: Frames, w: np.ndarray, with_derivatives: bool = True) -> Linearised:
    """The cost of inverse depths w (h, w) against the frames (see the module docstring) and its linearisation."""
    reference = frames.encoded[frames.reference]
    others = others_of(frames)
    values = np.empty((len(others) + 1, *w.shape), np.float32)
    jacobians = np.zeros_like(values)
    weights = np.empty_like(values)
    values[0] = reference
    weights[0] = frames.usable[frames.reference] / np.float32(frames.noise[frames.reference] ** 2)
    reference_gradient = _gradients(reference)
    for k, i in enumerate(others, start=1):
        value, usable = warped(frames, i, w)
        values[k], weights[k] = value, usable / np.float32(frames.noise[i] ** 2)
        if with_derivatives:
            gx, gy = _gradients(value)
            _, _, dx, dy = _flow(frames, i, w)
            jacobians[k] = 0.5 * ((gx + reference_gradient[0]) * dx + (gy + reference_gradient[1]) * dy)
    seen = weights > 0
    total = np.maximum(weights.sum(axis=0), 1e-12)
    sigma = np.sqrt(1.0 / np.maximum(weights, 1e-12))
    residuals = np.where(seen, (values - np.sum(weights * values, axis=0) / total) / sigma, 0.0)
    magnitude = np.abs(residuals)
    typical = np.median(np.where(seen, magnitude, np.nan), axis=0)
    kept = seen & (magnitude <= np.maximum(HUBER, OCCLUSION_FACTOR * np.nan_to_num(typical)))
    huber_cost = np.where(magnitude <= HUBER, 0.5 * magnitude**2, HUBER * (magnitude - 0.5 * HUBER))
    pixel_cost = np.sum(np.where(seen, huber_cost, 0.0), axis=0) / np.maximum(seen.sum(axis=0), 1)
    if not with_derivatives:
        return Linearised(pixel_cost.astype(np.float32), None, None)
    jacobians = np.where(seen, (jacobians - np.sum(weights * jacobians, axis=0) / total) / sigma, 0.0)
    weight = np.where(kept, np.minimum(1.0, HUBER / np.maximum(magnitude, 1e-12)), 0.0)
    return Linearised(pixel_cost.astype(np.float32), np.sum(weight * jacobians**2, axis=0),
                      np.sum(weight * jacobians * residuals, axis=0))


def _gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients (gx, gy) of an (h, w) float32 image."""
    kernel = np.array([[-0.5, 0.0, 0.5]], np.float32)
    return (cv2.filter2D(image, cv2.CV_32F, kernel, borderType=cv2.BORDER_REPLICATE),
            cv2.filter2D(image, cv2.CV_32F, kernel.T, borderType=cv2.BORDER_REPLICATE))


def solve_dense(guide: np.ndarray, data_weight: np.ndarray, data_value: np.ndarray,
                config: PropagationConfig) -> np.ndarray:
    """Minimise ``c1 sum_p d_p (w_p - v_p)^2`` plus the propagation's colour-guided smoothness; (h, w) float32."""
    weight = data_weight.astype(np.float64)
    weighted = weight * data_value

    def level_data(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        cells = weight.size / (shape[0] * shape[1])  # a coarse pixel carries the data of the pixels it covers
        total = cv2.resize(weight, shape[::-1], interpolation=cv2.INTER_AREA) * cells
        weighted_total = cv2.resize(weighted, shape[::-1], interpolation=cv2.INTER_AREA) * cells
        return total, np.divide(weighted_total, total, out=np.zeros(shape), where=total > 0)

    return solve_coarse_to_fine(guide, level_data, config)


@dataclass(frozen=True)
class GaussNewtonConfig:
    scales: tuple[float, ...] = (0.5, 1.0)  # the working scales, coarse to fine
    iterations: int = 3  # steps per scale (fewer where the cost stops falling)
    pool_radius_px: int = 7  # the normal equations are box-averaged over this radius
    smoothness: float = 100.0  # weight of the colour-guided smoothness per neighbour pair, in data units
    colour_sigma: float = 0.1
    prior_weight: float = 10.0  # pull towards the initial depth per pixel
    damping: float = 1.0
    max_step_px: float = 0.5  # flow change of a step in the widest frame, at most, px


def gauss_newton_depth(burst: Burst, reconstruction: Reconstruction, initial: np.ndarray,
                       config: GaussNewtonConfig = GaussNewtonConfig()) -> tuple[np.ndarray, float, float]:
    """Dense Gauss-Newton refinement of the (H, W) initial inverse depth: the result at the last scale's
    resolution, and the photometric cost (there) of the initial depth and of the result."""
    smoothing = PropagationConfig(data_weight=1.0, smoothness_weight=config.smoothness,
                                  colour_sigma=config.colour_sigma)
    box = (2 * config.pool_radius_px + 1,) * 2
    w = None
    for scale in config.scales:
        frames = working_frames(burst, reconstruction, scale)
        prior = cv2.resize(initial, frames.size, interpolation=cv2.INTER_AREA)
        w = prior if w is None else cv2.resize(w, frames.size, interpolation=cv2.INTER_LINEAR)
        frames = with_noise_levels(frames, w)
        guide = cv2.resize(burst.frame(burst.reference), frames.size, interpolation=cv2.INTER_AREA)
        current = linearised(frames, w)
        initial_cost = linearised(frames, prior, with_derivatives=False).cost
        for _ in range(config.iterations):
            hessian = cv2.blur(current.hessian, box, borderType=cv2.BORDER_REFLECT)
            gradient = cv2.blur(current.gradient, box, borderType=cv2.BORDER_REFLECT)
            weight = hessian + config.prior_weight + config.damping
            value = (hessian * w - gradient + config.prior_weight * prior + config.damping * w) / weight
            step = solve_dense(guide, weight, value, smoothing) - w
            limit = config.max_step_px / np.maximum(_widest_flow_derivative(frames, w), 1e-6)
            proposed = (w + np.clip(step, -limit, limit)).astype(np.float32)
            after = linearised(frames, proposed)
            if not after.cost < current.cost:
                break
            w, current = proposed, after
    return w, initial_cost, current.cost


def _widest_flow_derivative(frames: Frames, w: np.ndarray) -> np.ndarray:
    """(h, w) the largest |d flow / dw| over the frames, px per unit inverse depth."""
    widest = np.zeros_like(w)
    for i in others_of(frames):
        _, _, dx, dy = _flow(frames, i, w)
        np.maximum(widest, np.hypot(dx, dy), out=widest)
    return widest


@dataclass(frozen=True)
class AggregationConfig:
    scale: float = 0.5  # working scale
    radius_px: int = 4  # of the colour-guided filter that aggregates the per-pixel cost, at the working scale
    epsilon: float = 1e-4  # its regularisation, squared colour units


def _aggregator(burst: Burst, reconstruction: Reconstruction, initial: np.ndarray, config: AggregationConfig):
    """The working frames with their noise levels, the initial depth at their scale, and the aggregated cost
    of a depth map there."""
    frames = working_frames(burst, reconstruction, config.scale)
    start = cv2.resize(initial, frames.size, interpolation=cv2.INTER_AREA)
    frames = with_noise_levels(frames, start)
    guide = cv2.resize(burst.frame(burst.reference), frames.size, interpolation=cv2.INTER_AREA)
    guided = ColourGuidedFilter(guide, config.radius_px, config.epsilon)
    return start, lambda w: guided(linearised(frames, w, with_derivatives=False).pixel_cost)


def swept_depth(burst: Burst, reconstruction: Reconstruction, initial: np.ndarray, sparse_inverse_depth: np.ndarray,
                n_labels: int = 64, config: AggregationConfig = AggregationConfig()) -> np.ndarray:
    """Winner-takes-all inverse depth (h, w) at the working scale over ``n_labels`` fronto-parallel labels
    spanning the sparse points' 1st to 99th percentile widened by 15 % each side."""
    start, aggregated_cost = _aggregator(burst, reconstruction, initial, config)
    in_front = sparse_inverse_depth[sparse_inverse_depth > 0]
    far, near = np.percentile(in_front, [1, 99])
    margin = 0.15 * (near - far)
    labels = np.linspace(max(far - margin, 0.0), near + margin, n_labels)
    volume = np.stack([aggregated_cost(np.full(start.shape, label, np.float32)) for label in labels], axis=-1)
    best = np.argmin(volume, axis=-1)
    inner = np.clip(best, 1, n_labels - 2)
    left, centre, right = (np.take_along_axis(volume, (inner + k)[..., None], axis=-1)[..., 0] for k in (-1, 0, 1))
    curvature = np.maximum(left + right - 2.0 * centre, 1e-9)
    offset = np.where(best == inner, np.clip(0.5 * (left - right) / curvature, -0.5, 0.5), 0.0)
    return (labels[best] + offset * (labels[1] - labels[0])).astype(np.float32)


CANDIDATE_SHIFTS_PX = tuple((round(r * np.sin(a)), round(r * np.cos(a)))
                            for r in (2, 4, 8, 16) for a in np.arange(8) * np.pi / 4)  # (dy, dx)


def candidate_depth(burst: Burst, reconstruction: Reconstruction, initial: np.ndarray,
                    config: AggregationConfig = AggregationConfig()) -> np.ndarray:
    """Per pixel the initial depth map shifted by one of CANDIDATE_SHIFTS_PX, or not, whichever has the least
    aggregated cost; (h, w) at the working scale."""
    start, aggregated_cost = _aggregator(burst, reconstruction, initial, config)
    best, best_cost = start.copy(), aggregated_cost(start)
    height, width = start.shape
    for dy, dx in CANDIDATE_SHIFTS_PX:
        rows = np.clip(np.arange(height) + dy, 0, height - 1)
        cols = np.clip(np.arange(width) + dx, 0, width - 1)
        candidate = start[rows][:, cols]
        cost = aggregated_cost(candidate)
        better = cost < best_cost
        best[better], best_cost[better] = candidate[better], cost[better]
    return best
