"""Small-motion bundle adjustment (paper Eq. 1, with the exact rotation model).

Unknowns: per non-reference frame a rotation vector ``r_i`` and a translation
``t_i`` (cam_from_world), per track one inverse depth ``w_j`` in the reference
frame. Track j's reference pixel defines its ray ``x_j = K^-1 [u_j, 1]`` and
its world point ``X_j = x_j / w_j``, so in frame i it projects to

    u_ij = pi(K (R_i x_j + w_j t_i))        (scale-free: multiplied through by w_j)

Levenberg-Marquardt minimises the robust (Huber) reprojection error. The point
block of the normal equations is diagonal, so each step solves the small dense
Schur complement over the camera parameters (6 per frame) and back-substitutes
the inverse depths. Rounds of outlier rejection follow the robust solve.

Initialisation as the paper: rotations and translations zero, one constant
depth for every point. Gauge: the reference camera is the identity (not a
variable) and the median sparse depth is 1 (re-imposed after every step; the
residuals do not change under ``w -> w s, t -> t / s``).
"""

from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import ReconstructionError
from ..geometry.camera import pixel_rays
from ..geometry.rotation import first_order_rotation, skew, so3_exp, so3_log
from ..types import Reconstruction, Tracks


@dataclass(frozen=True)
class BundleAdjustConfig:
    rotation_model: Literal["exact", "first_order"] = "exact"  # exp map, or the paper's I + [r]x
    initial_depth: float = 1.0  # the constant depth every point starts at (gauge units)
    max_iterations: int = 60  # Levenberg-Marquardt iterations per round
    relative_tolerance: float = 1e-9  # stop when an accepted step lowers the cost less than this
    huber_px: float = 1.0  # the robust loss is quadratic below, linear above this error
    outlier_rounds: int = 2  # reject outliers and re-solve this many times
    outlier_sigmas: float = 3.0  # reject errors above this many robust standard deviations ...
    min_outlier_threshold_px: float = 0.5  # ... but never below this error
    min_observations: int = 3  # tracks with fewer inlier observations (reference excluded) are dropped
    min_points: int = 30  # fewer points left: the reconstruction is degenerate
    min_parallax_px: float = 0.3  # the largest per-frame median parallax must exceed this
    max_reprojection_rms_px: float = 2.0  # worse after the solve: it failed


_EXACT_FIT_COST = 1e-24  # per observation (px^2): an exact fit, as on noise-free tracks


@dataclass
class _Problem:
    """The fixed data of one solve; F' = F - 1 non-reference frames."""

    K: np.ndarray  # (3, 3)
    rays: np.ndarray  # (P, 3) reference rays x_j, z = 1
    observed: np.ndarray  # (F', P, 2) pixels, 0 where not observed
    rotation_model: str


@dataclass(frozen=True)
class _State:
    rotation_vectors: np.ndarray  # (F', 3) radians
    translations: np.ndarray  # (F', 3)
    inverse_depths: np.ndarray  # (P,)


def rotation_matrices(rotation_vectors: np.ndarray, model: str) -> np.ndarray:
    """(F, 3, 3) matrices of (F, 3) rotation vectors under the chosen model."""
    if model == "exact":
        return so3_exp(rotation_vectors)
    if model == "first_order":
        return first_order_rotation(rotation_vectors)
    raise ValueError(f"unknown rotation model {model!r}: use 'exact' or 'first_order'")


def _camera_points(problem: _Problem, state: _State) -> tuple[np.ndarray, np.ndarray]:
    """Rotated rays R_i x_j (F', P, 3) and camera-frame points R_i x_j + w_j t_i (F', P, 3)."""
    R = rotation_matrices(state.rotation_vectors, problem.rotation_model)
    rotated = np.einsum("fij,pj->fpi", R, problem.rays)
    points = rotated + state.inverse_depths[None, :, None] * state.translations[:, None, :]
    return rotated, points


def _project(K: np.ndarray, points: np.ndarray) -> np.ndarray:
    return np.stack(
        [K[0, 0] * points[..., 0] / points[..., 2] + K[0, 2], K[1, 1] * points[..., 1] / points[..., 2] + K[1, 2]],
        axis=-1,
    )


