"""Colour-guided propagation of sparse inverse depths to every pixel of the reference (Im et al. 2015).

The inverse depth map w of the reference minimises

    E(w) = c1 * sum_j (w(p_j) - w_j)^2  +  c2 * sum_{p~q} a_pq (w_p - w_q)^2,
    a_pq = exp(-|I_p - I_q|^2 / sigma_c^2)

over 4-neighbour pairs p~q, with w_j the inverse depth of sparse point j at its
nearest pixel p_j and I the reference colours in [0, 1]: c1 is the data weight,
c2 the smoothness weight and sigma_c the colour scale. Its minimiser solves one
sparse symmetric positive-definite system ``(c1 M + c2 L) w = c1 M w_sparse``
(M: diagonal data mask, L: the weighted graph Laplacian).

It is solved coarse to fine: an exact solve on a small pyramid level, then
Jacobi-preconditioned conjugate gradients on each finer level, started from the
upsampled coarser solution. The Dirichlet energy is scale-invariant in 2-D, so
the same weights serve every level.

**Beyond** the paper: the default constants weigh the data far more than the
smoothness and use a tighter colour scale than the paper's (``PropagationConfig.paper()``),
whose solution is smoothed across depth edges (docs/init_depth.md, variant "paper").
"""

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import ReconstructionError

_MIN_AFFINITY = 1e-4  # floor of a_pq: keeps every region connected to the data


@dataclass(frozen=True)
class PropagationConfig:
    data_weight: float = 1000.0  # c1, per sparse point (the paper: 1)
    smoothness_weight: float = 1.0  # c2, per neighbour pair (the paper: 10)
    colour_sigma: float = 0.03  # sigma_c, on colours in [0, 1] (the paper: 0.2)
    coarsest_pixels: int = 6000  # the pyramid stops halving below this many pixels; solved exactly
    relative_tolerance: float = 1e-5  # CG stops when |residual| < this * |right-hand side|
    max_iterations: int = 300  # CG iterations per level

    def __post_init__(self):
        if not min(self.data_weight, self.smoothness_weight, self.colour_sigma, self.relative_tolerance) > 0:
            raise ValueError("the propagation's weights, colour scale and tolerance must be positive, got "
                             f"{self.data_weight}, {self.smoothness_weight}, {self.colour_sigma}, "
                             f"{self.relative_tolerance}")
        if self.coarsest_pixels < 1 or self.max_iterations < 1:
            raise ValueError(f"the propagation needs at least 1 pixel on its coarsest level and 1 iteration, got "
                             f"{self.coarsest_pixels} and {self.max_iterations}")

    @classmethod
    def paper(cls) -> "PropagationConfig":
        """The constants of the paper (c1 = 1, c2 = 10, sigma_c = 0.2)."""
        return cls(data_weight=1.0, smoothness_weight=10.0, colour_sigma=0.2)


