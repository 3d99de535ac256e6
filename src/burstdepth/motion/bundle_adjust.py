"""Small-motion bundle adjustment (paper Eq. 1, with the exact rotation model).

Unknowns: per non-reference frame a rotation vector ``r_i`` and a translation
``t_i`` (cam_from_world), per track one inverse depth ``w_j`` in the reference
frame. Track j's reference pixel defines its ray ``x_j = K^-1 [u_j, 1]`` and
its world point ``X_j = x_j / w_j``, so in frame i it projects to

    u_ij = pi(K (R_i x_j + w_j t_i))        (scale-free: multiplied through by w_j)

**Beyond** the paper: optionally (the default) the reference pixel of each track
is refined too, by a 2-D offset ``d_j`` with ``x_j = K^-1 [u_j + d_j, 1]``, and
the reference position becomes one observation among the others. KLT matches
every frame against the reference patch, so the reference's noise shifts a
track by nearly the same amount in every frame; with a fixed reference pixel
that shift can only be explained by a wrong depth or motion.

Levenberg-Marquardt minimises the robust (Huber) reprojection error. The point
block of the normal equations is block-diagonal (1x1, or 3x3 with the offsets),
so each step solves the small dense Schur complement over the camera
parameters (6 per frame) and back-substitutes the points. Rounds of outlier
rejection follow the robust solve.

Initialisation as the paper: rotations and translations zero, one constant
depth for every point. **Beyond**: small-motion bundle adjustment has more
than one basin (a scene dominated by a plane admits two motions that explain
its flow; on real kitchen frames the zero start lands in the worse one), so
the paper's start competes with six others whose translations ramp along +-x,
+-y, +-z over the burst. Each start is solved briefly on a subset of the
tracks; the full solve starts from the motion with the lowest cost.

**Beyond**, as Ha et al. 2016 do (bundle_adjust_lens): the focal length and
radial distortion (k1, k2, geometry.distortion) as unknowns shared by all
frames; observations and rays are then taken in the pinhole image of the
current lens. Their Jacobian columns are central differences; they join the
cameras in the Schur complement, with a weak prior towards the starting focal
length and no distortion, and are freed only after a pinhole solve.

Gauge: the reference camera is the identity (not a variable) and the median
sparse depth is 1 (re-imposed after every step; the residuals do not change
under ``w -> w s, t -> t / s``).
"""

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from ..errors import ReconstructionError, TooLittleParallaxError
from ..geometry.camera import pixel_rays, project
from ..geometry.distortion import NO_DISTORTION, Distortion, undistort_pixels
from ..geometry.rotation import first_order_rotation, so3_exp, so3_log
from ..types import Reconstruction, Tracks

ROTATION_MODELS = ("exact", "first_order")
_INITIAL_DEPTH = 1.0  # the constant depth every point starts at (gauge units)
_MULTISTART_POINTS = 80  # tracks the competing starts are solved on
_MULTISTART_ITERATIONS = 6  # Levenberg-Marquardt iterations per start
_MULTISTART_TRANSLATION = 0.02  # the ramps' final translation (gauge units: median depth 1)
_MULTISTART_MARGIN = 0.1  # another start replaces the paper's only if its cost is this much lower
_MAX_ITERATIONS = 60  # Levenberg-Marquardt iterations per round
_RELATIVE_TOLERANCE = 1e-6  # stop when an accepted step lowers the cost less than this
_HUBER_PX = 1.0  # the robust loss is quadratic below, linear above this error
_OUTLIER_SIGMAS = 3.0  # reject errors above this many robust standard deviations ...
_MIN_OUTLIER_THRESHOLD_PX = 0.5  # ... but never below this error
_MIN_OBSERVATIONS = 3  # tracks with fewer inlier observations (reference excluded) are dropped
_MIN_POINTS = 30  # fewer points left: the reconstruction is degenerate
_MIN_PARALLAX_PX = 0.3  # the largest per-frame median parallax must exceed this
_MAX_REPROJECTION_RMS_PX = 2.0  # worse after the solve: it failed


