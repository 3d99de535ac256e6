"""Dense photometric depth from every pixel of every frame: the designs measured against the propagation
(benchmarks/bench_photometric.py, docs/photometric.md). The one that won, the semi-global depth fused with the
sparse points, is the pipeline's method "photometric" (burstdepth.depth.photometric, whose docstring describes
the frames and the per-pixel cost all of them share); the others stay here.

- **gauss_newton_depth**: Gauss-Newton on w per pixel, poses fixed, the normal equations box-averaged over
  a window, with the colour-guided smoothness of depth.propagation, a pull towards the initial depth and
  Levenberg-Marquardt damping; each step one sparse solve of the propagation's structure, at most half a pixel
  of flow; coarse to fine. Its residuals are Huber-weighted, and a sample far above the frames' typical residual
  at p (an occlusion) is left out.
- **swept_depth**: a global search: per-pixel cost of L fronto-parallel inverse depths over the sparse points'
  range, aggregated by a colour-guided filter (depth.median_filter.ColourGuidedFilter), winner takes all with a
  parabola through the neighbouring labels.
- **candidate_depth**: the initial depth map shifted by up to 16 px in 8 directions as candidates at every
  pixel, chosen by the same aggregated cost: moves depth edges onto where the frames put them.
- **semi_global_depth**: the pipeline's semi-global winner alone, before it is fused with the sparse points.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from burstdepth.depth.median_filter import ColourGuidedFilter
from burstdepth.depth.photometric import (
    HUBER,
    Frames,
    PhotometricConfig,
    aggregated_costs,
    flow_coefficients,
    huber,
    others_of,
    pixel_cost,
    sample_frame,
    solve_dense,
    sub_label_winner,
    with_noise_levels,
    working_frames,
)
from burstdepth.depth.propagation import PropagationConfig
from burstdepth.types import Burst, Reconstruction

OCCLUSION_FACTOR = 3.0  # a sample's residual above this many times the frames' median at the pixel: left out


@dataclass(frozen=True)
class Linearised:
    """The robust photometric cost at w and its Gauss-Newton normal equations, per pixel (h, w) each."""

    pixel_cost: np.ndarray  # mean over the samples seen of the Huber cost
    hessian: np.ndarray  # sum_i weight_i J_i^2
    gradient: np.ndarray  # sum_i weight_i J_i r_i

    @property
    def cost(self) -> float:
        return float(self.pixel_cost.mean())


def sampled(frames: Frames, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every frame sampled at inverse depths w (h, w), the reference first: values (F, h, w) and weights
    (F, h, w), 1 / noise^2 where usable, else 0; float32."""
    values = [frames.encoded[frames.reference]]
    weights = [frames.usable[frames.reference] / np.float32(frames.noise[frames.reference] ** 2)]
    for i in others_of(frames):
        value, usable = sample_frame(frames, i, w)
        values.append(value)
        weights.append(usable / np.float32(frames.noise[i] ** 2))
    return np.stack(values), np.stack(weights)


def normalised_residuals(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(F, h, w) each sample's residual to the weighted mean of the (F, h, w) values, in units of its noise
    (weights 1 / noise^2); 0 where unseen."""
    mean = np.sum(weights * values, axis=0) / np.maximum(weights.sum(axis=0), 1e-12)
    return (values - mean) * np.sqrt(weights)


def flow_derivative(frames: Frames, i: int, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(dx/dw, dy/dw) of frame i's de-rotated flow at inverse depths w (h, w); each (h, w) float32, px."""
    w = np.asarray(w, np.float32)
    ax, ay, tz = flow_coefficients(frames, i, w.shape)
    squared = (1.0 + tz * w) ** 2
    return ax / squared, ay / squared


def linearised(frames: Frames, w: np.ndarray) -> Linearised:
    """The cost of inverse depths w (h, w) against the frames and its Gauss-Newton linearisation."""
    values, weights = sampled(frames, w)
    jacobians = np.zeros_like(values)
    reference_gradient = _gradients(values[0])
    for k, i in enumerate(others_of(frames), start=1):
        gx, gy = _gradients(values[k])
        dx, dy = flow_derivative(frames, i, w)
        jacobians[k] = 0.5 * ((gx + reference_gradient[0]) * dx + (gy + reference_gradient[1]) * dy)
    seen = weights > 0
    residuals = normalised_residuals(values, weights)
    magnitude = np.abs(residuals)
    typical = np.median(np.where(seen, magnitude, np.nan), axis=0)
    kept = seen & (magnitude <= np.maximum(HUBER, OCCLUSION_FACTOR * np.nan_to_num(typical)))
    cost = np.sum(np.where(seen, huber(magnitude), 0.0), axis=0) / np.maximum(seen.sum(axis=0), 1)
    jacobians = normalised_residuals(jacobians, weights)  # centred and scaled as the residuals are
    weight = np.where(kept, np.minimum(1.0, HUBER / np.maximum(magnitude, 1e-12)), 0.0)
    return Linearised(cost.astype(np.float32), np.sum(weight * jacobians**2, axis=0),
                      np.sum(weight * jacobians * residuals, axis=0))


def _gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients (gx, gy) of an (h, w) float32 image."""
    kernel = np.array([[-0.5, 0.0, 0.5]], np.float32)
    return (cv2.filter2D(image, cv2.CV_32F, kernel, borderType=cv2.BORDER_REPLICATE),
            cv2.filter2D(image, cv2.CV_32F, kernel.T, borderType=cv2.BORDER_REPLICATE))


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
        initial_cost = float(pixel_cost(frames, prior).mean())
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
        dx, dy = flow_derivative(frames, i, w)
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
    return start, lambda w: guided(pixel_cost(frames, w))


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
    return sub_label_winner(volume, labels)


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


def semi_global_depth(burst: Burst, reconstruction: Reconstruction, initial: np.ndarray,
                      sparse_inverse_depth: np.ndarray, config: PhotometricConfig = PhotometricConfig()) -> np.ndarray:
    """The semi-global winner (h, w) at the working scale, before the pipeline fuses it with the sparse points."""
    _, labels, aggregated = aggregated_costs(burst, reconstruction, sparse_inverse_depth, initial, config)
    return sub_label_winner(aggregated, labels)
