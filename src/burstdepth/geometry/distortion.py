"""Radial lens distortion in the inverse form that Ha et al. 2016 use.

The normalised coordinates ``x_d = K^-1 p_d`` of a pixel of the frame as taken
(distorted) map to those of the pinhole image by

    x_u = x_d (1 + k1 r_d^2 + k2 r_d^4),   r_d = |x_d|,

closed-form in the direction the tracks need (observed pixels -> pinhole). The
other direction (where a pinhole pixel lies in the frame, to resample the
frames) solves ``r_u = r_d (1 + k1 r_d^2 + k2 r_d^4)`` for r_d by Newton's
method. The pinhole image keeps the frame's size and K.
"""

import cv2
import numpy as np

Distortion = tuple[float, float]  # (k1, k2)
NO_DISTORTION: Distortion = (0.0, 0.0)


def _normalised(K: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xy = np.asarray(xy, np.float64)
    return (xy[..., 0] - K[0, 2]) / K[0, 0], (xy[..., 1] - K[1, 2]) / K[1, 1]


def _pixels(K: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.stack([K[0, 0] * x + K[0, 2], K[1, 1] * y + K[1, 2]], axis=-1)


def undistort_pixels(K: np.ndarray, distortion: Distortion, xy: np.ndarray) -> np.ndarray:
    """Pinhole-image positions (..., 2) of pixel positions (..., 2) in the distorted frame (NaN stays NaN).

    >>> K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    >>> undistort_pixels(K, (0.1, 0.0), np.array([150.0, 40.0])).round(3).tolist()
    [160.0, 40.0]
    """
    k1, k2 = distortion
    x, y = _normalised(K, xy)
    r2 = x * x + y * y
    factor = 1.0 + k1 * r2 + k2 * r2 * r2
    return _pixels(K, x * factor, y * factor)


def distort_pixels(K: np.ndarray, distortion: Distortion, xy: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Distorted-frame positions (..., 2) of pinhole-image positions (..., 2); the inverse of undistort_pixels.

    NaN where the model folds over (no monotonic inverse: a strong barrel far from the centre).
    """
    k1, k2 = distortion
    x, y = _normalised(K, xy)
    radius_u = np.hypot(x, y)
    radius = radius_u.copy()
    for _ in range(iterations):
        r2 = radius * radius
        slope = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2
        radius = radius - (radius * (1.0 + k1 * r2 + k2 * r2 * r2) - radius_u) / np.where(slope > 0, slope, np.nan)
    r2 = radius * radius
    folded = ~(1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2 > 0) | ~(radius >= 0)
    ratio = np.divide(radius, radius_u, out=np.ones_like(radius), where=radius_u > 0)
    ratio[folded] = np.nan
    return _pixels(K, x * ratio, y * ratio)


def _resampled(images: np.ndarray, source: np.ndarray) -> np.ndarray:
    """Frames (F, H, W, C) sampled at ``source`` (H, W, 2) pixel positions (NaN: the border), of the frames'
    type: float32 in [0, 1], or uint8/uint16 codes."""
    source = np.nan_to_num(source, nan=-1.0).astype(np.float32)
    map_x, map_y = np.ascontiguousarray(source[..., 0]), np.ascontiguousarray(source[..., 1])
    resampled = np.empty_like(images)
    for i, image in enumerate(images):
        warped = cv2.remap(image, map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        resampled[i] = warped.reshape(image.shape)
    if resampled.dtype == np.float32:
        np.clip(resampled, 0.0, 1.0, out=resampled)  # bicubic overshoots (OpenCV saturates integer codes itself)
    return resampled


def _pixel_grid(height: int, width: int) -> np.ndarray:
    return np.stack(np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)), axis=-1)


def undistort_frames(images: np.ndarray, K: np.ndarray, distortion: Distortion) -> np.ndarray:
    """The pinhole images (F, H, W, C) of frames (F, H, W, C; float32 in [0, 1] or codes) taken with
    ``distortion`` (bicubic), of the frames' type.

    Pixels that come from outside the frame (or from where the model folds) take the nearest border value.
    """
    return _resampled(images, distort_pixels(K, distortion, _pixel_grid(*images.shape[1:3])))


def distort_frames(images: np.ndarray, K: np.ndarray, distortion: Distortion) -> np.ndarray:
    """The frames (F, H, W, C) float32 in [0, 1] that a lens with ``distortion`` takes of pinhole images
    (bicubic): the inverse of undistort_frames, to simulate a lens."""
    return _resampled(images, undistort_pixels(K, distortion, _pixel_grid(*images.shape[1:3])))