@dataclass(frozen=True)
class BundleAdjustConfig:
    rotation_model: Literal["exact", "first_order"] = "exact"  # exp map, or the paper's I + [r]x
    refine_reference: bool = True  # refine each track's reference pixel (beyond the paper), or keep it fixed
    multistart: bool = True  # also try the six ramped translation starts (beyond the paper)
    outlier_rounds: int = 2  # reject outliers and re-solve this many times

    def __post_init__(self):
        if self.rotation_model not in ROTATION_MODELS:
            raise ValueError(f"unknown rotation model {self.rotation_model!r}: use 'exact' or 'first_order'")
        if self.outlier_rounds < 0:
            raise ValueError(f"outlier_rounds must be at least 0, got {self.outlier_rounds}")


_EXACT_FIT_COST = 1e-24  # per observation (px^2): an exact fit, as on noise-free tracks


@dataclass
class _Problem:
    """The fixed data of one solve over all F frames (the reference's pose stays the identity)."""

    K: np.ndarray  # (3, 3)
    observed: np.ndarray  # (F, P, 2) pixels, 0 where not observed; the reference row is the detected corners
    reference: int
    rotation_model: str
    refine_reference: bool
    calibrate_lens: bool = False  # the focal length and radial distortion are unknowns too

    @property
    def n_point_params(self) -> int:
        return 3 if self.refine_reference else 1  # inverse depth (+ reference pixel offset)


@dataclass(frozen=True)
class _State:
    rotation_vectors: np.ndarray  # (F, 3) radians; the reference's stays zero
    translations: np.ndarray  # (F, 3); the reference's stays zero
    inverse_depths: np.ndarray  # (P,)
    reference_offsets: np.ndarray  # (P, 2) pixels added to the detected reference positions
    lens: np.ndarray = field(default_factory=lambda: np.zeros(_LENS_PARAMS))  # log focal scale, k1, k2


_LENS_PARAMS = 3
_LENS_STEPS = np.array([1e-6, 1e-6, 1e-6])  # central-difference steps of the lens parameters
# Small motion barely tells a focal length from radial distortion (they bend the image motion alike), so
# the lens parameters have a weak Gaussian prior around the start (focal length) and no distortion. It is
# weighed against tracks of this noise: a deviation of one sigma costs as much as one such track error.
_LENS_PRIOR_SIGMAS = np.array([0.05, 0.05, 0.05])  # log focal scale, k1, k2
_TRACK_NOISE_PX = 0.1
_LENS_PRIOR_WEIGHTS = (_TRACK_NOISE_PX / _LENS_PRIOR_SIGMAS) ** 2  # px^2 per squared parameter


def _prior_cost(problem: _Problem, state: _State) -> float:
    """The lens prior's cost, px^2 (0 without lens calibration)."""
    return 0.5 * float(np.sum(_LENS_PRIOR_WEIGHTS * state.lens**2)) if problem.calibrate_lens else 0.0


def _intrinsics(problem: _Problem, state: _State) -> tuple[np.ndarray, Distortion]:
    """The state's K (the problem's, focal lengths scaled by exp(lens[0])) and distortion (k1, k2)."""
    K = problem.K.copy()
    K[0, 0] *= np.exp(state.lens[0])
    K[1, 1] *= np.exp(state.lens[0])
    return K, (float(state.lens[1]), float(state.lens[2]))


