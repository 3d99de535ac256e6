"""Rotations: the exact exponential map of SO(3) and the paper's first-order model.

Rotation vectors ``r`` are axis-angle, in radians: the axis is ``r / |r|``
and the angle ``|r|``. All functions broadcast over leading dimensions.
"""

import numpy as np

_SMALL_ANGLE = 1e-8  # radians; below it the series expansions are exact to float64


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices: ``skew(v) @ x == np.cross(v, x)``.

    Args:
        v: (..., 3) vectors.

    Returns:
        (..., 3, 3) skew-symmetric matrices.

    >>> bool(np.allclose(skew(np.array([1., 2, 3])) @ [4., 5, 6], np.cross([1, 2, 3], [4, 5, 6])))
    True
    """
    v = np.asarray(v, dtype=np.float64)
    zero = np.zeros(v.shape[:-1])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    rows = [
        np.stack([zero, -z, y], axis=-1),
        np.stack([z, zero, -x], axis=-1),
        np.stack([-y, x, zero], axis=-1),
    ]
    return np.stack(rows, axis=-2)


def so3_exp(r: np.ndarray) -> np.ndarray:
    """Rotation matrices from rotation vectors (Rodrigues' formula, exact).

    Args:
        r: (..., 3) rotation vectors, radians.

    Returns:
        (..., 3, 3) rotation matrices.

    >>> R = so3_exp(np.array([0.0, 0.0, np.pi / 2]))
    >>> bool(np.allclose(R @ [1.0, 0, 0], [0, 1.0, 0]))
    True
    """
    r = np.asarray(r, dtype=np.float64)
    theta = np.linalg.norm(r, axis=-1)[..., None, None]
    small = theta < _SMALL_ANGLE
    safe_theta = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe_theta) / safe_theta)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe_theta)) / safe_theta**2)
    k = skew(r)
    return np.eye(3) + a * k + b * (k @ k)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices (inverse of :func:`so3_exp` for angles < pi).

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 3) rotation vectors, radians.

    >>> r = np.array([0.1, -0.2, 0.3])
    >>> bool(np.allclose(so3_log(so3_exp(r)), r))
    True
    """
    R = np.asarray(R, dtype=np.float64)
    cos_theta = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos_theta)
    axis_sin = 0.5 * np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )  # = sin(theta) * axis
    small = theta < _SMALL_ANGLE
    scale = np.where(small, 1.0 + theta**2 / 6.0, theta / np.where(small, 1.0, np.sin(theta)))
    return axis_sin * scale[..., None]


def first_order_rotation(r: np.ndarray) -> np.ndarray:
    """The paper's first-order rotation model ``I + skew(r)`` (Eq. 1).

    Not orthonormal: its error grows as |r|^2 / 2. Kept for the ablation.

    Args:
        r: (..., 3) rotation vectors, radians.

    Returns:
        (..., 3, 3) matrices ``[[1, -rz, ry], [rz, 1, -rx], [-ry, rx, 1]]``.
    """
    return np.eye(3) + skew(r)


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices, radians, shape (...)."""
    return np.linalg.norm(so3_log(R), axis=-1)


def rotation_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z), w >= 0, of a (3, 3) rotation (Hamilton convention, as COLMAP's).

    >>> [round(q, 6) for q in rotation_to_quaternion(so3_exp(np.array([0.0, 0.0, np.pi / 2])))]
    [0.707107, 0.0, 0.0, 0.707107]
    """
    R = np.asarray(R, np.float64)
    trace = np.trace(R)
    candidates = (1.0 + trace, 1.0 + 2.0 * R[0, 0] - trace, 1.0 + 2.0 * R[1, 1] - trace, 1.0 + 2.0 * R[2, 2] - trace)
    largest = int(np.argmax(candidates))  # the component of largest magnitude: the division below is well posed
    s = 2.0 * np.sqrt(candidates[largest])
    if largest == 0:
        q = (s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s)
    elif largest == 1:
        q = ((R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s)
    elif largest == 2:
        q = ((R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s)
    else:
        q = ((R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4)
    q = np.array(q) / np.linalg.norm(q)
    return tuple(float(v) for v in (q if q[0] >= 0 else -q))
