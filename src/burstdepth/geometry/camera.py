"""Pinhole camera maths.

Convention: pixel ``(x, y)``, x right, y down, integer coordinates are pixel
centres; camera frame x right, y down, z forward.
"""

import numpy as np


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 calibration matrix; focal lengths and principal point in pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scaled_intrinsics(K: np.ndarray, scale: float | tuple[float, float]) -> np.ndarray:
    """(3, 3) intrinsics of the image resized by ``scale``, one factor or (x, y) factors.

    Pixel centres map as x' = scale (x + 0.5) - 0.5.

    >>> scaled_intrinsics(intrinsics_matrix(100.0, 100.0, 49.5, 39.5), 0.5)[0].tolist()
    [50.0, 0.0, 24.5]
    """
    sx, sy = np.broadcast_to(np.asarray(scale, np.float64), (2,))
    S = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return S @ K


def scaled_pixels(xy: np.ndarray, scale: float | tuple[float, float]) -> np.ndarray:
    """Pixel positions (..., 2) in the image resized by ``scale``, same convention as :func:`scaled_intrinsics`."""
    factors = np.broadcast_to(np.asarray(scale, np.float64), (2,))
    return factors * (np.asarray(xy, np.float64) + 0.5) - 0.5


def pixel_rays(K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Rays through pixels, normalised to z = 1.

    Args:
        K: (3, 3) calibration matrix.
        xy: (..., 2) pixel coordinates.

    Returns:
        (..., 3) float64 rays ``K^-1 [x, y, 1]``.

    >>> K = intrinsics_matrix(500, 500, 320, 240)
    >>> project(K, pixel_rays(K, np.array([[10.0, 20.0]])) * 3.0)
    array([[10., 20.]])
    """
    xy = np.asarray(xy, dtype=np.float64)
    x = (xy[..., 0] - K[0, 2]) / K[0, 0]
    y = (xy[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def project(K: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pixel coordinates of camera-frame points.

    Args:
        K: (3, 3) calibration matrix.
        X: (..., 3) points in the camera frame (any positive scale).

    Returns:
        (..., 2) float64 pixel coordinates.
    """
    X = np.asarray(X, dtype=np.float64)
    x = K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]
    y = K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]
    return np.stack([x, y], axis=-1)
