"""Grid samples: a regular grid of reference pixels followed by KLT and triangulated with the known cameras.

**Beyond** the paper, whose propagation starts from the bundle-adjusted tracks alone: they sit on corners,
cluster on textured objects and leave whole regions without data. Each grid pixel is followed by KLT into
every frame (the tracking copies of motion.track), its match is carried into the de-rotated frame, and the
flows v_i there are explained by one inverse depth w: ``v_i (1 + t'z w) = w a_i`` (the exact flow-depth
transform, geometry.flow_depth) is linear in w, ``v_i = w g_i`` with ``g_i = a_i - t'z v_i``. Observations
far from the fit are dropped and the fit repeated; samples on flat texture or with an inconsistent fit are
dropped. Refinements of that fit, each switchable for the ablations of docs/init_depth.md (measurements
there and in docs/findings.md):

- *Reference offset* (``SampleConfig.reference_offset``): KLT matches every frame against the same reference
  patch, so the reference's noise shifts the match by the same 2-D offset d in every frame. The fit is
  ``v_i = w g_i + d``, a regression with intercept (the baselines differ from frame to frame), and the sample
  sits at the grid pixel plus d, as the bundle adjustment refines its tracks' reference pixels.
- *Structure weighting* (``SampleConfig.structure_weighting``): KLT's error covariance is about
  ``sigma^2 G^-1``, G the structure tensor of the reference patch, so on an edge the match slides along the
  edge. The residuals are measured in the metric ``G / lambda_max(G)``; the hand shake turns the epipolar
  direction a_i from frame to frame, so an edge still fixes w. An edge that lies along the epipolar
  directions tells little: a sample is dropped where the fit's denominator in the metric is below
  _MIN_EDGE_INFORMATION of its isotropic one. Weighted or not, a sample is dropped where the standard error
  of its w (RMS residual over the square root of the denominator) exceeds ``max_relative_error`` of w.
- *KLT started from the cameras*: at the grid pixel moved by the camera at the tracks' median inverse depth,
  on only as many pyramid levels as the parallax of the scene's depth range needs (:func:`_klt_start`).
- *Shifted windows* (``SampleConfig.shifted_windows``): a KLT window that straddles a depth edge follows a
  blend of both surfaces' motions, which one inverse depth explains about as well as a true one. The samples
  beside a depth step are followed again with the window shifted by half a window to each side; the kept fit
  of least KLT error (over the frames of largest |a|, where the surfaces' motions differ most) gives the
  sample its depth, a shifted one only where it is better by _SHIFT_MARGIN.
- *Edge drop* (``SampleConfig.edge_radius_px``): such a window follows the nearer surface's outline, so the
  samples on the farther side take the nearer depth; the nearer samples beside a depth edge are dropped and
  the edge is left to the colour-guided propagation (point_filters.depth_steps).
"""

import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry.flow_depth import derotated_translation, flow_basis_at
from ..motion.track import tracking_copy
from ..types import Burst, Reconstruction, SparseDepth
from .derotate import derotation_homography
from .point_filters import depth_steps

SAMPLE_SPACING_PX = 6  # grid step of the samples, px
KLT_WINDOW_PX = 15  # KLT window side, px
MAX_PYRAMID_LEVELS = 3  # KLT pyramid levels at most; each frame gets as many as its parallax needs (_klt_start)
_KLT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
_MIN_EIGENVALUE = 1e-3  # KLT's texture floor (normalised minimum eigenvalue): flat samples are lost
_OUTLIER_FACTOR = 3.0  # observations off by more than this times the median residual are dropped ...
_MIN_OUTLIER_PX = 0.1  # ... or by more than this, whichever is larger
_FIT_ROUNDS = 3  # re-fits after dropping outlier observations
_MIN_FRAME_FRACTION = 0.5  # a sample must be seen in at least this share of the other frames
# with the structure weighting, a sample is dropped when its patch's gradients see less than this share of the
# flow's depth information (the fit's denominator against the isotropic one's): an edge along the epipolar lines
_MIN_EDGE_INFORMATION = 0.3
EDGE_STEP = 0.15  # edge drop: a neighbour whose inverse depth is below (1 - this) of a sample's is across an edge
_SHIFT_RADIUS_PX = 12.0  # shifted windows: a sample is beside a step when a neighbour this close ...
_SHIFT_STEP = 1.0 - 1.0 / 1.08  # ... is 8 % farther or nearer (depth_steps' relative step)
_SHIFT_MARGIN = 0.05  # a shifted window replaces the centred one where its KLT error is lower by this share
_ERROR_BASELINE_SHARE = 0.2  # a point's KLT error is averaged over this share of the frames, those of largest |a|
_THREADS = 2  # frames followed at once (OpenCV releases the interpreter)


