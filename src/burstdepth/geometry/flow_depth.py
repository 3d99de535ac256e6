"""The flow-depth transform between a de-rotated frame and the reference.

After de-rotation (warping frame i by K R_i K^-1) frame i differs from the
reference by a translation only: ``t'_i = R_i^T t_i`` (the paper uses t_i, its
first-order equivalent). A reference pixel (x, y) with inverse depth w moves by

    a(x, y) = (fx t'x + (cx - x) t'z,  fy t'y + (cy - y) t'z)          (pixels per unit w)
    v = w a / (1 + t'z w)                                             (exact)
    w = (a . v) / (|a|^2 - t'z (a . v))                               (exact inverse, least squares along a)

The paper's form drops t'z from the denominator and the -(x, y) t'z terms:
``T = (fx t'x + cx t'z, fy t'y + cy t'z)``, ``v = T w``, ``w = T^+ v = (T . v) / |T|^2``.
It is the t'z -> 0 limit of the exact form; both are kept so benchmarks can compare.

Flows are (H, W, 2) float32 (dx, dy) in pixels from the reference to frame i;
inverse depths are (H, W) in the gauge of the reconstruction.
"""

from typing import Literal

import numpy as np

Transform = Literal["exact", "paper"]


def derotated_translation(R: np.ndarray, t: np.ndarray, transform: Transform = "exact") -> np.ndarray:
    """Translation t' of a de-rotated frame, (3,): R^T t (exact) or t (the paper, first order)."""
    return R.T @ t if transform == "exact" else np.asarray(t, np.float64)


def flow_basis(K: np.ndarray, translation: np.ndarray, shape: tuple[int, int], transform: Transform = "exact") -> np.ndarray:
    """The per-pixel flow direction a(x, y) (exact) or the constant T (paper), (H, W, 2) float64."""
    height, width = shape
    return flow_basis_at(K, translation, np.arange(width)[None, :], np.arange(height)[:, None], transform)


def flow_basis_at(K: np.ndarray, translation: np.ndarray, x: np.ndarray, y: np.ndarray,
                  transform: Transform = "exact") -> np.ndarray:
    """The flow direction a (exact) or T (paper) at pixels (x, y), broadcastable arrays, px: (..., 2) float64.

    >>> K = np.array([[500.0, 0, 1.5], [0, 500.0, 1.0], [0, 0, 1]])
    >>> flow_basis_at(K, np.array([0.01, 0.0, 0.1]), np.array([0.0, 3.0]), np.array([1.0, 1.0])).tolist()
    [[5.15, 0.0], [4.85, 0.0]]
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tx, ty, tz = translation
    shape = np.broadcast_shapes(np.shape(x), np.shape(y))
    basis = np.empty((*shape, 2))
    if transform == "exact":
        basis[..., 0] = fx * tx + (cx - np.asarray(x, np.float64)) * tz
        basis[..., 1] = fy * ty + (cy - np.asarray(y, np.float64)) * tz
    elif transform == "paper":
        basis[..., 0] = fx * tx + cx * tz
        basis[..., 1] = fy * ty + cy * tz
    else:
        raise ValueError(f"unknown transform {transform!r}: use 'exact' or 'paper'")
    return basis


def flow_from_inverse_depth(
    inverse_depth: np.ndarray, K: np.ndarray, translation: np.ndarray, transform: Transform = "exact"
) -> np.ndarray:
    """Flow (H, W, 2) float32 of reference pixels with inverse depths (H, W) into a de-rotated frame.

    >>> K = np.array([[500.0, 0, 1.5], [0, 500.0, 1.0], [0, 0, 1]])
    >>> flow = flow_from_inverse_depth(np.full((3, 4), 0.5), K, np.array([0.01, 0.0, 0.0]))
    >>> flow[0, 0].tolist()
    [2.5, 0.0]
    """
    a = flow_basis(K, translation, inverse_depth.shape, transform)
    w = inverse_depth.astype(np.float64)[..., None]
    if transform == "exact":
        return (w * a / (1.0 + translation[2] * w)).astype(np.float32)
    return (w * a).astype(np.float32)


def inverse_depth_from_flow(
    flow: np.ndarray, K: np.ndarray, translation: np.ndarray, transform: Transform = "exact"
) -> np.ndarray:
    """Inverse depth (H, W) float32 that best explains a flow (H, W, 2) along the epipolar direction.

    Only the component of the flow along a (or T) carries depth; the orthogonal
    component is ignored here (it measures inconsistency). Where |a| is zero
    (the epipole) the result is NaN.
    """
    a = flow_basis(K, translation, flow.shape[:2], transform)
    along = np.einsum("hwk,hwk->hw", a, flow.astype(np.float64))
    squared = np.einsum("hwk,hwk->hw", a, a)
    denominator = squared - translation[2] * along if transform == "exact" else squared
    with np.errstate(divide="ignore", invalid="ignore"):
        return (along / denominator).astype(np.float32)
