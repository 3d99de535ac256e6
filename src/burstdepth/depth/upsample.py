"""Working resolution: large frames are processed smaller and the depth is brought back edge-aware.

The depth stages run on frames whose long side is at most a working size
(PipelineConfig.working_long_side). The inverse depth is then upsampled to the
input resolution by a guided filter (He, Sun and Tang, "Guided image
filtering", 2010, in its fast form for upsampling): within every window of the
working-resolution image, inverse depth is modelled as a linear function
``a I + b`` of the reference's grey level I; the coefficients, averaged over the
windows and upsampled, are applied to the full-resolution grey level, so that
depth edges follow the full-resolution image edges rather than the blocky
working pixels.
"""

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import cv2
import numpy as np

from ..geometry.camera import scaled_intrinsics, scaled_pixels
from ..types import Burst, Reconstruction, Tracks, to_unit

Scale = tuple[float, float]  # (x, y) resize factors


def working_size(size: tuple[int, int], long_side: int | None) -> tuple[int, int]:
    """(width, height) with the long side at most ``long_side`` (None: no limit), aspect kept.

    >>> working_size((4000, 3000), 1024)
    (1024, 768)
    """
    width, height = size
    if long_side is None or max(size) <= long_side:
        return size
    factor = long_side / max(size)
    return max(1, int(round(factor * width))), max(1, int(round(factor * height)))


def downscaled_burst(burst: Burst, size: tuple[int, int]) -> tuple[Burst, Scale]:
    """The burst resized to ``size`` (width, height; area averaging) with its intrinsics, and the (x, y) factors.

    The resized frames are float32 in [0, 1] whatever the burst holds (codes are converted a frame at a
    time, two frames at a time: NumPy's conversion runs on one core and releases the interpreter).
    """
    scale = (size[0] / burst.size[0], size[1] / burst.size[1])
    images = np.empty((burst.n_frames, size[1], size[0], burst.images.shape[-1]), np.float32)
    local = threading.local()

    def resize(i: int) -> None:
        if not hasattr(local, "unit"):
            local.unit = np.empty(burst.images.shape[1:], np.float32)  # one full-size float frame per thread
        cv2.resize(to_unit(burst.images[i], out=local.unit), size, dst=images[i], interpolation=cv2.INTER_AREA)

    with ThreadPoolExecutor(max_workers=2) as pool:
        list(pool.map(resize, range(burst.n_frames)))
    return replace(burst, images=images, K=scaled_intrinsics(burst.K, scale)), scale


def rescaled_tracks(tracks: Tracks, scale: Scale) -> Tracks:
    """Tracks with their pixel positions in the image resized by ``scale``."""
    return Tracks(scaled_pixels(tracks.xy, scale), tracks.visible, tracks.reference)


def rescaled_reconstruction(reconstruction: Reconstruction, scale: Scale) -> Reconstruction:
    """The reconstruction with its reference pixel positions in the image resized by ``scale`` (poses unchanged)."""
    return replace(reconstruction, reference_xy=scaled_pixels(reconstruction.reference_xy, scale))


def guided_upsample(inverse_depth: np.ndarray, reference: np.ndarray, radius_px: int = 2,
                    epsilon: float = 1e-3) -> np.ndarray:
    """Upsample a working-resolution inverse depth to the reference's resolution, edge-aware.

    Args:
        inverse_depth: (h, w) float32 at the working resolution.
        reference: (H, W, 3) float32 RGB in [0, 1], the full-resolution reference frame.
        radius_px: window radius at the working resolution.
        epsilon: regularisation of the linear model, in squared grey levels; edges of a contrast well
            above sqrt(epsilon) are followed, weaker ones smoothed over.

    Returns:
        (H, W) float32 inverse depth within the input's range; 0 where the nearest working pixel is 0 (unknown).
    """
    height, width = reference.shape[:2]
    small = inverse_depth.shape
    grey_full = cv2.cvtColor(reference, cv2.COLOR_RGB2GRAY)
    grey = cv2.resize(grey_full, small[::-1], interpolation=cv2.INTER_AREA)
    window = (2 * radius_px + 1, 2 * radius_px + 1)

    def mean(image):
        return cv2.boxFilter(image, cv2.CV_32F, window, borderType=cv2.BORDER_REFLECT)

    p = inverse_depth.astype(np.float32)
    mean_grey, mean_p = mean(grey), mean(p)
    slope = (mean(grey * p) - mean_grey * mean_p) / (mean(grey * grey) - mean_grey**2 + np.float32(epsilon))
    offset = mean_p - slope * mean_grey
    full = (width, height)
    upsampled = (cv2.resize(mean(slope), full, interpolation=cv2.INTER_LINEAR) * grey_full
                 + cv2.resize(mean(offset), full, interpolation=cv2.INTER_LINEAR))
    known = cv2.resize((inverse_depth > 0).astype(np.uint8), full, interpolation=cv2.INTER_NEAREST) > 0
    if not known.any():
        return np.zeros((height, width), np.float32)
    values = inverse_depth[inverse_depth > 0]
    bounded = np.clip(upsampled, values.min(), values.max())  # the linear model may overshoot at strong edges
    return np.where(known, bounded, 0.0).astype(np.float32)
