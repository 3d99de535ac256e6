"""Photometric refinement of the cameras: each frame's pose and exposure fitted to the reference's pixels.

Beyond the paper. The bundle adjustment fits the cameras to a few hundred KLT tracks; here every textured,
confidently placed reference pixel is evidence too. With the reference's inverse depth w fixed, each frame i is an
independent robust least-squares problem over its rotation R_i, translation t_i and an affine exposure correction
(gain a_i, offset b_i) of the working frames' encoded grey (depth.photometric.Frames). Its residuals: at every other
evidence pixel p (every other row and column), in units of the frame's noise,

    r_i(p) = a_i I_i(pi(K (R_i K^-1 p~ + w_p t_i))) + b_i - I_ref(p)

and the reprojection errors of the frame's inlier tracks with their points' inverse depths fixed, in units of the
tracks' noise (what the bundle adjustment knew of the frame stays in the fit). Both Huber-weighted, the pixels' mean
weighed as a CameraRefineConfig.dense_weight of every working pixel; solved by Levenberg-Marquardt with the
updates ``R <- exp([dtheta]x) R``, ``t <- exp([dtheta]x) t + dt``. The depth fixes the gauge (the reference is the
identity, the scale is w's). The exposure correction only keeps exposure errors out of the poses; it is not
applied to the frames. A frame whose robust cost does not fall keeps its cameras.
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..geometry.rotation import so3_exp
from ..types import Reconstruction
from .photometric import HUBER, Frames

_MIN_PIXELS = 200  # fewer usable evidence pixels in a frame: its cameras are kept
_MIN_TRACK_SIGMA_PX = 0.05  # floor of the tracks' noise, full-resolution px
_EVIDENCE_STRIDE = 2  # px between the evidence pixels, at the working scale
_THREADS = 2  # frames fitted at once
_ROW = 4096  # positions per row of a remap map
_GRADIENT_NOISE = 1.0  # reference gradients below this many of the reference's noise levels carry no evidence


@dataclass(frozen=True)
class CameraRefineConfig:
    iterations: int = 8  # Levenberg-Marquardt steps per frame
    min_confidence: float = 0.5  # the depth's confidence at an evidence pixel at least this (docs/findings.md)
    damping: float = 1e-3  # initial Levenberg-Marquardt damping, relative to the normal matrix's diagonal
    dense_weight: float = 0.3  # a working-scale pixel's robust cost against a track's (docs/findings.md)

    def __post_init__(self):
        if (self.iterations < 1 or not 0.0 <= self.min_confidence < 1.0 or self.damping <= 0
                or self.dense_weight <= 0):
            raise ValueError("the camera refinement needs at least 1 iteration, a confidence threshold in [0, 1), "
                             f"a positive damping and dense weight, got {self.iterations}, {self.min_confidence}, "
                             f"{self.damping}, {self.dense_weight}")


@dataclass(frozen=True)
class RefinedCameras:
    """The refinement's result.

    Attributes:
        reconstruction: the input reconstruction with the refined rotations and translations.
        cost_before, cost_after: (F,) each frame's robust cost, its pixels' and its tracks' (0 for the reference
            and for frames that kept their cameras).
        refined: (F,) bool, the frames whose cameras changed.
    """

    reconstruction: Reconstruction
    cost_before: np.ndarray
    cost_after: np.ndarray
    refined: np.ndarray


def _gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference x and y derivatives of an (h, w) float32 image, per pixel."""
    return (cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=1) * np.float32(0.5),
            cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=1) * np.float32(0.5))