@dataclass(frozen=True)
class SampleConfig:
    """Which of the fit's refinements and tests run (see the module docstring)."""

    # samples whose RMS residual (or reference offset) exceeds this times the tracks' reprojection RMS are dropped
    max_rms_factor: float = 2.0
    reference_offset: bool = True  # fit each sample's reference position too
    structure_weighting: bool = True  # weigh each sample's flow residuals by its patch's structure tensor
    # samples whose inverse depth has a standard error (RMS residual / sqrt(fit denominator)) above this share
    # of it are dropped (0: keep all)
    max_relative_error: float = 0.1
    edge_radius_px: float = 24.0  # nearer samples beside a depth edge this close are dropped, px (0: keep all)
    shifted_windows: bool = True  # re-follow the samples beside depth steps with shifted KLT windows

    def __post_init__(self):
        if not self.max_rms_factor > 0:
            raise ValueError(f"max_rms_factor must be positive, got {self.max_rms_factor}")
        if not (self.max_relative_error >= 0 and self.edge_radius_px >= 0):
            raise ValueError(f"max_relative_error and edge_radius_px must be at least 0, got "
                             f"{self.max_relative_error} and {self.edge_radius_px}")


def triangulate_samples(
    burst: Burst, reconstruction: Reconstruction, config: SampleConfig = SampleConfig(), equalization: str = "global"
) -> SparseDepth:
    """Inverse depths of a regular grid of reference pixels, from KLT flow and the known poses.

    Args:
        burst: the frames (F, H, W, 3) and K.
        reconstruction: the bundle-adjusted cameras and tracks.
        config: which refinements and tests run.
        equalization: of the tracking copies, as motion.track's.

    Returns:
        The samples that KLT could follow into enough frames, whose fit is as consistent as the bundle
        adjustment's tracks (RMS residual, and the reference offset |d|, at most ``max_rms_factor`` times their
        reprojection RMS; in the structure metric when weighted), whose w is precise enough and that are not
        beside a depth edge on its nearer side; possibly none (flat or unmoving scene).
    """
    ref = burst.reference
    greys = [tracking_copy(burst.frame(i), equalization) for i in range(burst.n_frames)]
    height, width = greys[ref].shape
    offset = SAMPLE_SPACING_PX // 2
    ys, xs = np.mgrid[offset:height:SAMPLE_SPACING_PX, offset:width:SAMPLE_SPACING_PX]
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
    others = [i for i in range(burst.n_frames) if i != ref]
    follow = _Follower(burst, reconstruction, greys, others)

    def fit_points(points: np.ndarray) -> _SampleFit:
        return _fit_observations(follow(points), greys[ref], points, len(others),
                                 reconstruction.reprojection_rms_px, config)

    fit = fit_points(grid)
    if config.shifted_windows:
        fit = _shift_windows(fit, grid, fit_points, (height, width))
    xy, w, rms_px = fit.xy[fit.keep], fit.inverse_depth[fit.keep], fit.rms_px[fit.keep]
    if config.edge_radius_px > 0:
        nearer, _ = depth_steps(xy, w, config.edge_radius_px, EDGE_STEP)
        xy, w, rms_px = xy[~nearer], w[~nearer], rms_px[~nearer]
    return SparseDepth(xy, w, rms_px)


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

    def __init__(self, burst: Burst, reconstruction: Reconstruction, greys: list[np.ndarray], others: list[int]):
        self.greys, self.others = greys, others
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
        start, levels = _klt_start(points, basis, translation[2], from_derotated, self.track_inverse_depths)
        found, ok, error = cv2.calcOpticalFlowPyrLK(
            self.greys[self.reference], self.greys[frame], points.reshape(-1, 1, 2), start.reshape(-1, 1, 2),
            winSize=(KLT_WINDOW_PX, KLT_WINDOW_PX), maxLevel=levels, criteria=_KLT_CRITERIA,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=_MIN_EIGENVALUE,
        )
        found = found.reshape(-1, 2).astype(np.float64)
        ok = ok.ravel() == 1
        ok &= (found[:, 0] >= 0) & (found[:, 0] <= width - 1) & (found[:, 1] >= 0) & (found[:, 1] <= height - 1)
        flow = _apply_homography(np.linalg.inv(from_derotated), found) - points
        return flow, ok, basis, np.where(ok, error.ravel(), 0.0).astype(np.float64)  # garbage where lost

    def __call__(self, points: np.ndarray) -> _Observations:
        """Follow (P, 2) float32 reference points into every other frame."""
        with ThreadPoolExecutor(max_workers=_THREADS) as pool:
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
    """Fit every point's inverse depth (and offset) to its observations and test it (see the module docstring)."""
    flow, found, basis = observations.flow, observations.found, observations.basis
    tz = observations.tz[:, None, None]
    g = basis - tz * flow  # (F-1, P, 2): flow = w g (+ d)
    isotropic = _identity_metrics(len(points))
    metric = _structure_metric(grey, points, KLT_WINDOW_PX) if config.structure_weighting else isotropic
    used = found.copy()
    for _ in range(_FIT_ROUNDS + 1):
        w, offset, denominator = _fit_samples(g, flow, used, config.reference_offset, metric)
        predicted = w[None, :, None] * basis / (1.0 + tz * w[None, :, None]) + offset
        residual = _metric_norm(predicted - flow, metric)  # (F-1, P)
        typical_px = float(np.median(residual[found])) if found.any() else 0.0
        used = found & (residual < max(_OUTLIER_FACTOR * typical_px, _MIN_OUTLIER_PX))

    n_used = used.sum(axis=0)
    rms_px = np.sqrt(np.sum(used * residual**2, axis=0) / np.maximum(n_used, 1))
    limit_px = config.max_rms_factor * reprojection_rms_px
    keep = (n_used >= _MIN_FRAME_FRACTION * n_others) & (denominator > 0) & (w > 0)
    if config.structure_weighting:
        _, _, isotropic_denominator = _fit_samples(g, flow, used, config.reference_offset, isotropic)
        keep &= denominator >= _MIN_EDGE_INFORMATION * isotropic_denominator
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
                   shape: tuple[int, int]) -> _SampleFit:
    """Re-fit the kept samples beside depth steps with KLT windows shifted by half a window (module docstring).

    A shifted fit replaces a sample's where it passes the tests and its KLT error is below ``1 - _SHIFT_MARGIN``
    times the centred window's and below that of every shifted window before it; the sample stays at its grid
    pixel plus the fitted offset.

    Args:
        fit: the centred windows' fits of the grid pixels.
        grid: (P, 2) float32 grid pixels.
        fit_points: follows (N, 2) float32 reference points into the frames and fits them.
        shape: (H, W) of the reference, px.
    """
    kept = np.flatnonzero(fit.keep)
    if len(kept) < 2:
        return fit
    nearer, farther = depth_steps(fit.xy[kept], fit.inverse_depth[kept], _SHIFT_RADIUS_PX, _SHIFT_STEP)
    candidates = kept[nearer | farther]
    xy, w, rms_px, error = (a.copy() for a in (fit.xy, fit.inverse_depth, fit.rms_px, fit.klt_error))
    best_shifted_error = np.full(len(error), np.inf)
    half = KLT_WINDOW_PX // 2
    height, width = shape
    for shift in ((half, 0), (-half, 0), (0, half), (0, -half)):
        points = grid[candidates] + np.float32(shift)
        inside = (points[:, 0] >= 0) & (points[:, 0] <= width - 1) & (points[:, 1] >= 0) & (points[:, 1] <= height - 1)
        points, moved = points[inside], candidates[inside]
        if len(moved) == 0:
            continue
        shifted = fit_points(points)
        better = (shifted.keep & (shifted.klt_error < (1.0 - _SHIFT_MARGIN) * fit.klt_error[moved])
                  & (shifted.klt_error < best_shifted_error[moved]))
        chosen = moved[better]
        xy[chosen] = shifted.xy[better] - np.asarray(shift, np.float64)
        w[chosen], rms_px[chosen] = shifted.inverse_depth[better], shifted.rms_px[better]
        error[chosen] = best_shifted_error[chosen] = shifted.klt_error[better]
    return _SampleFit(xy, w, rms_px, fit.keep, error)


