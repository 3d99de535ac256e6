"""One inverse-depth plane for the part of the image the tracks miss: a weakly textured wall, read as a whole.

Beyond the paper. Where no tracked point lies near (burstdepth.pipeline's untracked pixels, a large weakly textured
surface behind near objects, issue 35's failure mode 1), the propagation spreads the near objects' depth and the
photometric cost volume, pixel by pixel, fits the frames' noise: on such a wall its depth costs less than the
true one (docs/findings.md). Pooled over the whole region, the frames still tell one plane
``w = a x + b y + c`` (x, y the working pixel's offset from the image centre, over the width).

The plane is fitted by Gauss-Newton steps on the estimating equation ``sum_i sum_p J_i(p) r_i(p) = 0``, with the
residual ``r_i(p) = I_i(x_i(p; w)) - I_ref(p)`` of frame i sampled where the plane puts p (depth.photometric's
de-rotated warp), in units of its noise, Huber-weighted, and ``J_i(p) = grad I_ref(p) . dx_i/dw (x, y, 1)`` from
the reference's gradients, held fixed. The least-squares cost's minimum moves with the frames' noise (the
interpolation smooths it by an amount that depends on the sub-pixel position); this equation's root does not,
to first order, because the reference's gradients are uncorrelated with the samples' noise (measured: docs/findings.md,
"The weakly textured far wall"; the fill on the far walls: docs/plane_fill.md).
"""

import numpy as np

from .photometric import HUBER, Frames, flow_coefficients, others_of, sample_frame

_ITERATIONS = 20  # Gauss-Newton steps at most
_TOLERANCE = 1e-4  # ... stopped when a step moves the plane's inverse depth by less than this share of it
_MIN_PIXELS = 500  # fewer region pixels at the working scale: no plane is fitted


def plane_coordinates(shape: tuple[int, int], scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The plane's coordinates (x (1, W), y (H, 1)) of the pixels of an (H, W) image whose size times ``scale`` is
    the working frames' (scale 1: the working frames themselves), float64."""
    height, width = shape
    working_width, working_height = width * scale, height * scale
    x = ((np.arange(width) + 0.5) * scale - 0.5 - (working_width - 1) / 2) / working_width
    y = ((np.arange(height) + 0.5) * scale - 0.5 - (working_height - 1) / 2) / working_width
    return x[None, :], y[:, None]


def plane_inverse_depth(plane: np.ndarray, shape: tuple[int, int], scale: float = 1.0) -> np.ndarray:
    """(H, W) float32 the inverse depth of plane (a, b, c) over an image of ``shape`` (see plane_coordinates)."""
    x, y = plane_coordinates(shape, scale)
    return (plane[0] * x + plane[1] * y + plane[2]).astype(np.float32)


def fit_plane(frames: Frames, region: np.ndarray, start_inverse_depth: float) -> np.ndarray | None:
    """(3,) the plane (a, b, c) the frames show over the region (see the module docstring), from the
    fronto-parallel plane at ``start_inverse_depth``; None where the region is too small, the fit singular or
    its plane not in front of the camera over the whole region.

    Args:
        frames: the working frames, with noise levels (depth.photometric.with_noise_levels).
        region: (h, w) bool, the reference pixels the plane covers, at the working scale.
        start_inverse_depth: the plane's inverse depth to start from.
    """
    region = region & (frames.usable[frames.reference] > 0)
    if region.sum() < _MIN_PIXELS:
        return None
    shape = region.shape
    x, y = plane_coordinates(shape)
    x, y = np.broadcast_to(x, shape)[region], np.broadcast_to(y, shape)[region]
    basis = np.stack([x, y, np.ones_like(x)], axis=1)  # (N, 3)
    reference = frames.encoded[frames.reference]
    gradient_y, gradient_x = np.gradient(reference)
    gradient_x, gradient_y = gradient_x[region], gradient_y[region]
    target = reference[region]
    # per frame, what the steps do not change: the flow's numerator along the gradient, its tz and the noise
    constants = {}
    for i in others_of(frames):
        ax, ay, tz = flow_coefficients(frames, i, shape)
        along_numerator = np.broadcast_to(ax, shape)[region] * gradient_x + np.broadcast_to(ay, shape)[region] * gradient_y
        constants[i] = along_numerator, tz, float(np.hypot(frames.noise[i], frames.noise[frames.reference]))
    plane = np.array([0.0, 0.0, start_inverse_depth])
    for _ in range(_ITERATIONS):
        w = plane_inverse_depth(plane, shape)
        normal, gradient = np.zeros((3, 3)), np.zeros(3)
        for i, (along_numerator, tz, noise) in constants.items():
            value, usable = sample_frame(frames, i, w)
            used = usable[region] > 0
            along = along_numerator / (1.0 + tz * w[region]) ** 2  # d value / d w: the flow per unit w along the gradient
            residual = (value[region] - target)[used] / noise
            jacobian = (along[used] / noise)[:, None] * basis[used]
            weight = HUBER / np.maximum(np.abs(residual), HUBER)
            normal += (jacobian * weight[:, None]).T @ jacobian
            gradient += (jacobian * weight[:, None]).T @ residual
        try:
            step = -np.linalg.solve(normal, gradient)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(step)):
            return None
        plane = plane + step
        if abs(step[2]) < _TOLERANCE * abs(plane[2]):
            break
    if not plane_inverse_depth(plane, shape)[region].min() > 0:
        return None
    return plane
