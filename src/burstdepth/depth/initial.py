"""Dense initial inverse depth: colour-guided propagation of sparse points (Im et al. 2015).

The inverse depth map w of the reference minimises

    E(w) = c1 * sum_j (w(p_j) - w_j)^2  +  c2 * sum_{p~q} a_pq (w_p - w_q)^2,
    a_pq = exp(-|I_p - I_q|^2 / sigma_c^2)

over 4-neighbour pairs p~q, with w_j the inverse depth of sparse point j at its
nearest pixel p_j and I the reference colours in [0, 1]. The paper's constants
c1 = 1, c2 = 10, sigma_c = 0.2 are the data weight, the smoothness weight and
the colour scale of this energy (``PropagationConfig.paper()``). Its minimiser
solves one sparse symmetric positive-definite system
``(c1 M + c2 L) w = c1 M w_sparse`` (M: diagonal data mask, L: the weighted
graph Laplacian).

It is solved coarse to fine: an exact solve on a small pyramid level, then
Jacobi-preconditioned conjugate gradients on each finer level, started from the
upsampled coarser solution. The Dirichlet energy is scale-invariant in 2-D, so
the same weights serve every level.

**Beyond** the paper, four changes, each measured on generated bursts
(benchmarks/bench_init_depth.py):

- Sparse points are not only the bundle-adjusted tracks, which sit on corners,
  cluster on textured objects and leave whole regions without data. A regular
  grid of reference pixels is followed by KLT into every frame and
  triangulated with the bundle-adjusted poses (a closed-form least squares per
  point for its inverse depth and the shift that the reference's noise gives
  its match, :func:`triangulate_samples`); samples on flat texture or with an
  inconsistent fit are dropped.
- Points (tracks and samples) that the propagation of the other points
  contradicts are dropped (:func:`agree_with_neighbours`): most are windows
  that straddled a depth edge and took the depth across it.
- The default constants weigh the data much more than the smoothness and use a
  tighter colour scale (see PropagationConfig): with the paper's, the solution
  is smoothed across depth edges.
- The propagated depth's colour-guided weighted median (depth.median_filter,
  :func:`dense_inverse_depth`) moves its steps onto the colour edges.
"""

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from ..errors import ReconstructionError
from ..geometry.flow_depth import derotated_translation, flow_basis_at
from ..types import Burst, Reconstruction
from .derotate import derotation_homography
from .median_filter import MedianConfig, weighted_median
from ..motion.track import tracking_copy


@dataclass(frozen=True)
class PropagationConfig:
    data_weight: float = 1000.0  # c1, per sparse point (the paper: 1)
    smoothness_weight: float = 1.0  # c2, per neighbour pair (the paper: 10)
    colour_sigma: float = 0.03  # sigma_c, on colours in [0, 1] (the paper: 0.2)
    min_affinity: float = 1e-4  # floor of a_pq: keeps every region connected to the data
    coarsest_pixels: int = 6000  # the pyramid stops halving below this many pixels; solved exactly
    relative_tolerance: float = 1e-5  # CG stops when |residual| < this * |right-hand side|
    max_iterations: int = 300  # CG iterations per level

    @classmethod
    def paper(cls) -> "PropagationConfig":
        """The constants of the paper (c1 = 1, c2 = 10, sigma_c = 0.2)."""
        return cls(data_weight=1.0, smoothness_weight=10.0, colour_sigma=0.2)