def _residuals(problem: _Problem, state: _State) -> np.ndarray:
    """Observed minus predicted pixels, (F', P, 2)."""
    _, points = _camera_points(problem, state)
    return problem.observed - _project(problem.K, points)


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
    """Blocks of J^T W J and J^T W e. Returns H_cc (F', 6, 6), H_cp (F', 6, P), H_pp (P,), g_c (F', 6), g_p (P,)."""
    K = problem.K
    rotated, points = _camera_points(problem, state)
    z = points[..., 2]
    d_pixel_d_point = np.zeros(points.shape[:2] + (2, 3))  # (F', P, 2, 3)
    d_pixel_d_point[..., 0, 0] = K[0, 0] / z
    d_pixel_d_point[..., 0, 2] = -K[0, 0] * points[..., 0] / z**2
    d_pixel_d_point[..., 1, 1] = K[1, 1] / z
    d_pixel_d_point[..., 1, 2] = -K[1, 1] * points[..., 1] / z**2

    if problem.rotation_model == "exact":
        # left perturbation: exp(delta) R x  ->  d/d delta = -[R x]_x
        d_point_d_rotation = -skew(rotated)  # (F', P, 3, 3)
    else:
        # first order: (I + [r + delta]_x) x  ->  d/d delta = -[x]_x
        d_point_d_rotation = np.broadcast_to(-skew(problem.rays)[None], rotated.shape + (3,))
    w = state.inverse_depths[None, :, None, None]
    d_point_d_camera = np.concatenate(
        [d_point_d_rotation, np.broadcast_to(w * np.eye(3), d_point_d_rotation.shape)], axis=-1
    )  # (F', P, 3, 6)
    J_camera = d_pixel_d_point @ d_point_d_camera  # (F', P, 2, 6)
    J_point = np.einsum("fpkj,fj->fpk", d_pixel_d_point, state.translations)  # (F', P, 2)

    weighted_camera = J_camera * weights[..., None, None]
    weighted_point = J_point * weights[..., None]
    n_frames = J_camera.shape[0]
    H_cc = np.matmul(
        weighted_camera.reshape(n_frames, -1, 6).transpose(0, 2, 1), J_camera.reshape(n_frames, -1, 6)
    )  # batched matmul over frames: far faster than einsum
    H_cp = np.einsum("fpki,fpk->fip", weighted_camera, J_point)
    H_pp = np.einsum("fpk,fpk->p", weighted_point, J_point)
    g_c = np.einsum("fpki,fpk->fi", weighted_camera, residuals)
    g_p = np.einsum("fpk,fpk->p", weighted_point, residuals)
    return H_cc, H_cp, H_pp, g_c, g_p


def _damped_step(blocks, damping: float) -> tuple[np.ndarray, np.ndarray]:
    """Solve the damped normal equations through the Schur complement.

    Returns the camera step (F', 6) and the inverse-depth step (P,).
    """
    H_cc, H_cp, H_pp, g_c, g_p = blocks
    n_frames = H_cc.shape[0]
    camera_diag = np.einsum("fii->fi", H_cc)
    camera_floor = 1e-9 + 1e-6 * camera_diag.mean()
    H_cc_damped = H_cc + damping * (camera_diag + camera_floor)[..., None] * np.eye(6)
    # With zero translations the inverse depths have no gradient at all: the floor keeps the block invertible.
    H_pp_damped = H_pp + damping * (H_pp + 1e-9 + 1e-6 * H_pp.mean())

    H_cp_flat = H_cp.reshape(6 * n_frames, -1)
    schur = -(H_cp_flat / H_pp_damped) @ H_cp_flat.T
    for f in range(n_frames):
        schur[6 * f : 6 * f + 6, 6 * f : 6 * f + 6] += H_cc_damped[f]
    rhs = g_c.ravel() - H_cp_flat @ (g_p / H_pp_damped)
    camera_step = np.linalg.solve(schur, rhs)
    point_step = (g_p - H_cp_flat.T @ camera_step) / H_pp_damped
    return camera_step.reshape(n_frames, 6), point_step


def _apply_step(state: _State, camera_step: np.ndarray, point_step: np.ndarray, model: str) -> _State:
    rotation_step, translation_step = camera_step[:, :3], camera_step[:, 3:]
    if model == "exact":
        rotation_vectors = so3_log(so3_exp(rotation_step) @ so3_exp(state.rotation_vectors))
    else:
        rotation_vectors = state.rotation_vectors + rotation_step
    return _State(rotation_vectors, state.translations + translation_step, state.inverse_depths + point_step)


def _fix_scale(state: _State, alive: np.ndarray) -> _State:
    """Re-impose median inverse depth 1 over the live points (same residuals)."""
    scale = np.median(state.inverse_depths[alive])
    if not np.isfinite(scale) or scale <= 0:
        return state
    return _State(state.rotation_vectors, state.translations * scale, state.inverse_depths / scale)