def _sampled(image: np.ndarray, x: np.ndarray, y: np.ndarray, interpolation: int) -> np.ndarray:
    """An (h, w) image sampled at (N,) float32 positions (remap's maps must be under 32767 px a side, so they are
    laid out in rows of _ROW); outside the image: 0 (INTER_NEAREST) or the border's value."""
    count = len(x)
    rows = -(-count // _ROW)
    maps = [np.full(rows * _ROW, -1.0, np.float32) for _ in (x, y)]
    maps[0][:count], maps[1][:count] = x, y
    border = cv2.BORDER_CONSTANT if interpolation == cv2.INTER_NEAREST else cv2.BORDER_REPLICATE
    sampled = cv2.remap(image, maps[0].reshape(rows, _ROW), maps[1].reshape(rows, _ROW), interpolation,
                        borderMode=border, borderValue=0)
    return sampled.ravel()[:count]


def _huber_cost_and_weight(scaled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Huber cost and IRLS weight of residuals in noise units."""
    magnitude = np.abs(scaled)
    inner = np.minimum(magnitude, HUBER)
    cost = 0.5 * inner**2 + HUBER * (magnitude - inner)
    return cost, HUBER / np.maximum(magnitude, HUBER)


@dataclass(frozen=True)
class TrackObservations:
    """The bundle adjustment's evidence for one frame, at the working scale.

    Attributes:
        rays: (3, P) K^-1 (x, y, 1) of the points' reference positions.
        inverse_depth: (P,) the points' inverse depths.
        xy: (P, 2) where the frame observed them (its inlier tracks), px.
        sigma: the tracks' noise, px.
    """

    rays: np.ndarray
    inverse_depth: np.ndarray
    xy: np.ndarray
    sigma: float


def _projected(K: np.ndarray, R: np.ndarray, t: np.ndarray, rays: np.ndarray, w: np.ndarray):
    """Frame-camera points Q = R ray + w t (3, N) of reference rays (3, N) at inverse depths (N,), their depths
    (N,) kept positive, and their pixels (u, v), float32 each."""
    Q = R.astype(np.float32) @ rays + w[None] * t.astype(np.float32)[:, None]
    depth = np.maximum(Q[2], np.float32(1e-6))
    (fx, _, cx), (_, fy, cy), _ = K.astype(np.float32)
    return Q, depth, fx * Q[0] / depth + cx, fy * Q[1] / depth + cy


def _pose_jacobian(K: np.ndarray, Q: np.ndarray, depth: np.ndarray, w: np.ndarray, du: np.ndarray,
                   dv: np.ndarray) -> np.ndarray:
    """(N, 6) derivative in (dtheta, dt) of a residual whose derivatives in the pixel (u, v) are du, dv (N,)."""
    fx, fy = np.float32(K[0, 0]), np.float32(K[1, 1])
    gradient_q = np.stack([du * fx / depth, dv * fy / depth, -(du * fx * Q[0] + dv * fy * Q[1]) / depth**2])
    return np.concatenate([np.cross(Q.T, gradient_q.T), (w * gradient_q).T], axis=1)


class _Frame:
    """One frame's fit: its images at the working scale, the reference's evidence pixels, its tracks."""

    def __init__(self, frames: Frames, i: int, rays: np.ndarray, w: np.ndarray, evidence: np.ndarray,
                 tracks: TrackObservations, dense_weight: float):
        self.image = frames.encoded[i]
        self.gradient_x, self.gradient_y = _gradients(self.image)
        self.sample_mask = frames.sample_mask[i]
        self.K = frames.K
        self.rays, self.w = rays[:, evidence.ravel()], w[evidence]  # (3, N), (N,)
        self.target = frames.encoded[frames.reference][evidence]
        self.noise = np.float32(np.hypot(frames.noise[i], frames.noise[frames.reference]))
        self.tracks = tracks
        self.dense_weight = dense_weight

    def _track_residuals(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tracks' frame-camera points (3, P), depths (P,) and reprojection errors (P, 2) in noise units."""
        Q, depth, u, v = _projected(self.K, R, t, self.tracks.rays, self.tracks.inverse_depth)
        return Q, depth, (np.stack([u, v], axis=1) - self.tracks.xy) / np.float32(self.tracks.sigma)

    def evaluate(self, R: np.ndarray, t: np.ndarray, gain: float, offset: float):
        """The robust cost, dense_weight times the evidence pixels' plus the tracks', and the (8, 8) normal matrix
        and (8,) gradient of the IRLS step in (dtheta, dt, da, db); (inf, None, None) with too few pixels."""
        Q, depth, u, v = _projected(self.K, R, t, self.rays, self.w)
        usable = (_sampled(self.sample_mask, u, v, cv2.INTER_NEAREST) == 255) & (Q[2] > 1e-6)
        if usable.sum() < _MIN_PIXELS:
            return np.inf, None, None
        u, v = u[usable], v[usable]
        sampled = _sampled(self.image, u, v, cv2.INTER_LINEAR)
        residual = (np.float32(gain) * sampled + np.float32(offset) - self.target[usable]) / self.noise
        cost, weight = _huber_cost_and_weight(residual)
        tracks = self.tracks
        Qt, depth_t, track_residual = self._track_residuals(R, t)
        track_cost, track_weight = _huber_cost_and_weight(np.hypot(*track_residual.T))
        # the pixels' mean cost, weighed as if every evidence pixel were usable: a pose that pushes pixels out of
        # the frame sums fewer of them but does not fit better
        per_pixel = np.float32(self.dense_weight * len(self.w) / len(u))
        total = float(per_pixel * cost.sum()) + float(track_cost.sum())
        scale = np.float32(gain) / self.noise
        gx, gy = _sampled(self.gradient_x, u, v, cv2.INTER_LINEAR), _sampled(self.gradient_y, u, v, cv2.INTER_LINEAR)
        J = np.concatenate([_pose_jacobian(self.K, Q[:, usable], depth[usable], self.w[usable], scale * gx, scale * gy),
                            (sampled / self.noise)[:, None], np.full((len(u), 1), 1.0 / self.noise, np.float32)],
                           axis=1).astype(np.float64)
        weighted = J * (per_pixel * weight)[:, None]
        normal, gradient = weighted.T @ J, weighted.T @ residual
        one = np.ones(len(track_residual), np.float32) / np.float32(tracks.sigma)
        for axis, (du, dv) in enumerate(((one, 0 * one), (0 * one, one))):
            Jt = np.zeros((len(one), 8))
            Jt[:, :6] = _pose_jacobian(self.K, Qt, depth_t, tracks.inverse_depth, du, dv)
            weighted_t = Jt * track_weight[:, None]
            normal += weighted_t.T @ Jt
            gradient += weighted_t.T @ track_residual[:, axis]
        return total, normal, gradient


def _fit(frame: _Frame, R: np.ndarray, t: np.ndarray, config: CameraRefineConfig):
    """Levenberg-Marquardt on one frame from (R, t, gain 1, offset 0): (R, t, cost before, cost after)."""
    gain, offset = 1.0, 0.0
    before, normal, gradient = frame.evaluate(R, t, gain, offset)
    cost, damping = before, config.damping
    if not np.isfinite(before):
        return R, t, before, before
    for _ in range(config.iterations):
        damped = normal + damping * np.diag(np.diag(normal) + 1e-12)
        try:
            step = -np.linalg.solve(damped, gradient)
        except np.linalg.LinAlgError:
            break
        turn = so3_exp(step[:3])
        candidate = (turn @ R, turn @ t + step[3:6], gain + step[6], offset + step[7])
        new_cost, new_normal, new_gradient = frame.evaluate(*candidate)
        if new_cost < cost:
            (R, t, gain, offset), cost = candidate, new_cost
            normal, gradient, damping = new_normal, new_gradient, damping * 0.3
        else:
            damping *= 10.0
    return R, t, before, cost


def track_observations(reconstruction: Reconstruction, track_xy: np.ndarray, i: int, scale: float,
                       K: np.ndarray) -> TrackObservations:
    """Frame i's inlier observations of the reconstruction's points at a working ``scale`` of intrinsics K;
    ``track_xy``: (F, T, 2) the tracks' full-resolution pixels in the frames the depth sees (undistorted where
    the lens was calibrated)."""
    def working(xy: np.ndarray) -> np.ndarray:  # pixel-centre convention
        return (xy + 0.5) * scale - 0.5

    observed = track_xy[i, reconstruction.track_indices]
    kept = reconstruction.inliers[i] & np.all(np.isfinite(observed), axis=1) & (reconstruction.inverse_depth > 0)
    reference_xy = working(reconstruction.reference_xy[kept])
    rays = np.linalg.inv(K) @ np.vstack([reference_xy.T, np.ones(len(reference_xy))])
    sigma = max(reconstruction.reprojection_rms_px / np.sqrt(2.0), _MIN_TRACK_SIGMA_PX) * scale
    return TrackObservations(rays.astype(np.float32), reconstruction.inverse_depth[kept].astype(np.float32),
                             working(observed[kept]).astype(np.float32), sigma)


def refine_cameras(frames: Frames, reconstruction: Reconstruction, track_xy: np.ndarray, scale: float,
                   inverse_depth: np.ndarray, confidence: np.ndarray,
                   config: CameraRefineConfig = CameraRefineConfig()) -> RefinedCameras:
    """Fit each frame's pose and exposure to its tracks and the reference pixels at the (h, w) working-scale
    inverse depth.

    Args:
        frames: the working frames (depth.photometric.working_frames) of ``reconstruction``, with noise levels.
        reconstruction: the cameras to start from (the frames' own) and their points.
        track_xy: (F, T, 2) the tracks' pixels at full resolution (see :func:`track_observations`).
        scale: the working frames' size over the full resolution's.
        inverse_depth, confidence: (h, w) float32 at the working scale; evidence pixels are those confident at
            least ``config.min_confidence``, usable in the reference and textured there.
    """
    height, width = inverse_depth.shape
    reference = frames.reference
    gradient_x, gradient_y = _gradients(frames.encoded[reference])
    textured = np.hypot(gradient_x, gradient_y) > _GRADIENT_NOISE * frames.noise[reference]
    evidence = (confidence >= config.min_confidence) & (frames.usable[reference] > 0) & textured
    x, y = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = (np.linalg.inv(frames.K) @ np.stack([x.ravel(), y.ravel(), np.ones(x.size)])).astype(np.float32)
    w = inverse_depth.astype(np.float32)
    n_frames = len(frames.encoded)
    rotations, translations = reconstruction.cam_from_world_R.copy(), reconstruction.cam_from_world_t.copy()
    cost_before, cost_after, refined = np.zeros(n_frames), np.zeros(n_frames), np.zeros(n_frames, bool)
    evidence[1::_EVIDENCE_STRIDE] = False  # every other row and column: neighbours say much the same
    evidence[:, 1::_EVIDENCE_STRIDE] = False
    dense_weight = config.dense_weight * _EVIDENCE_STRIDE**2

    def fitted(i: int):
        tracks = track_observations(reconstruction, track_xy, i, scale, frames.K)
        frame = _Frame(frames, i, rays, w, evidence, tracks, dense_weight)
        return _fit(frame, rotations[i], translations[i], config)

    others = [i for i in range(n_frames) if i != reference]
    if evidence.sum() >= _MIN_PIXELS:
        with ThreadPoolExecutor(max_workers=_THREADS) as pool:  # NumPy and OpenCV release the GIL
            fits = list(pool.map(fitted, others))
        for i, (R, t, before, after) in zip(others, fits):
            if np.isfinite(before) and after < before:
                rotations[i], translations[i] = R, t
                cost_before[i], cost_after[i], refined[i] = before, after, True
    cameras = replace(reconstruction, cam_from_world_R=rotations, cam_from_world_t=translations)
    return RefinedCameras(cameras, cost_before, cost_after, refined)
