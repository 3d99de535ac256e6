"""De-rotation (paper Eq. 2): warp every frame so that it differs from the reference by a translation only.

``I_i(u) = Î_i(<K R_i K^-1 u>)``: the de-rotated frame i looks along the
reference's optical axis from frame i's centre. Its translation relative to
the reference is ``t'_i = R_i^T t_i`` (see geometry.flow_depth).
"""

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry.flow_depth import Transform, derotated_translation
from ..types import Burst, Reconstruction


@dataclass(frozen=True)
class DerotatedBurst:
    """Frames that differ from the reference by a translation only.

    Attributes:
        images: (F, H, W, 3) float32 RGB in [0, 1]; the reference frame unchanged.
        valid: (F, H, W) bool, False where the warp samples outside frame i.
        translations: (F, 3) float64 translations t'_i of the de-rotated frames (gauge units).
        reference: index of the reference frame.
    """

    images: np.ndarray
    valid: np.ndarray
    translations: np.ndarray
    reference: int


def derotation_homography(K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(3, 3) homography ``K R K^-1`` from de-rotated pixels to pixels of the original frame."""
    return K @ R @ np.linalg.inv(K)


def derotate(burst: Burst, reconstruction: Reconstruction, transform: Transform = "exact") -> DerotatedBurst:
    """Warp every frame by K R_i K^-1 (bicubic), with a mask of the pixels that fall outside.

    Args:
        burst: the frames, (F, H, W, 3).
        reconstruction: cam_from_world of every frame.
        transform: "exact" gives t'_i = R_i^T t_i, "paper" keeps t_i (first order).
    """
    burst = burst.as_float()
    n_frames, height, width, _ = burst.images.shape
    images = np.empty_like(burst.images)
    valid = np.empty((n_frames, height, width), bool)
    inside = np.ones((height, width), np.uint8)
    flags = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP
    for i, (image, R) in enumerate(zip(burst.images, reconstruction.cam_from_world_R)):
        if i == burst.reference:
            images[i], valid[i] = image, True
            continue
        H = derotation_homography(burst.K, R)
        warped = cv2.warpPerspective(image, H, (width, height), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        images[i] = np.clip(warped, 0.0, 1.0)  # bicubic overshoots
        valid[i] = cv2.warpPerspective(inside, H, (width, height), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    translations = np.stack([
        derotated_translation(R, t, transform)
        for R, t in zip(reconstruction.cam_from_world_R, reconstruction.cam_from_world_t)
    ])
    return DerotatedBurst(images, valid, translations, burst.reference)