def _levenberg_marquardt(problem: _Problem, state: _State, mask: np.ndarray, config: BundleAdjustConfig) -> _State:
    """Minimise the Huber reprojection cost over the observations in ``mask`` (F', P)."""
    alive = mask.any(axis=0)
    residuals = _residuals(problem, state)
    cost = _robust_cost(residuals, mask, config.huber_px)
    damping = 1e-4
    for _ in range(config.max_iterations):
        _, weights = _huber(np.linalg.norm(residuals, axis=-1), config.huber_px)
        blocks = _normal_equations(problem, state, residuals, weights * mask)
        while damping < 1e12:
            try:
                camera_step, point_step = _damped_step(blocks, damping)
            except np.linalg.LinAlgError:
                damping *= 10.0
                continue
            candidate = _fix_scale(_apply_step(state, camera_step, point_step, problem.rotation_model), alive)
            candidate_residuals = _residuals(problem, candidate)
            candidate_cost = _robust_cost(candidate_residuals, mask, config.huber_px)
            if np.isfinite(candidate_cost) and candidate_cost < cost:
                break
            damping *= 10.0
        else:
            return state  # no step lowers the cost: converged (or stuck)
        improvement = (cost - candidate_cost) / max(cost, 1e-300)
        state, residuals, cost = candidate, candidate_residuals, candidate_cost
        damping = max(damping / 10.0, 1e-12)
        if improvement < config.relative_tolerance or cost < _EXACT_FIT_COST * mask.sum():
            break
    return state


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
    n_frames = tracks.xy.shape[0]
    ref = tracks.reference
    others = np.array([f for f in range(n_frames) if f != ref])
    problem = _Problem(
        K=np.asarray(K, np.float64),
        rays=pixel_rays(K, tracks.xy[ref]),
        observed=np.nan_to_num(tracks.xy[others]),
        rotation_model=config.rotation_model,
    )
    mask = tracks.visible[others].copy()
    state = _State(
        rotation_vectors=np.zeros((len(others), 3)),
        translations=np.zeros((len(others), 3)),
        inverse_depths=np.full(tracks.n_points, 1.0 / config.initial_depth),
    )

    for round_index in range(config.outlier_rounds + 1):
        state = _levenberg_marquardt(problem, state, mask, config)
        error_px = np.linalg.norm(_residuals(problem, state), axis=-1)
        if round_index == config.outlier_rounds:
            break
        robust_sigma = 1.4826 * np.median(error_px[mask]) / np.sqrt(2.0)  # per-axis sigma from the 2-D norm
        threshold = max(config.min_outlier_threshold_px, config.outlier_sigmas * robust_sigma * np.sqrt(2.0))
        mask &= error_px < threshold
        mask &= (state.inverse_depths > 0)[None, :]  # points behind the reference camera
        mask &= (mask.sum(axis=0) >= config.min_observations)[None, :]
        if mask.any(axis=0).sum() < config.min_points:
            break

    keep = mask.any(axis=0) & (state.inverse_depths > 0)
    if keep.sum() < config.min_points:
        raise ReconstructionError(
            f"only {keep.sum()} tracks are consistent with one rigid camera motion (need {config.min_points}): "
            "the scene moves, or the tracks are unreliable"
        )
    mask = mask[:, keep]
    error_px = error_px[:, keep]
    reprojection_rms_px = float(np.sqrt(np.mean(error_px[mask] ** 2)))
    if reprojection_rms_px > config.max_reprojection_rms_px:
        raise ReconstructionError(
            f"bundle adjustment did not fit the tracks (reprojection RMS {reprojection_rms_px:.2f} px): "
            "the burst may not be of a static scene"
        )

    # Final gauge: median depth (not inverse depth) exactly 1.
    inverse_depths = state.inverse_depths[keep]
    median_depth = np.median(1.0 / inverse_depths)
    inverse_depths = inverse_depths * median_depth
    translations = state.translations / median_depth

    R_others = rotation_matrices(state.rotation_vectors, "exact")  # first-order vectors reported as the rotation they approximate
    rotated = np.einsum("fij,pj->fpi", rotation_matrices(state.rotation_vectors, config.rotation_model), problem.rays[keep])
    moved = rotated + inverse_depths[None, :, None] * translations[:, None, :]
    parallax_px = np.linalg.norm(_project(problem.K, moved) - _project(problem.K, rotated), axis=-1)
    largest_parallax_px = float(np.max(np.median(parallax_px, axis=1)))
    if largest_parallax_px < config.min_parallax_px:
        raise ReconstructionError(
            f"the camera barely moved (largest parallax {largest_parallax_px:.2f} px, need {config.min_parallax_px}): "
            "depth cannot be seen from this burst; hand-held motion is needed, a tripod or a pure rotation gives none"
        )

    cam_from_world_R = np.tile(np.eye(3), (n_frames, 1, 1))
    cam_from_world_t = np.zeros((n_frames, 3))
    cam_from_world_R[others] = R_others
    cam_from_world_t[others] = translations
    inliers = np.ones((n_frames, int(keep.sum())), bool)
    inliers[others] = mask
    return Reconstruction(
        cam_from_world_R=cam_from_world_R,
        cam_from_world_t=cam_from_world_t,
        track_indices=np.flatnonzero(keep),
        reference_xy=tracks.xy[ref, keep],
        inverse_depth=inverse_depths,
        inliers=inliers,
        reprojection_rms_px=reprojection_rms_px,
        reference=ref,
    )