def _apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(P, 2) float64 pixels ``H [x, y, 1]`` (dehomogenised) of (P, 2) pixels xy."""
    homogeneous = np.c_[xy, np.ones(len(xy))] @ H.T
    return homogeneous[:, :2] / homogeneous[:, 2:]


def _klt_start(grid: np.ndarray, basis: np.ndarray, tz: float, from_derotated: np.ndarray,
              track_inverse_depths: np.ndarray) -> tuple[np.ndarray, int]:
    """Where KLT starts in a frame, (P, 2) float32 px, and how many pyramid levels it runs on.

    The start is the grid pixel moved by the frame's camera at the tracks' median inverse depth w_m (the exact
    flow ``w a / (1 + t'z w)`` in the de-rotated frame, then into the frame by ``from_derotated``, K R K^-1).
    What is left to find is the parallax of the scene's depth range, at most
    ``max |a| * max(w_98 - w_m, w_m - w_2)`` px over the tracks' 2nd and 98th percentiles. KLT is taken to
    converge from a start within a quarter of its window (a conservative reach), and each pyramid level
    doubles it; at most MAX_PYRAMID_LEVELS.

    Args:
        grid: (P, 2) float32 reference pixels.
        basis: (P, 2) flow per unit inverse depth a at the grid pixels (exact transform), px.
        tz: the frame's de-rotated translation along the optical axis.
        from_derotated: (3, 3) homography from de-rotated pixels to the frame's.
        track_inverse_depths: (T,) positive inverse depths of the bundle-adjusted tracks.
    """
    if len(track_inverse_depths) == 0:  # no depth to start from: the rotation alone, every level
        return _apply_homography(from_derotated, grid).astype(np.float32), MAX_PYRAMID_LEVELS
    low, typical, high = np.percentile(track_inverse_depths, [2, 50, 98])
    start = _apply_homography(from_derotated, grid + typical * basis / (1.0 + tz * typical))
    parallax_px = float(np.max(np.linalg.norm(basis, axis=-1))) * max(high - typical, typical - low)
    reach_px = KLT_WINDOW_PX / 4
    levels = 0 if parallax_px <= reach_px else math.ceil(math.log2(parallax_px / reach_px))
    return start.astype(np.float32), min(levels, MAX_PYRAMID_LEVELS)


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
    return np.sqrt(np.maximum(_metric_dot(vectors, metric, vectors), 0.0))


def _metric_dot(a: np.ndarray, metric: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^T M b`` of (..., P, 2) vectors a and b in the (P, 2, 2) metrics M of their samples, shape (..., P)
    (written out: NumPy's einsum of these shapes is 6x slower)."""
    metric_b_x = metric[:, 0, 0] * b[..., 0] + metric[:, 0, 1] * b[..., 1]
    metric_b_y = metric[:, 1, 0] * b[..., 0] + metric[:, 1, 1] * b[..., 1]
    return a[..., 0] * metric_b_x + a[..., 1] * metric_b_y


def _fit_samples(g: np.ndarray, flow: np.ndarray, used: np.ndarray, with_offset: bool,
                metric: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares ``flow_i = w g_i (+ d)`` per sample over the frames used (see the module docstring).

    With the offset d, ``w = sum_i (g_i - g_mean) . (v_i - v_mean) / sum_i |g_i - g_mean|^2`` and
    ``d = v_mean - w g_mean`` (means over the frames used; dots in the metric M); without it
    ``w = sum_i g_i . v_i / sum_i |g_i|^2``.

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
    numerator = np.sum(used * _metric_dot(g, metric, flow), axis=0)
    denominator = np.sum(used * _metric_dot(g, metric, g), axis=0)
    w = numerator / np.maximum(denominator, 1e-12)
    offset = flow_mean - w[:, None] * g_mean if with_offset else np.zeros((len(w), 2))
    return w, offset, denominator