def _pinhole(problem: _Problem, state: _State, K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Observed pixel positions (..., 2) in the pinhole image of the state's lens (unchanged without lens)."""
    return undistort_pixels(K, _intrinsics(problem, state)[1], xy) if problem.calibrate_lens else xy


def rotation_matrices(rotation_vectors: np.ndarray, model: str) -> np.ndarray:
    """(F, 3, 3) matrices of (F, 3) rotation vectors under the chosen model."""
    if model == "exact":
        return so3_exp(rotation_vectors)
    if model == "first_order":
        return first_order_rotation(rotation_vectors)
    raise ValueError(f"unknown rotation model {model!r}: use 'exact' or 'first_order'")


def _rays(problem: _Problem, state: _State) -> np.ndarray:
    """(P, 3) reference rays x_j, z = 1."""
    K, _ = _intrinsics(problem, state)
    return pixel_rays(K, _pinhole(problem, state, K, problem.observed[problem.reference] + state.reference_offsets))


def _camera_points(problem: _Problem, state: _State):
    """Rotations (F, 3, 3), rotated rays R_i x_j (F, P, 3), camera-frame points R_i x_j + w_j t_i (F, P, 3)."""
    R = rotation_matrices(state.rotation_vectors, problem.rotation_model)
    rotated = _rays(problem, state) @ R.transpose(0, 2, 1)  # R_i x_j for every frame, (F, P, 3)
    points = rotated + state.inverse_depths[None, :, None] * state.translations[:, None, :]
    return R, rotated, points


def _residuals(problem: _Problem, state: _State) -> np.ndarray:
    """Observed minus predicted pixels (in the pinhole image of the state's lens), (F, P, 2); the reference
    row is minus the offsets."""
    _, _, points = _camera_points(problem, state)
    K, _ = _intrinsics(problem, state)
    return _pinhole(problem, state, K, problem.observed) - project(K, points)


def _lens_jacobian(problem: _Problem, state: _State) -> np.ndarray:
    """d predicted / d lens parameters, (F, P, 2, 3), by central differences of the residuals."""
    columns = []
    for index, step in enumerate(_LENS_STEPS):
        shift = np.zeros(_LENS_PARAMS)
        shift[index] = step
        ahead = _residuals(problem, replace(state, lens=state.lens + shift))
        behind = _residuals(problem, replace(state, lens=state.lens - shift))
        columns.append((behind - ahead) / (2.0 * step))  # residual = observed - predicted
    return np.stack(columns, axis=-1)


def _huber(error_px: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Huber cost and IRLS weight of error norms, both shaped like ``error_px``."""
    quadratic = error_px <= delta
    cost = np.where(quadratic, 0.5 * error_px**2, delta * (error_px - 0.5 * delta))
    weight = np.where(quadratic, 1.0, delta / np.maximum(error_px, delta))
    return cost, weight


def _robust_cost(residuals: np.ndarray, mask: np.ndarray, delta: float) -> float:
    cost, _ = _huber(np.linalg.norm(residuals, axis=-1), delta)
    return float(np.sum(cost * mask))


def _normal_equations(problem: _Problem, state: _State, residuals: np.ndarray, weights: np.ndarray):
    """Blocks of J^T W J and J^T W e over the non-reference cameras (F' = F - 1) and the points.

    Returns H_cc (F', 6, 6), H_cp (F', 6, P, n), H_pp (P, n, n), g_c (F', 6), g_p (P, n),
    n = 1 (inverse depth) or 3 (inverse depth, reference offset x, y), and with lens calibration the lens
    blocks H_ll (3, 3) (with the prior), H_lc (F', 3, 6), H_lp (3, P, n), g_l (3,), else None. The offsets'
    derivatives are the pinhole's (distortion changes them by a few per cent; the step is then only
    approximately Gauss-Newton, which Levenberg-Marquardt tolerates).
    """
    K, _ = _intrinsics(problem, state)
    R, rotated, points = _camera_points(problem, state)
    others = np.arange(len(points)) != problem.reference
    J_camera, J_point = _pixel_jacobians(problem, state, K, R, rotated, points, others)
    weighted_camera = J_camera * weights[others][..., None, None]
    weighted_point = J_point * weights[..., None, None]
    # Explicit sums over the two pixel coordinates: numpy's einsum and batched small matmuls are far slower.
    n_frames = J_camera.shape[0]
    camera_rows = weighted_camera.reshape(n_frames, -1, 6).transpose(0, 2, 1)  # (F', 6, 2P)
    H_cc = camera_rows @ J_camera.reshape(n_frames, -1, 6)  # large per-frame products: BLAS
    g_c = (camera_rows @ residuals[others].reshape(n_frames, -1, 1))[..., 0]
    J_point_others = J_point[others]
    camera_columns = np.ascontiguousarray(weighted_camera.transpose(0, 2, 3, 1))  # (F', 2, 6, P)
    H_cp = camera_columns[:, 0, :, :, None] * J_point_others[:, None, :, 0]  # (F', 6, P, n), as the Schur step reads it
    H_cp += camera_columns[:, 1, :, :, None] * J_point_others[:, None, :, 1]
    H_pp = sum(weighted_point[:, :, k, :, None] * J_point[:, :, k, None, :] for k in range(2)).sum(axis=0)
    g_p = sum(weighted_point[:, :, k] * residuals[:, :, k, None] for k in range(2)).sum(axis=0)
    if not problem.calibrate_lens:
        return H_cc, H_cp, H_pp, g_c, g_p, None
    J_lens = _lens_jacobian(problem, state)  # (F, P, 2, 3)
    weighted_lens = J_lens * weights[..., None, None]
    H_ll = np.einsum("fpki,fpkj->ij", weighted_lens, J_lens) + np.diag(_LENS_PRIOR_WEIGHTS)
    H_lc = np.einsum("fpki,fpkj->fij", weighted_lens[others], J_camera)  # (F', 3, 6)
    H_lp = np.einsum("fpki,fpkj->ipj", weighted_lens, J_point)  # (3, P, n)
    g_l = np.einsum("fpki,fpk->i", weighted_lens, residuals) - _LENS_PRIOR_WEIGHTS * state.lens
    return H_cc, H_cp, H_pp, g_c, g_p, (H_ll, H_lc, H_lp, g_l)


def _pixel_jacobians(problem: _Problem, state: _State, K: np.ndarray, R: np.ndarray, rotated: np.ndarray,
                     points: np.ndarray, others: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d predicted pixel / d camera of the non-reference frames (F', P, 2, 6: rotation, translation) and
    / d point parameters of every frame (F, P, 2, n), in closed form.

    Projection: d pixel / d point has the rows (a, 0, c) and (0, b, d), a = fx / z, c = -fx x / z**2 (b, d alike
    in y). The point R_i x_j + w_j t_i moves with a left rotation increment as -[v]_x (v = R_i x_j; x_j for the
    first-order model), with the translation as w_j, with w_j as t_i and with the reference offset as R_i's first
    two columns over fx, fy.
    """
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    a, b = K[0, 0] / z, K[1, 1] / z
    c, d = -a * x / z, -b * y / z
    axis = rotated[others] if problem.rotation_model == "exact" else _rays(problem, state)[None]
    v1, v2, v3 = axis[..., 0], axis[..., 1], axis[..., 2]
    a_o, b_o, c_o, d_o = a[others], b[others], c[others], d[others]
    w = state.inverse_depths[None, :]
    J_camera = np.zeros((len(a_o), points.shape[1], 2, 6))
    J_camera[..., 0, 0], J_camera[..., 0, 1], J_camera[..., 0, 2] = c_o * v2, a_o * v3 - c_o * v1, -a_o * v2
    J_camera[..., 1, 0], J_camera[..., 1, 1], J_camera[..., 1, 2] = d_o * v2 - b_o * v3, -d_o * v1, b_o * v1
    J_camera[..., 0, 3], J_camera[..., 0, 5] = a_o * w, c_o * w
    J_camera[..., 1, 4], J_camera[..., 1, 5] = b_o * w, d_o * w
    t = state.translations[:, None, :]
    J_point = np.empty(points.shape[:2] + (2, problem.n_point_params))
    J_point[..., 0, 0] = a * t[..., 0] + c * t[..., 2]
    J_point[..., 1, 0] = b * t[..., 1] + d * t[..., 2]
    if problem.refine_reference:
        for column, focal in enumerate((K[0, 0], K[1, 1])):
            moved = R[:, None, :, column] / focal  # (F, 1, 3): d point / d offset along this axis
            J_point[..., 0, 1 + column] = a * moved[..., 0] + c * moved[..., 2]
            J_point[..., 1, 1 + column] = b * moved[..., 1] + d * moved[..., 2]
    return J_camera, J_point


def _damped_step(blocks, damping: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Solve the damped normal equations through the Schur complement.

    The lens parameters (when calibrated) join the cameras in the reduced system.

    Returns the camera step (F', 6), the point step (P, n) and the lens step (3,) (zeros when not calibrated).
    """
    H_cc, H_cp, H_pp, g_c, g_p, lens_blocks = blocks
    n_frames, n_points, n_params = H_cc.shape[0], H_pp.shape[0], H_pp.shape[1]
    n_cameras = 6 * n_frames
    camera_diag = np.einsum("fii->fi", H_cc)
    camera_floor = 1e-9 + 1e-6 * camera_diag.mean()
    H_cc_damped = H_cc + damping * (camera_diag + camera_floor)[..., None] * np.eye(6)
    # With zero translations the inverse depths have no gradient at all: the floor keeps the block invertible.
    point_diag = np.einsum("pii->pi", H_pp)
    point_floor = 1e-9 + 1e-6 * point_diag.mean(axis=0)
    H_pp_damped = H_pp + damping * (point_diag + point_floor)[..., None] * np.eye(n_params)
    H_pp_inverse = np.linalg.inv(H_pp_damped)  # (P, n, n)

    H_cp_flat = H_cp.reshape(n_cameras, n_points, n_params)
    gradient = g_c.ravel()
    if lens_blocks is not None:
        H_ll, H_lc, H_lp, g_l = lens_blocks
        H_cp_flat = np.concatenate([H_cp_flat, H_lp])
        gradient = np.concatenate([gradient, g_l])
    # H_cp H_pp^-1, one small product per point (batched over the points, then back to cameras x point parameters)
    scaled = np.ascontiguousarray(np.matmul(H_cp_flat.transpose(1, 0, 2), H_pp_inverse).transpose(1, 0, 2))
    scaled = scaled.reshape(len(H_cp_flat), -1)
    schur = -scaled @ H_cp_flat.reshape(len(H_cp_flat), -1).T
    frames = np.arange(n_frames)
    schur[:n_cameras, :n_cameras].reshape(n_frames, 6, n_frames, 6)[frames, :, frames, :] += H_cc_damped
    if lens_blocks is not None:
        lens_diag = np.diag(H_ll)
        schur[n_cameras:, n_cameras:] += H_ll + damping * np.diag(lens_diag + 1e-9 + 1e-6 * lens_diag.mean())
        coupling = H_lc.transpose(1, 0, 2).reshape(_LENS_PARAMS, n_cameras)  # (3, F' * 6)
        schur[n_cameras:, :n_cameras] += coupling
        schur[:n_cameras, n_cameras:] += coupling.T
    rhs = gradient - scaled @ g_p.ravel()
    step = np.linalg.solve(schur, rhs)
    point_rhs = g_p - np.tensordot(step, H_cp_flat, axes=1)
    point_step = sum(H_pp_inverse[:, :, j] * point_rhs[:, j, None] for j in range(n_params))
    lens_step = step[n_cameras:] if lens_blocks is not None else np.zeros(_LENS_PARAMS)
    return step[:n_cameras].reshape(n_frames, 6), point_step, lens_step


def _apply_step(problem: _Problem, state: _State, camera_step: np.ndarray, point_step: np.ndarray,
                lens_step: np.ndarray) -> _State:
    others = np.arange(len(state.rotation_vectors)) != problem.reference
    rotation_vectors = state.rotation_vectors.copy()
    if problem.rotation_model == "exact":
        rotation_vectors[others] = so3_log(so3_exp(camera_step[:, :3]) @ so3_exp(state.rotation_vectors[others]))
    else:
        rotation_vectors[others] += camera_step[:, :3]
    translations = state.translations.copy()
    translations[others] += camera_step[:, 3:]
    offsets = state.reference_offsets + point_step[:, 1:] if problem.refine_reference else state.reference_offsets
    return _State(rotation_vectors, translations, state.inverse_depths + point_step[:, 0], offsets,
                  state.lens + lens_step)


def _fix_scale(state: _State, alive: np.ndarray) -> _State:
    """Re-impose median inverse depth 1 over the live points (same residuals).

    A negative median flips the signs of w and t together, which leaves the
    residuals unchanged too: the mirrored solution puts the points behind the camera.
    """
    scale = np.median(state.inverse_depths[alive])
    if not np.isfinite(scale) or abs(scale) < 1e-12:
        return state
    return _State(state.rotation_vectors, state.translations * scale, state.inverse_depths / scale,
                  state.reference_offsets, state.lens)


def _levenberg_marquardt(problem: _Problem, state: _State, mask: np.ndarray,
                         max_iterations: int = _MAX_ITERATIONS) -> _State:
    """Minimise the Huber reprojection cost over the observations in ``mask`` (F, P)."""
    alive = mask.any(axis=0)
    residuals = _residuals(problem, state)
    cost = _robust_cost(residuals, mask, _HUBER_PX) + _prior_cost(problem, state)
    damping = 1e-4
    for _ in range(max_iterations):
        _, weights = _huber(np.linalg.norm(residuals, axis=-1), _HUBER_PX)
        blocks = _normal_equations(problem, state, residuals, weights * mask)
        while damping < 1e12:
            try:
                steps = _damped_step(blocks, damping)
            except np.linalg.LinAlgError:
                damping *= 10.0
                continue
            candidate = _fix_scale(_apply_step(problem, state, *steps), alive)
            candidate_residuals = _residuals(problem, candidate)
            candidate_cost = _robust_cost(candidate_residuals, mask, _HUBER_PX) + _prior_cost(problem, candidate)
            if np.isfinite(candidate_cost) and candidate_cost < cost:
                break
            damping *= 10.0
        else:
            return state  # no step lowers the cost: converged (or stuck)
        improvement = (cost - candidate_cost) / max(cost, 1e-300)
        state, residuals, cost = candidate, candidate_residuals, candidate_cost
        damping = max(damping / 10.0, 1e-12)
        if improvement < _RELATIVE_TOLERANCE or cost < _EXACT_FIT_COST * mask.sum():
            break
    return state


def _initial_states(problem: _Problem, n_points: int, config: BundleAdjustConfig) -> list[_State]:
    """The paper's start (no motion) and, with ``multistart``, six starts whose translations
    grow linearly over the burst along +-x, +-y, +-z; all with constant depth."""
    n_frames = problem.observed.shape[0]
    directions = [np.zeros(3)] + ([*np.eye(3), *-np.eye(3)] if config.multistart else [])
    ramp = np.abs(np.arange(n_frames) - problem.reference) / max(n_frames - 1, 1)  # 0 at the reference
    return [
        _State(
            rotation_vectors=np.zeros((n_frames, 3)),
            translations=_MULTISTART_TRANSLATION * ramp[:, None] * direction,
            inverse_depths=np.full(n_points, 1.0 / _INITIAL_DEPTH),
            reference_offsets=np.zeros((n_points, 2)),
        )
        for direction in directions
    ]


def _best_start(problem: _Problem, mask: np.ndarray, config: BundleAdjustConfig) -> _State:
    """The start for the full solve: the paper's, unless another start's brief solve on a subset of the
    tracks reaches a clearly lower cost (then that start's motion, with constant depth)."""
    n_points = problem.observed.shape[1]
    starts = _initial_states(problem, n_points, config)
    if len(starts) == 1:
        return starts[0]
    subset = np.linspace(0, n_points - 1, min(_MULTISTART_POINTS, n_points)).astype(int)
    sub_problem = _Problem(problem.K, problem.observed[:, subset], problem.reference, problem.rotation_model,
                           problem.refine_reference)
    sub_mask = mask[:, subset]
    solved = [_levenberg_marquardt(sub_problem, start, sub_mask, _MULTISTART_ITERATIONS)
              for start in _initial_states(sub_problem, len(subset), config)]
    costs = [_robust_cost(_residuals(sub_problem, state), sub_mask, _HUBER_PX) for state in solved]
    best = int(np.argmin(costs))
    if costs[best] > (1.0 - _MULTISTART_MARGIN) * costs[0]:
        return starts[0]  # no clearly better basin: the paper's start
    return _State(solved[best].rotation_vectors, solved[best].translations, starts[0].inverse_depths,
                  starts[0].reference_offsets)


def bundle_adjust(tracks: Tracks, K: np.ndarray, config: BundleAdjustConfig = BundleAdjustConfig()) -> Reconstruction:
    """Camera motion and inverse depths of the tracks from zero motion and constant depth.

    Args:
        tracks: the tracks; the reference row gives each track's ray.
        K: (3, 3) calibration matrix, pixels.
        config: solver settings.

    Returns:
        The reconstruction of the tracks that survive outlier rejection, in the
        gauge reference = identity, median sparse depth = 1.

    Raises:
        ReconstructionError: too few points survive, the solve does not fit the
            tracks, or the camera did not move enough to see depth (no parallax).
    """
    reconstruction, _, _ = _bundle_adjust(tracks, K, config, calibrate_lens=False)
    return reconstruction


def bundle_adjust_lens(tracks: Tracks, K: np.ndarray, config: BundleAdjustConfig = BundleAdjustConfig()
                       ) -> tuple[Reconstruction, np.ndarray, Distortion]:
    """bundle_adjust with the focal length and radial distortion (k1, k2) as unknowns too (Ha et al. 2016).

    The focal length starts at K's, the distortion at none. The tracks are those
    of the frames as taken; the reconstruction's reference pixels are in the
    pinhole image of the returned lens (geometry.distortion).

    Returns:
        The reconstruction, the calibrated K (3, 3) and the distortion (k1, k2).
    """
    return _bundle_adjust(tracks, K, config, calibrate_lens=True)


def _bundle_adjust(tracks: Tracks, K: np.ndarray, config: BundleAdjustConfig, calibrate_lens: bool
                   ) -> tuple[Reconstruction, np.ndarray, Distortion]:
    """bundle_adjust, optionally with the lens (bundle_adjust_lens); returns the lens too."""
    n_frames = tracks.xy.shape[0]
    ref = tracks.reference
    others = np.arange(n_frames) != ref
    problem = _Problem(
        K=np.asarray(K, np.float64),
        observed=np.nan_to_num(tracks.xy),
        reference=ref,
        rotation_model=config.rotation_model,
        refine_reference=config.refine_reference,
        calibrate_lens=calibrate_lens,
    )
    mask = tracks.visible.copy()
    mask[ref] = True
    state = _best_start(problem, mask, config)
    if calibrate_lens:  # the lens is freed once the motion explains the tracks as far as a pinhole can
        state = _levenberg_marquardt(replace(problem, calibrate_lens=False), state, mask)

    for round_index in range(config.outlier_rounds + 1):
        state = _levenberg_marquardt(problem, state, mask)
        error_px = np.linalg.norm(_residuals(problem, state), axis=-1)
        if round_index == config.outlier_rounds:
            break
        robust_sigma = 1.4826 * np.median(error_px[others][mask[others]]) / np.sqrt(2.0)  # per axis, from 2-D norms
        threshold = max(_MIN_OUTLIER_THRESHOLD_PX, _OUTLIER_SIGMAS * robust_sigma * np.sqrt(2.0))
        mask[others] &= error_px[others] < threshold
        mask &= (state.inverse_depths > 0)[None, :]  # points behind the reference camera
        mask &= (mask[others].sum(axis=0) >= _MIN_OBSERVATIONS)[None, :]
        if mask.any(axis=0).sum() < _MIN_POINTS:
            break

    keep = mask.any(axis=0) & (state.inverse_depths > 0)
    if keep.sum() < _MIN_POINTS:
        raise ReconstructionError(
            f"only {keep.sum()} tracks are consistent with one rigid camera motion (need {_MIN_POINTS}): "
            "the scene moves, or the tracks are unreliable"
        )
    mask = mask[:, keep]
    error_px = error_px[:, keep]
    reprojection_rms_px = float(np.sqrt(np.mean(error_px[others][mask[others]] ** 2)))
    if reprojection_rms_px > _MAX_REPROJECTION_RMS_PX:
        raise ReconstructionError(
            f"bundle adjustment did not fit the tracks (reprojection RMS {reprojection_rms_px:.2f} px): "
            "the burst may not be of a static scene"
        )

    # Final gauge: median depth (not inverse depth) exactly 1.
    inverse_depths = state.inverse_depths[keep]
    median_depth = np.median(1.0 / inverse_depths)
    inverse_depths = inverse_depths * median_depth
    translations = state.translations / median_depth
    K_solved, distortion = _intrinsics(problem, state) if calibrate_lens else (problem.K, NO_DISTORTION)
    reference_xy = _pinhole(problem, state, K_solved, tracks.xy[ref, keep] + state.reference_offsets[keep])

    rays = pixel_rays(K_solved, reference_xy)
    rotated = np.einsum("fij,pj->fpi", rotation_matrices(state.rotation_vectors, config.rotation_model), rays)
    moved = rotated + inverse_depths[None, :, None] * translations[:, None, :]
    parallax_px = np.linalg.norm(project(K_solved, moved) - project(K_solved, rotated), axis=-1)
    largest_parallax_px = float(np.max(np.median(parallax_px, axis=1)))
    reconstruction = Reconstruction(
        # first-order rotation vectors are reported as the rotations they approximate
        cam_from_world_R=rotation_matrices(state.rotation_vectors, "exact"),
        cam_from_world_t=translations,
        track_indices=np.flatnonzero(keep),
        reference_xy=reference_xy,
        inverse_depth=inverse_depths,
        inliers=mask,
        reprojection_rms_px=reprojection_rms_px,
        reference=ref,
    )
    if largest_parallax_px < _MIN_PARALLAX_PX:
        raise TooLittleParallaxError(
            f"the camera barely moved (largest parallax {largest_parallax_px:.2f} px, need {_MIN_PARALLAX_PX}): "
            "depth cannot be seen from this burst; hand-held motion is needed, a tripod or a pure rotation gives none",
            reconstruction)
    return reconstruction, K_solved, distortion