def _affinities(image: np.ndarray, config: PropagationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Colour affinities of horizontal (H, W-1) and vertical (H-1, W) neighbour pairs, float64."""
    def affinity(difference):
        squared = np.sum(difference.astype(np.float64) ** 2, axis=-1)
        return np.maximum(np.exp(-squared / config.colour_sigma**2), _MIN_AFFINITY)

    return affinity(image[:, 1:] - image[:, :-1]), affinity(image[1:] - image[:-1])


def _system(image: np.ndarray, data_weight: np.ndarray, data_value: np.ndarray, config: PropagationConfig):
    """The SPD matrix (N, N) CSR and right-hand side (N,) of one pyramid level, N = H W."""
    height, width = data_weight.shape
    horizontal, vertical = _affinities(image, config)
    c2 = config.smoothness_weight
    right = np.zeros((height, width))
    right[:, :-1] = c2 * horizontal  # edge to the right-hand neighbour
    down = np.zeros((height, width))
    down[:-1] = c2 * vertical  # edge to the neighbour below
    degree = right + down
    degree[:, 1:] += right[:, :-1]
    degree[1:] += down[:-1]
    diagonal = degree + config.data_weight * data_weight
    n = height * width
    A = sp.diags(
        [diagonal.ravel(), -right.ravel()[:-1], -right.ravel()[:-1], -down.ravel()[:-width], -down.ravel()[:-width]],
        [0, 1, -1, width, -width],
        shape=(n, n),
        format="csr",
    )
    return A, config.data_weight * (data_weight * data_value).ravel()


def nearest_pixels(xy: np.ndarray, shape: tuple[int, int], scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows, columns), (P,) int each: the nearest pixel of (P, 2) positions on a level ``scale`` times smaller,
    of ``shape`` (H, W), clipped into it.

    Pixel-centre convention: x_level = (x + 0.5) / scale - 0.5.
    """
    height, width = shape
    cols = np.clip(np.round((xy[:, 0] + 0.5) / scale - 0.5).astype(int), 0, width - 1)
    rows = np.clip(np.round((xy[:, 1] + 0.5) / scale - 0.5).astype(int), 0, height - 1)
    return rows, cols


def splat(xy: np.ndarray, values: np.ndarray, shape: tuple[int, int], scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Sparse values at the nearest pixel of a level ``scale`` times smaller: (count, mean), both (H, W)
    (see :func:`nearest_pixels`)."""
    rows, cols = nearest_pixels(xy, shape, scale)
    count = np.zeros(shape)
    total = np.zeros(shape)
    np.add.at(count, (rows, cols), 1.0)
    np.add.at(total, (rows, cols), values)
    return count, np.divide(total, count, out=np.zeros(shape), where=count > 0)


def propagate(
    reference: np.ndarray, sparse_xy: np.ndarray, sparse_inverse_depth: np.ndarray,
    config: PropagationConfig = PropagationConfig(),
) -> np.ndarray:
    """Dense inverse depth from sparse points, guided by the reference colours.

    Args:
        reference: (H, W, 3) float32 RGB in [0, 1], the reference frame.
        sparse_xy: (P, 2) pixel positions of the sparse points in the reference.
        sparse_inverse_depth: (P,) their inverse depths.
        config: weights and solver settings.

    Returns:
        (H, W) float32 inverse depth.

    Raises:
        ReconstructionError: no sparse points.
    """
    if len(sparse_xy) == 0:
        raise ReconstructionError("no sparse points to propagate")
    width = reference.shape[1]
    return solve_coarse_to_fine(reference, lambda shape: splat(sparse_xy, sparse_inverse_depth, shape,
                                                           scale=width / shape[1]), config)


def solve_coarse_to_fine(reference: np.ndarray, level_data: Callable[[tuple[int, int]], tuple[np.ndarray, np.ndarray]],
                         config: PropagationConfig) -> np.ndarray:
    """Minimise the energy over a pyramid of the (H, W, 3) reference, (H, W) float32; ``level_data(shape)``
    gives the data weights and values of a level of that (h, w) shape, (h, w) each (the sparse points' count
    and mean for :func:`propagate`)."""
    height, width = reference.shape[:2]
    levels = 0
    while (height >> (levels + 1)) * (width >> (levels + 1)) >= config.coarsest_pixels:
        levels += 1

    solution, solution_shape = None, None
    for level in range(levels, -1, -1):
        shape = (height >> level, width >> level)
        image = cv2.resize(reference, shape[::-1], interpolation=cv2.INTER_AREA) if level else reference
        count, mean = level_data(shape)
        A, b = _system(image, count, mean, config)
        if solution is None:
            # the minimum-degree ordering of A + A^T (A is symmetric): less fill-in than the default COLAMD on
            # this grid's system, the same solution to rounding
            solution = spla.spsolve(A.tocsc(), b, permc_spec="MMD_AT_PLUS_A")
        else:
            start = cv2.resize(solution.reshape(solution_shape), shape[::-1], interpolation=cv2.INTER_LINEAR)
            jacobi = sp.diags(1.0 / A.diagonal())
            solution, _ = spla.cg(A, b, x0=start.ravel(), M=jacobi, rtol=config.relative_tolerance,
                                  maxiter=config.max_iterations)
        solution_shape = shape
    return solution.reshape(height, width).astype(np.float32)