def _affinities(image: np.ndarray, config: PropagationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Colour affinities of horizontal (H, W-1) and vertical (H-1, W) neighbour pairs, float64."""
    def affinity(difference):
        squared = np.sum(difference.astype(np.float64) ** 2, axis=-1)
        return np.maximum(np.exp(-squared / config.colour_sigma**2), config.min_affinity)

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


def _nearest_pixels(xy: np.ndarray, shape: tuple[int, int], scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows, columns), (P,) int each: the nearest pixel of (P, 2) positions on a level ``scale`` times smaller,
    of ``shape`` (H, W), clipped into it.

    Pixel-centre convention: x_level = (x + 0.5) / scale - 0.5.
    """
    height, width = shape
    cols = np.clip(np.round((xy[:, 0] + 0.5) / scale - 0.5).astype(int), 0, width - 1)
    rows = np.clip(np.round((xy[:, 1] + 0.5) / scale - 0.5).astype(int), 0, height - 1)
    return rows, cols


def _splat(xy: np.ndarray, values: np.ndarray, shape: tuple[int, int], scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Sparse values at the nearest pixel of a level ``scale`` times smaller: (count, mean), both (H, W)
    (see :func:`_nearest_pixels`)."""
    rows, cols = _nearest_pixels(xy, shape, scale)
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
    height, width = reference.shape[:2]
    levels = 0
    while (height >> (levels + 1)) * (width >> (levels + 1)) >= config.coarsest_pixels:
        levels += 1

    solution, solution_shape = None, None
    for level in range(levels, -1, -1):
        shape = (height >> level, width >> level)
        image = cv2.resize(reference, shape[::-1], interpolation=cv2.INTER_AREA) if level else reference
        count, mean = _splat(sparse_xy, sparse_inverse_depth, shape, scale=width / shape[1])
        A, b = _system(image, count, mean, config)
        if solution is None:
            solution = spla.spsolve(A.tocsc(), b)
        else:
            start = cv2.resize(solution.reshape(solution_shape), shape[::-1], interpolation=cv2.INTER_LINEAR)
            jacobi = sp.diags(1.0 / A.diagonal())
            solution, _ = spla.cg(A, b, x0=start.ravel(), M=jacobi, rtol=config.relative_tolerance,
                                  maxiter=config.max_iterations)
        solution_shape = shape
    return solution.reshape(height, width).astype(np.float32)


@dataclass(frozen=True)
class SampleConfig:
    """Grid samples triangulated with known poses (see :func:`triangulate_samples`)."""

    spacing_px: int = 6  # grid step; 6 px gives about 8500 candidates at 640x480
    window_px: int = 15  # KLT window side
    pyramid_levels: int = 3  # at most; each frame gets as many as its parallax needs (triangulate_samples)
    min_eigenvalue: float = 1e-3  # KLT's texture floor (normalised minimum eigenvalue): flat samples are lost
    outlier_factor: float = 3.0  # observations off by more than this times the median residual are dropped ...
    min_outlier_px: float = 0.1  # ... or by more than this, whichever is larger
    fit_rounds: int = 3  # re-fits after dropping outlier observations
    min_frame_fraction: float = 0.5  # a sample must be seen in at least this share of the other frames
    max_rms_factor: float = 2.0  # samples whose RMS residual (or reference offset) exceeds this times the tracks' reprojection RMS are dropped
    reference_offset: bool = True  # fit each sample's reference position too (beyond; see triangulate_samples)
    # weigh each sample's flow residuals by its patch's structure tensor (beyond; see triangulate_samples)
    structure_weighting: bool = True
    # samples whose inverse depth has a standard error (RMS residual / sqrt(fit denominator)) above this share
    # of it are dropped (0: keep all)
    max_relative_error: float = 0.1
    # with the weighting, a sample is dropped when its patch's gradients see less than this share of the flow's depth
    # information (the fit's denominator against the isotropic one's): an edge along the epipolar lines
    min_edge_information: float = 0.3
    # samples nearer than another within edge_radius_px by more than edge_step (relative inverse depth) are
    # dropped (0: keep all). On generated bursts outside the benchmarks (seeds 50-55) the propagated bad pixels
    # fall from 9.8 % on average to 8.3 % at 18 px, 7.6 % at 24 px, 6.7 % at 36 px (step 0.15; 0.1 and 0.2 were
    # no better); the real kitchen frames (misregistered truth) lost 0.2-0.9 points over that range. With the
    # structure weighting: 6.6 % at 24 px, 6.4 % at 30 px, 6.1 % at 36 px, the registered kitchen 27.3 / 27.0 /
    # 27.3 %. Near objects narrower than about twice the radius lose all their samples (and then take the
    # farther depth), so the radius stays moderate
    edge_radius_px: float = 24.0
    edge_step: float = 0.15
    # re-follow the samples beside depth steps with KLT windows shifted by half a window (beyond; see
    # triangulate_samples): a sample is beside a step when another within shift_radius_px differs from it by more
    # than shift_step (relative inverse depth), and a shifted window replaces the centred one where its KLT error
    # is lower by more than shift_margin (relative)
    shifted_windows: bool = True
    shift_radius_px: float = 12.0
    shift_step: float = 0.08
    shift_margin: float = 0.05
    threads: int = 2


@dataclass(frozen=True)
class SparseDepth:
    """Sparse inverse depths in the reference view.

    Attributes:
        xy: (P, 2) float64 reference pixel positions (grid samples: the grid pixel plus the fitted offset).
        inverse_depth: (P,) float64 inverse z-depths, in the gauge of the reconstruction.
        rms_px: (P,) float64 RMS residual of the fit over the frames used, pixels.
    """

    xy: np.ndarray
    inverse_depth: np.ndarray
    rms_px: np.ndarray


def triangulate_samples(
    burst: Burst, reconstruction: Reconstruction, config: SampleConfig = SampleConfig(), equalization: str = "global"
) -> SparseDepth:
    """Inverse depths of a regular grid of reference pixels, from KLT flow and the known poses.

    Each grid pixel is followed by KLT into every frame (histogram-equalised
    copies, as tracking), the found position is mapped into the de-rotated
    frame, and the flow v_i there is explained by one inverse depth w:
    ``v_i (1 + t'z w) = w a_i`` (the exact flow-depth transform) is linear in w,
    ``v_i = w g_i`` with g_i = a_i - t'z v_i.

    **Beyond**, with ``reference_offset`` (the default): KLT matches every
    frame against the same reference patch, so the reference's noise shifts
    the found position by the same 2-D offset d in every frame, which the
    depth alone would have to absorb. As the bundle adjustment refines its
    tracks' reference pixels, the fit is ``v_i = w g_i + d``: a regression
    with intercept, ``w = sum_i (g_i - g_mean) . (v_i - v_mean) / sum_i |g_i - g_mean|^2``
    and ``d = v_mean - w g_mean`` (means over the frames used), possible
    because the baselines differ from frame to frame. The sample then sits at
    the grid pixel plus d. Without it: w = sum_i g_i . v_i / sum_i |g_i|^2.
    On the nine generated bursts of docs/init_depth.md the propagated depth's
    bad pixels fall from 13.1 to 11.6 % on average (with the edge drop below):
    by 6.1 points at most, and rise by 1.5 points at most.

    **Beyond**, with ``structure_weighting`` (the default): KLT's error is
    not isotropic. Its covariance is about sigma^2 G^-1, G the structure tensor
    of the reference patch, so on an edge the match slides along the edge while
    its component across the edge stays exact. The fit minimises the residuals
    in the metric ``G / lambda_max(G)`` (px across the strongest gradient, less
    along weaker ones), and the outlier and consistency tests measure them in
    it; the hand shake moves the epipolar direction a_i from frame to frame, so
    an edge still fixes w. The sample sits at the grid pixel plus the offset in
    that metric, ``G d / lambda_max``. Without it, samples on edges fail the
    RMS test of their along-edge noise and leave the regions between edges
    without data. An edge that lies along the epipolar directions tells
    little about w, so a sample is dropped where the fit's denominator in the
    metric is below ``min_edge_information`` times its isotropic one (for an
    ideal edge: the mean over the frames of cos^2 of the angle between its
    normal and the flow). And, weighted or not, a sample is dropped where the
    standard error of its w (RMS residual over the square root of the
    denominator) exceeds ``max_relative_error`` times w: an edge sample of a
    short burst or a small baseline. On generated 28-frame 640x480 bursts
    outside the benchmarks (seeds 50-55) the propagated bad pixels fall from
    7.9 to 6.6 % on average, on every burst, with about 1.5 times as many
    samples; on 12-frame 320x240 bursts of the same scenes from 24.5 to
    22.3 % (the weighting without the standard-error test: 27.3 %). On the
    real kitchen frames of docs/depth.md (the Kinect depth registered to the
    colour camera, docs/kitchen.md) the bad pixels fall from 28.2 to 27.3 %
    and the RMSE from 0.487 to 0.424 m; against the depth map as recorded,
    misregistered, the bad pixels rise from 32.7 to 34.5 %.

    Observations far from the fit are dropped and the fit repeated.

    **Beyond**, KLT starts where the bundle-adjusted camera puts each grid
    pixel at the tracks' median inverse depth, so that it only has the
    parallax of the scene's depth range left to find, and runs on only as many
    pyramid levels as that parallax needs (:func:`_klt_start`; at most
    ``pyramid_levels``). On generated 28-frame 640x480 bursts outside the
    benchmarks (seeds 50-55) the parallax left is under 3 px and KLT runs on
    the full-resolution image alone: the samples take 1.2-1.6 s instead of
    2.2-2.9 s, and the propagated bad pixels move by 0.15 points at most
    (6.64 -> 6.63 % on average). On the real kitchen frames of docs/depth.md
    (up to 9.4 px of parallax left, two levels) 2664 samples are kept instead
    of 2611, with the same bad pixels (27.3 %), in 0.9 s instead of 1.2 s.

    **Beyond**, with ``shifted_windows`` (the default): a KLT window that
    straddles a depth edge follows a blend of both surfaces' motions, which
    one inverse depth explains about as well as a true one (in a translation
    the blend is a flow along the same a_i), so the fit's residuals do not
    reveal it. The samples beside a depth step (another within
    ``shift_radius_px`` whose inverse depth differs by more than
    ``shift_step``) are followed again with the window centred half a
    window to the right, left, below and above. The window that lies on one
    surface matches better: the kept fit of least KLT error (the mean grey
    difference of the matched windows over the fifth of the frames of
    largest |a| at the point, where the surfaces' motions differ most) gives
    the sample its inverse depth, a shifted one only where its error is lower
    by more than ``shift_margin``. On generated 28-frame 640x480 bursts
    outside the benchmarks (seeds 50-55) about 900 of 4300 samples are
    re-followed, in 0.6 s more, and the propagated bad pixels fall from 6.63
    to 6.48 % on average; on the nine bursts of docs/init_depth.md from 10.1
    to 9.8 % (on seven, by 1.0 point at most; up on one, by 0.5).

    **Beyond**, the samples beside depth edges are dropped on the nearer side
    (see :func:`beside_depth_edges`): a KLT window that straddles a depth edge
    follows the nearer surface's outline, so the samples on the farther side
    take the nearer depth, and propagation would spread it over the farther
    surface. On the same nine bursts the propagated bad pixels fall from
    13.6 to 11.6 % on average, on every burst (docs/init_depth.md).

    Returns:
        The samples that KLT could follow into enough frames, whose fit is
        as consistent as the bundle adjustment's tracks (RMS residual, and
        the reference offset |d|, at most ``max_rms_factor`` times their
        reprojection RMS; in the structure metric when weighted), whose w is
        precise enough (``max_relative_error``, ``min_edge_information``) and
        that are not beside a depth edge on its nearer side; possibly none
        (flat or unmoving scene).
    """
    ref = burst.reference
    greys = [tracking_copy(burst.frame(i), equalization) for i in range(burst.n_frames)]
    height, width = greys[ref].shape
    offset = config.spacing_px // 2
    ys, xs = np.mgrid[offset:height:config.spacing_px, offset:width:config.spacing_px]
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
    others = [i for i in range(burst.n_frames) if i != ref]
    follow = _Follower(burst, reconstruction, greys, others, config)

    def fit_points(points: np.ndarray) -> _SampleFit:
        return _fit_observations(follow(points), greys[ref], points, len(others),
                                 reconstruction.reprojection_rms_px, config)

    fit = fit_points(grid)
    if config.shifted_windows:
        fit = _shift_windows(fit, grid, fit_points, (height, width), config)
    xy, w, rms_px = fit.xy[fit.keep], fit.inverse_depth[fit.keep], fit.rms_px[fit.keep]
    if config.edge_radius_px > 0:
        away = ~beside_depth_edges(xy, w, config.edge_radius_px, config.edge_step)
        xy, w, rms_px = xy[away], w[away], rms_px[away]
    return SparseDepth(xy, w, rms_px)


_KLT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
_ERROR_BASELINE_SHARE = 0.2  # a point's KLT error is averaged over this share of the frames, those of largest |a|


@dataclass(frozen=True)
class _Observations:
    """Reference points followed by KLT into the other frames (F-1 of them, P points).

    flow: (F-1, P, 2) flow into the de-rotated frames, px (0 where not found); found: (F-1, P) bool;
    basis: (F-1, P, 2) flow per unit inverse depth a at the points, px; tz: (F-1,) de-rotated t'z;
    error: (F-1, P) KLT's mean absolute grey difference between the matched windows (tracking copies, 0-255;
    0 where not found).
    """

    flow: np.ndarray
    found: np.ndarray
    basis: np.ndarray
    tz: np.ndarray
    error: np.ndarray


class _Follower:
    """Follows reference points by KLT into every other frame, KLT started from the cameras (:func:`_klt_start`)."""

    def __init__(self, burst: Burst, reconstruction: Reconstruction, greys: list[np.ndarray], others: list[int],
                 config: SampleConfig):
        self.greys, self.others, self.config = greys, others, config
        self.K, self.reference = burst.K, burst.reference
        self.shape = greys[burst.reference].shape
        self.track_inverse_depths = reconstruction.inverse_depth[reconstruction.inverse_depth > 0]
        self.cameras = {}  # frame -> (homography from its de-rotated pixels, de-rotated translation t')
        for frame in others:
            R, t = reconstruction.cam_from_world_R[frame], reconstruction.cam_from_world_t[frame]
            self.cameras[frame] = (derotation_homography(burst.K, R), derotated_translation(R, t))

    def _observe(self, frame: int, points: np.ndarray) -> tuple[np.ndarray, ...]:
        """Flow (P, 2), found (P,), basis (P, 2) and KLT error (P,) of (P, 2) float32 points in one frame."""
        height, width = self.shape
        from_derotated, translation = self.cameras[frame]
        columns = np.clip(np.round(points[:, 0]).astype(int), 0, width - 1)
        rows = np.clip(np.round(points[:, 1]).astype(int), 0, height - 1)
        basis = flow_basis_at(self.K, translation, columns, rows)  # at the pixel the point lies in
        start, levels = _klt_start(points, basis, translation[2], from_derotated, self.track_inverse_depths,
                                   self.config)
        found, ok, error = cv2.calcOpticalFlowPyrLK(
            self.greys[self.reference], self.greys[frame], points.reshape(-1, 1, 2), start.reshape(-1, 1, 2),
            winSize=(self.config.window_px, self.config.window_px), maxLevel=levels, criteria=_KLT_CRITERIA,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=self.config.min_eigenvalue,
        )
        found = found.reshape(-1, 2).astype(np.float64)
        ok = ok.ravel() == 1
        ok &= (found[:, 0] >= 0) & (found[:, 0] <= width - 1) & (found[:, 1] >= 0) & (found[:, 1] <= height - 1)
        flow = _apply_homography(np.linalg.inv(from_derotated), found) - points
        return flow, ok, basis, np.where(ok, error.ravel(), 0.0).astype(np.float64)  # garbage where lost

    def __call__(self, points: np.ndarray) -> _Observations:
        """Follow (P, 2) float32 reference points into every other frame."""
        with ThreadPoolExecutor(max_workers=self.config.threads) as pool:
            observations = list(pool.map(lambda frame: self._observe(frame, points), self.others))
        found = np.stack([o[1] for o in observations])
        flow = np.where(found[..., None], np.stack([o[0] for o in observations]), 0.0)
        tz = np.array([float(self.cameras[frame][1][2]) for frame in self.others])
        return _Observations(flow, found, np.stack([o[2] for o in observations]), tz,
                             np.stack([o[3] for o in observations]))


@dataclass(frozen=True)
class _SampleFit:
    """Each point's fit (P of them): xy (P, 2) reference position; inverse_depth, rms_px (P,); keep (P,) bool,
    passes every test; klt_error (P,) mean KLT error over the ``_ERROR_BASELINE_SHARE`` of the frames of largest
    |a| at the point, where it was found (inf where it was not)."""

    xy: np.ndarray
    inverse_depth: np.ndarray
    rms_px: np.ndarray
    keep: np.ndarray
    klt_error: np.ndarray


def _fit_observations(observations: _Observations, grey: np.ndarray, points: np.ndarray, n_others: int,
                      reprojection_rms_px: float, config: SampleConfig) -> _SampleFit:
    """Fit every point's inverse depth (and offset) to its observations and test it (see triangulate_samples)."""
    flow, found, basis = observations.flow, observations.found, observations.basis
    tz = observations.tz[:, None, None]
    g = basis - tz * flow  # (F-1, P, 2): flow = w g (+ d)
    isotropic = _identity_metrics(len(points))
    metric = _structure_metric(grey, points, config.window_px) if config.structure_weighting else isotropic
    used = found.copy()
    for _ in range(config.fit_rounds + 1):
        w, offset, denominator = _fit_samples(g, flow, used, config.reference_offset, metric)
        predicted = w[None, :, None] * basis / (1.0 + tz * w[None, :, None]) + offset
        residual = _metric_norm(predicted - flow, metric)  # (F-1, P)
        typical_px = float(np.median(residual[found])) if found.any() else 0.0
        used = found & (residual < max(config.outlier_factor * typical_px, config.min_outlier_px))

    n_used = used.sum(axis=0)
    rms_px = np.sqrt(np.sum(used * residual**2, axis=0) / np.maximum(n_used, 1))
    limit_px = config.max_rms_factor * reprojection_rms_px
    keep = (n_used >= config.min_frame_fraction * n_others) & (denominator > 0) & (w > 0)
    if config.structure_weighting and config.min_edge_information > 0:
        _, _, isotropic_denominator = _fit_samples(g, flow, used, config.reference_offset, isotropic)
        keep &= denominator >= config.min_edge_information * isotropic_denominator
    keep &= (rms_px <= limit_px) & (_metric_norm(offset, metric) <= limit_px)
    if config.max_relative_error > 0:  # the standard error of w, from its fit's residuals
        keep &= rms_px <= config.max_relative_error * np.abs(w) * np.sqrt(np.maximum(denominator, 0.0))
    shift = np.einsum("pij,pj->pi", metric, offset)  # the offset across the patch's edges
    baseline = np.linalg.norm(basis, axis=-1)  # (F-1, P)
    largest = found & (baseline >= np.percentile(baseline, 100 * (1 - _ERROR_BASELINE_SHARE), axis=0))
    n_largest = largest.sum(axis=0)
    klt_error = np.where(n_largest > 0, np.sum(np.where(largest, observations.error, 0.0), axis=0)
                         / np.maximum(n_largest, 1), np.inf)
    return _SampleFit((points + shift).astype(np.float64), w, rms_px, keep, klt_error)


def _shift_windows(fit: _SampleFit, grid: np.ndarray, fit_points: Callable[[np.ndarray], _SampleFit],
                   shape: tuple[int, int], config: SampleConfig) -> _SampleFit:
    """Re-fit the kept samples beside depth steps with KLT windows shifted by half a window (triangulate_samples).

    A shifted fit replaces a sample's where it passes the tests and its KLT error is below ``1 - shift_margin``
    times the centred window's and below that of every shifted window before it; the sample stays at its grid
    pixel plus the fitted offset.

    Args:
        fit: the centred windows' fits of the grid pixels.
        grid: (P, 2) float32 grid pixels.
        fit_points: follows (N, 2) float32 reference points into the frames and fits them.
        shape: (H, W) of the reference, px.
        config: the window and the shifts' settings.
    """
    kept = np.flatnonzero(fit.keep)
    if len(kept) < 2:
        return fit
    steps = _beside_steps(fit.xy[kept], fit.inverse_depth[kept], config.shift_radius_px, config.shift_step)
    candidates = kept[steps]
    xy, w, rms_px, error = (a.copy() for a in (fit.xy, fit.inverse_depth, fit.rms_px, fit.klt_error))
    best_shifted_error = np.full(len(error), np.inf)
    half = config.window_px // 2
    height, width = shape
    for shift in ((half, 0), (-half, 0), (0, half), (0, -half)):
        points = grid[candidates] + np.float32(shift)
        inside = (points[:, 0] >= 0) & (points[:, 0] <= width - 1) & (points[:, 1] >= 0) & (points[:, 1] <= height - 1)
        points, moved = points[inside], candidates[inside]
        shifted = fit_points(points)
        better = (shifted.keep & (shifted.klt_error < (1.0 - config.shift_margin) * fit.klt_error[moved])
                  & (shifted.klt_error < best_shifted_error[moved]))
        chosen = moved[better]
        xy[chosen] = shifted.xy[better] - np.asarray(shift, np.float64)
        w[chosen], rms_px[chosen] = shifted.inverse_depth[better], shifted.rms_px[better]
        error[chosen] = best_shifted_error[chosen] = shifted.klt_error[better]
    return _SampleFit(xy, w, rms_px, fit.keep, error)


def _beside_steps(xy: np.ndarray, inverse_depth: np.ndarray, radius_px: float, step: float) -> np.ndarray:
    """(P,) bool: samples with one within ``radius_px`` whose inverse depth differs by more than ``step`` (relative)."""
    first, second = _close_pairs(xy, radius_px)
    ratio = inverse_depth[first] / inverse_depth[second]
    differ = (ratio > 1.0 + step) | (ratio < 1.0 / (1.0 + step))
    beside = np.zeros(len(xy), bool)
    beside[first[differ]] = True
    beside[second[differ]] = True
    return beside


def _close_pairs(xy: np.ndarray, radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (first, second), (N,) each, of every pair of the (P, 2) points at most ``radius_px`` apart."""
    pairs = cKDTree(xy).query_pairs(radius_px, output_type="ndarray")
    return pairs[:, 0], pairs[:, 1]


def _apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(P, 2) float64 pixels ``H [x, y, 1]`` (dehomogenised) of (P, 2) pixels xy."""
    homogeneous = np.c_[xy, np.ones(len(xy))] @ H.T
    return homogeneous[:, :2] / homogeneous[:, 2:]


def _klt_start(grid: np.ndarray, basis: np.ndarray, tz: float, from_derotated: np.ndarray,
               track_inverse_depths: np.ndarray, config: SampleConfig) -> tuple[np.ndarray, int]:
    """Where KLT starts in a frame, (P, 2) float32 px, and how many pyramid levels it runs on.

    The start is the grid pixel moved by the frame's camera at the tracks'
    median inverse depth w_m (the exact flow ``w a / (1 + t'z w)`` in the
    de-rotated frame, then into the frame by ``from_derotated``, K R K^-1).
    What is left to find is the parallax of the scene's depth range, at most
    ``max |a| * max(w_98 - w_m, w_m - w_2)`` px over the tracks' 2nd and 98th
    percentiles. KLT is taken to converge from a start within a quarter of
    its window (a conservative reach), and each pyramid level doubles it.

    Args:
        grid: (P, 2) float32 reference pixels.
        basis: (P, 2) flow per unit inverse depth a at the grid pixels (exact transform), px.
        tz: the frame's de-rotated translation along the optical axis.
        from_derotated: (3, 3) homography from de-rotated pixels to the frame's.
        track_inverse_depths: (T,) positive inverse depths of the bundle-adjusted tracks.
        config: the window and the most pyramid levels.
    """
    if len(track_inverse_depths) == 0:  # no depth to start from: the rotation alone, every level
        return _apply_homography(from_derotated, grid).astype(np.float32), config.pyramid_levels
    low, typical, high = np.percentile(track_inverse_depths, [2, 50, 98])
    start = _apply_homography(from_derotated, grid + typical * basis / (1.0 + tz * typical))
    parallax_px = float(np.max(np.linalg.norm(basis, axis=-1))) * max(high - typical, typical - low)
    reach_px = config.window_px / 4
    levels = 0 if parallax_px <= reach_px else math.ceil(math.log2(parallax_px / reach_px))
    return start.astype(np.float32), min(levels, config.pyramid_levels)


def beside_depth_edges(xy: np.ndarray, inverse_depth: np.ndarray, radius_px: float, step: float) -> np.ndarray:
    """(P,) bool: samples with a sample within ``radius_px`` whose inverse depth is lower by more than ``step``.

    These are the nearer samples beside a depth edge: the true ones on the
    nearer surface and the ones on the farther surface that took the nearer
    depth. Dropping both leaves the edge to the colour-guided propagation.

    Args:
        xy: (P, 2) reference pixel positions.
        inverse_depth: (P,) positive inverse depths.
        radius_px: how far to look, pixels.
        step: relative step, a sample being dropped when ``w (1 - step) > w_other``.

    >>> beside_depth_edges(np.array([[0.0, 0], [5, 0], [50, 0]]), np.array([1.0, 0.5, 1.0]), 10.0, 0.15).tolist()
    [True, False, False]
    """
    first, second = _close_pairs(xy, radius_px)
    beside = np.zeros(len(xy), bool)
    beside[first[inverse_depth[first] * (1.0 - step) > inverse_depth[second]]] = True
    beside[second[inverse_depth[second] * (1.0 - step) > inverse_depth[first]]] = True
    return beside


def _structure_metric(grey: np.ndarray, grid: np.ndarray, window_px: int) -> np.ndarray:
    """(P, 2, 2) structure tensor of the ``window_px``-sided patch at each grid pixel, over its largest eigenvalue.

    Args:
        grey: (H, W) uint8 tracking copy of the reference.
        grid: (P, 2) integer pixel positions (float32).
        window_px: patch side, px (KLT's window).

    A flat patch (no gradient) gets the identity.
    """
    image = grey.astype(np.float32)
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3)
    rows, cols = grid[:, 1].astype(int), grid[:, 0].astype(int)
    xx, xy, yy = (cv2.blur(product, (window_px, window_px))[rows, cols].astype(np.float64)
                  for product in (gx * gx, gx * gy, gy * gy))
    tensor = np.stack([np.stack([xx, xy], axis=-1), np.stack([xy, yy], axis=-1)], axis=-2)
    largest = np.linalg.eigvalsh(tensor)[:, 1]
    flat = largest <= 1e-12
    tensor[flat] = np.eye(2)
    largest[flat] = 1.0
    return tensor / largest[:, None, None]


def _identity_metrics(n_samples: int) -> np.ndarray:
    """(P, 2, 2) identity metrics (read-only view): plain pixel distances."""
    return np.broadcast_to(np.eye(2), (n_samples, 2, 2))


def _metric_norm(vectors: np.ndarray, metric: np.ndarray) -> np.ndarray:
    """``sqrt(v^T M v)`` of (..., P, 2) vectors in the (P, 2, 2) metrics M of their samples, shape (..., P)."""
    return np.sqrt(np.maximum(np.einsum("...pi,pij,...pj->...p", vectors, metric, vectors), 0.0))


def _fit_samples(g: np.ndarray, flow: np.ndarray, used: np.ndarray, with_offset: bool,
                 metric: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares ``flow_i = w g_i (+ d)`` per sample over the frames used (triangulate_samples).

    Args:
        g: (F-1, P, 2) flow per unit inverse depth of each frame, px.
        flow: (F-1, P, 2) measured flow, px.
        used: (F-1, P) bool observations to fit.
        with_offset: fit the reference offset d too.
        metric: (P, 2, 2) symmetric positive semi-definite M of each sample: the residuals r minimise
            ``sum_i r_i^T M r_i`` (None: the identity, plain least squares).

    Returns:
        w (P,), d (P, 2) px (0 without the offset), and the normal equation's
        denominator (P,): 0 where w is undetermined.
    """
    if metric is None:
        metric = _identity_metrics(g.shape[1])
    if with_offset:  # whatever M, the best d makes the residuals' mean 0: centring drops it
        weight = used[..., None].astype(np.float64)
        count = np.maximum(used.sum(axis=0), 1)[:, None]  # (P, 1)
        g_mean, flow_mean = np.sum(weight * g, axis=0) / count, np.sum(weight * flow, axis=0) / count
        g, flow = g - g_mean, flow - flow_mean  # centred: the offset drops out
    numerator = np.sum(used * np.einsum("fpi,pij,fpj->fp", g, metric, flow), axis=0)
    denominator = np.sum(used * np.einsum("fpi,pij,fpj->fp", g, metric, g), axis=0)
    w = numerator / np.maximum(denominator, 1e-12)
    offset = flow_mean - w[:, None] * g_mean if with_offset else np.zeros((len(w), 2))
    return w, offset, denominator


@dataclass(frozen=True)
class InitialDepthConfig:
    samples: SampleConfig = SampleConfig()
    propagation: PropagationConfig = PropagationConfig()
    use_samples: bool = True  # False: propagate the bundle-adjusted tracks alone, as the paper
    # with the grid samples, points whose inverse depth differs by more than this share from what the propagation
    # of the other points gives at them are dropped (beyond; see agree_with_neighbours; 0: keep all). On generated
    # bursts outside the benchmarks (seeds 50-55) the propagated bad pixels fall from 5.53 to 4.77 / 4.69 / 4.70 /
    # 4.87 % on average at 0.08 / 0.1 / 0.12 / 0.14, on every burst at 0.1. The tracks alone are too sparse to
    # predict one another (on the nine bursts of docs/init_depth.md the test took the tracks-only depth from 21.2
    # to 24.1 % bad pixels on average), so it does not run without the samples
    max_disagreement: float = 0.1
    # the propagated depth's colour-guided weighted median (beyond; depth.median_filter; iterations=0: off)
    median: MedianConfig = MedianConfig()


def agree_with_neighbours(reference: np.ndarray, points: SparseDepth, spacing_px: int, max_disagreement: float,
                          config: PropagationConfig = PropagationConfig(), downscale: int = 2) -> np.ndarray:
    """(P,) bool: the points whose inverse depth the propagation of the other points reproduces (cross-validation).

    The points are split into four folds by the parity of the ``spacing_px`` cell they lie in (so a point's
    nearest neighbours on the sampling grid are in other folds); each fold is left out in turn, the others are
    propagated (on the reference reduced ``downscale`` times), and a left-out point agrees when its inverse
    depth w and the propagated one w' at its pixel satisfy ``|w' / w - 1| <= max_disagreement``. A fold that
    holds every point is not tested.

    **Beyond** the paper. A sample or track whose KLT window straddled a depth edge often takes the depth of the
    surface across it, which the fit's residuals do not reveal (see triangulate_samples), and with the data
    weight of the propagation it paints that depth over the surface it lies on. The colour-guided propagation
    of its neighbours fills its pixel from its own side of the colour edge, and so disagrees with it. On
    generated bursts outside the benchmarks (seeds 50-55) the wrong points (off by more than 10 % from the
    truth) are 1.9-3.1 % of the points; dropping all of them would bring the propagated bad pixels from 5.5
    to 3.4 % on average. The test at 0.1 drops 1.7-3.5 % of the points, of which 34-50 % are wrong ones (it
    finds 30-57 % of the wrong ones), and brings them to 4.7 %. At half resolution (the default
    ``downscale``) it finds the same (4.69 % against 4.68 % at full resolution) in about 60 % of the time.

    Args:
        reference: (H, W, 3) float32 RGB in [0, 1], the reference frame.
        points: the sparse points, positive inverse depths.
        spacing_px: side of the cells that assign the folds, px (the grid samples' spacing).
        max_disagreement: largest relative difference of a point from its cross-validated value.
        config: the propagation's settings.
        downscale: integer reduction of the reference for the cross-validating propagations.
    """
    height, width = reference.shape[:2]
    fold = (points.xy[:, 0] // spacing_px).astype(int) % 2 + 2 * ((points.xy[:, 1] // spacing_px).astype(int) % 2)
    if downscale > 1:
        height, width = height // downscale, width // downscale
        reference = cv2.resize(reference, (width, height), interpolation=cv2.INTER_AREA)
    xy = (points.xy + 0.5) / downscale - 0.5  # on the reduced reference
    rows, columns = _nearest_pixels(points.xy, (height, width), downscale)
    agree = np.ones(len(points.xy), bool)
    for left_out in range(4):
        held = fold == left_out
        if held.all() or not held.any():
            continue  # every point in one fold (a tiny set): nothing to validate it against
        dense = propagate(reference, xy[~held], points.inverse_depth[~held], config)
        cross_validated = dense[rows[held], columns[held]]
        agree[held] = np.abs(cross_validated / points.inverse_depth[held] - 1.0) <= max_disagreement
    return agree


def dense_inverse_depth(reference: np.ndarray, xy: np.ndarray, inverse_depth: np.ndarray,
                        config: InitialDepthConfig = InitialDepthConfig()) -> np.ndarray:
    """(H, W) float32: the propagation of (P, 2) points' (P,) inverse depths over the (H, W, 3) float32
    reference, then its weighted median (``config.median``); what the pipeline does, in one call."""
    dense = propagate(reference, xy, inverse_depth, config.propagation)
    return weighted_median(dense, reference, config.median)


@dataclass(frozen=True)
class InitialDepth:
    """The dense initial inverse depth and the sparse points it was propagated from.

    Attributes:
        inverse_depth: (H, W) float32, gauge of the reconstruction.
        points: the sparse points (tracks first, then grid samples).
        n_tracks: how many of the points are bundle-adjusted tracks.
    """

    inverse_depth: np.ndarray
    points: SparseDepth
    n_tracks: int


def sparse_points(
    burst: Burst, reconstruction: Reconstruction, config: InitialDepthConfig = InitialDepthConfig(),
    equalization: str = "global",
) -> tuple[SparseDepth, int]:
    """The points to propagate: the tracks in front of the camera, then the grid samples unless disabled;
    with the samples, less the points that disagree with the others (``max_disagreement``,
    :func:`agree_with_neighbours`).

    Returns:
        The points and how many of them (the first) are bundle-adjusted tracks.

    Raises:
        ReconstructionError: no point with a positive inverse depth.
    """
    in_front = reconstruction.inverse_depth > 0
    xy = [reconstruction.reference_xy[in_front]]
    values = [reconstruction.inverse_depth[in_front]]
    rms = [np.zeros(int(in_front.sum()))]
    if config.use_samples:
        samples = triangulate_samples(burst, reconstruction, config.samples, equalization)
        xy.append(samples.xy)
        values.append(samples.inverse_depth)
        rms.append(samples.rms_px)
    points = SparseDepth(np.concatenate(xy), np.concatenate(values), np.concatenate(rms))
    if len(points.xy) == 0:
        raise ReconstructionError("no sparse point lies in front of the camera: the camera motion is unreliable")
    n_tracks = int(in_front.sum())
    if config.use_samples and config.max_disagreement > 0:
        keep = agree_with_neighbours(burst.frame(burst.reference), points, config.samples.spacing_px,
                                     config.max_disagreement, config.propagation)
        points = SparseDepth(points.xy[keep], points.inverse_depth[keep], points.rms_px[keep])
        n_tracks = int(keep[:n_tracks].sum())
    return points, n_tracks
