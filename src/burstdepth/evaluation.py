"""Errors of a reconstruction against ground truth, after aligning the unknown scale.

Used by the demo, the tests and the benchmarks alike.
"""

from dataclasses import dataclass

import numpy as np

from .geometry.rotation import rotation_angle
from .types import CLIP_LEVEL, Reconstruction


@dataclass(frozen=True)
class MotionErrors:
    """Per-frame and per-point errors; reference frame excluded.

    Attributes:
        rotation_deg: (F - 1,) angle of R_true^T R_estimated, degrees.
        translation_direction_deg: (F - 1,) angle between true and estimated t, degrees.
        inverse_depth_relative: (P,) |s w - w_true| / w_true, s the median ratio w_true / w.
    """

    rotation_deg: np.ndarray
    translation_direction_deg: np.ndarray
    inverse_depth_relative: np.ndarray

    def summary(self) -> dict[str, float]:
        """Medians of the three errors (degrees, degrees, percent)."""
        return {
            "rotation_median_deg": float(np.median(self.rotation_deg)),
            "translation_direction_median_deg": float(np.median(self.translation_direction_deg)),
            "inverse_depth_median_rel_pct": float(100.0 * np.median(self.inverse_depth_relative)),
        }


def pose_errors(reconstruction: Reconstruction, true_R: np.ndarray, true_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation-direction errors of the non-reference frames, degrees, (F - 1,) each.

    Args:
        reconstruction: the estimate (world = its reference camera).
        true_R: (F, 3, 3) true cam_from_world rotations, with world = the same reference camera.
        true_t: (F, 3) true cam_from_world translations (any scale).
    """
    others = np.arange(true_R.shape[0]) != reconstruction.reference
    R_error = np.einsum("fji,fjk->fik", true_R[others], reconstruction.cam_from_world_R[others])
    t_true, t_estimated = true_t[others], reconstruction.cam_from_world_t[others]
    cosine = np.sum(t_true * t_estimated, axis=1) / (
        np.linalg.norm(t_true, axis=1) * np.linalg.norm(t_estimated, axis=1)
    )
    return np.degrees(rotation_angle(R_error)), np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def motion_errors(
    reconstruction: Reconstruction,
    true_R: np.ndarray,
    true_t: np.ndarray,
    true_inverse_depth: np.ndarray,
) -> MotionErrors:
    """Compare a reconstruction with the truth.

    Args:
        reconstruction: the estimate (world = its reference camera).
        true_R: (F, 3, 3) true cam_from_world rotations, with world = the same reference camera.
        true_t: (F, 3) true cam_from_world translations.
        true_inverse_depth: (P,) true inverse depths of the reconstruction's points.
    """
    rotation_deg, translation_direction_deg = pose_errors(reconstruction, true_R, true_t)
    scale = np.median(true_inverse_depth / reconstruction.inverse_depth)
    return MotionErrors(
        rotation_deg=rotation_deg,
        translation_direction_deg=translation_direction_deg,
        inverse_depth_relative=np.abs(scale * reconstruction.inverse_depth - true_inverse_depth) / true_inverse_depth,
    )


@dataclass(frozen=True)
class DepthErrors:
    """Dense depth errors after aligning the unknown scale (the paper's protocol).

    Attributes:
        bad_pixel_rate: share of pixels with |s z - z_true| > 10 % of the maximum true depth.
        rmse: root-mean-square of s z - z_true over the pixels with a known estimate, units of the true depth.
        scale: s, the median of z_true / z over the evaluated pixels.
        evaluated: share of the pixels evaluated (known estimate and valid truth).
    """

    bad_pixel_rate: float
    rmse: float
    scale: float
    evaluated: float


def _evaluated(true_depth: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """(H, W) bool, the pixels the depth metrics evaluate: positive truth, and ``valid`` where given."""
    evaluated = np.isfinite(true_depth) & (true_depth > 0)
    return evaluated if valid is None else evaluated & valid


def _scaled_errors(depth: np.ndarray, true_depth: np.ndarray,
                   evaluated: np.ndarray) -> tuple[np.ndarray, float, np.ndarray] | None:
    """(s z - z_true (H, W), inf where the estimate is unknown; s; the bad pixels (H, W) bool: evaluated, and
    unknown or off by more than 10 % of the maximum true depth), or None where no evaluated pixel has an
    estimate (see depth_errors)."""
    known = evaluated & np.isfinite(depth) & (depth > 0)
    if not known.any():
        return None
    scale = float(np.median(true_depth[known] / depth[known]))
    error = np.where(known, scale * depth - true_depth, np.inf)
    threshold = 0.1 * float(true_depth[evaluated].max())
    return error, scale, evaluated & ~(np.abs(error) <= threshold)


def depth_errors(depth: np.ndarray, true_depth: np.ndarray, valid: np.ndarray | None = None) -> DepthErrors:
    """Bad-pixel rate and RMSE of a depth map (H, W) against the truth (H, W), after median scale alignment.

    Pixels where ``depth`` is 0 (unknown) count as bad; pixels where the truth
    is not positive, or ``valid`` (H, W) bool is False, are not evaluated.

    >>> truth = np.full((4, 4), 2.0); truth[0] = 4.0
    >>> errors = depth_errors(truth / 3.0, truth)
    >>> round(errors.scale, 6), errors.bad_pixel_rate, errors.rmse
    (3.0, 0.0, 0.0)
    """
    evaluated = _evaluated(true_depth, valid)
    scaled = _scaled_errors(depth, true_depth, evaluated)
    if scaled is None:
        return DepthErrors(1.0, float("inf"), float("nan"), float(evaluated.mean()))
    error, scale, bad = scaled
    error = error[evaluated]
    finite = np.isfinite(error)
    return DepthErrors(
        bad_pixel_rate=float(np.mean(bad[evaluated])),
        rmse=float(np.sqrt(np.mean(error[finite] ** 2))),
        scale=scale,
        evaluated=float(evaluated.mean()),
    )


def bad_pixel_mask(depth: np.ndarray, true_depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool, the pixels that :func:`depth_errors` counts as bad (never those it does not evaluate).

    >>> truth = np.full((2, 2), 2.0); depth = truth.copy(); depth[0, 0] = 0.0
    >>> bad_pixel_mask(depth, truth).tolist()
    [[True, False], [False, False]]
    """
    evaluated = _evaluated(true_depth, valid)
    scaled = _scaled_errors(depth, true_depth, evaluated)
    return evaluated if scaled is None else scaled[2]


def psnr_db(image: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None,
            clip_level: float = CLIP_LEVEL) -> float:
    """PSNR (dB, peak 1) of an image (H, W, 3) against the truth, over ``mask`` (H, W) and unclipped truth pixels.

    >>> truth = np.full((4, 4, 3), 0.5)
    >>> round(psnr_db(truth + 0.01, truth), 6)
    40.0
    """
    usable = np.all((truth > clip_level) & (truth < 1.0 - clip_level), axis=-1)
    if mask is not None:
        usable &= mask
    error = np.mean((image[usable].astype(np.float64) - truth[usable]) ** 2)
    return float(10.0 * np.log10(1.0 / max(error, 1e-20)))
