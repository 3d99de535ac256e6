"""Depth-based alignment (paper Eq. 9): every frame warped into the reference view.

A reference pixel p with depth z is the point ``X = z K^-1 p``; frame i sees it
at ``x_i = pi(K (R_i X + t_i))``, and the aligned frame takes frame i's colour
there (bicubic). Unlike a homography this is right at every depth, so parallax
does not break it.

A pixel of an aligned frame is invalid where x_i falls outside frame i, where
the depth is unknown, where the depth's confidence is low (except where the
reference itself clips: there the confidence is 0 by construction), or where
it is occluded in frame i: a nearer reference pixel lands on the same pixel of
frame i (a z-buffer of the reference's own points; the parts of frame i that
the reference does not see cannot occlude and are not tested). The robust
merge (stages.merge) down-weights what these tests miss.
"""

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry.camera import pixel_rays
from ..types import Burst, Reconstruction


@dataclass(frozen=True)
class AlignConfig:
    min_confidence: float = 0.1  # pixels of lower depth confidence are invalid in every frame but the reference
    margin_px: float = 1.5  # x_i this close to frame i's border is invalid (the bicubic kernel's reach)
    clip_level: float = 0.02  # a reference channel within this of 0 or 1 is clipped
    occlusion_tolerance: float = 0.03  # occluded: farther than this share of depth behind the nearest point there


@dataclass(frozen=True)
class AlignedBurst:
    """Frames in the reference view.

    Attributes:
        images: (F, H, W, 3) float32 RGB in [0, 1], gamma-encoded as the input; the reference unchanged.
        valid: (F, H, W) bool, True where frame i saw the reference pixel; the reference all True.
        reference: index of the reference frame.
    """

    images: np.ndarray
    valid: np.ndarray
    reference: int


def reference_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 points of the reference view, ``z K^-1 [x, y, 1]`` (z = depth, 0 where unknown)."""
    height, width = depth.shape
    grid = np.stack(np.meshgrid(np.arange(width), np.arange(height)), axis=-1)
    return pixel_rays(K, grid) * depth[..., None]


def occluded(map_x: np.ndarray, map_y: np.ndarray, z: np.ndarray, candidates: np.ndarray,
             tolerance: float) -> np.ndarray:
    """Reference pixels hidden in frame i behind nearer reference pixels, (H, W) bool.

    Args:
        map_x, map_y: (H, W) where each reference pixel lands in frame i, pixels.
        z: (H, W) its depth in frame i's camera.
        candidates: (H, W) bool, the pixels to rasterise and test (inside frame i, depth known).
        tolerance: a pixel is occluded when its z exceeds the nearest z landing on the same
            (rounded) pixel of frame i by more than this share.
    """
    height, width = z.shape
    cells = np.rint(map_y[candidates]).astype(np.intp) * width + np.rint(map_x[candidates]).astype(np.intp)
    depths = z[candidates]
    nearest = np.full(height * width, np.inf)
    np.minimum.at(nearest, cells, depths)
    hidden = np.zeros((height, width), bool)
    hidden[candidates] = depths > nearest[cells] * (1.0 + tolerance)
    return hidden


def align(burst: Burst, reconstruction: Reconstruction, depth: np.ndarray, confidence: np.ndarray | None = None,
          config: AlignConfig = AlignConfig()) -> AlignedBurst:
    """Warp every frame into the reference view with the depth and the full poses.

    Args:
        burst: the frames (F, H, W, 3) and K.
        reconstruction: cam_from_world of every frame (gauge of ``depth``).
        depth: (H, W) z-depth of the reference view, 0 where unknown.
        confidence: (H, W) in [0, 1], or None (all trusted).
    """
    n_frames, height, width, _ = burst.images.shape
    points = reference_points(depth, burst.K)
    trusted = depth > 0
    if confidence is not None:
        # where the reference clips, the confidence is 0 for lack of evidence, not for evidence against the
        # depth; the other exposures are all there is to see there, so the depth is used as it is
        reference = burst.images[burst.reference]
        clipped = np.any((reference <= config.clip_level) | (reference >= 1.0 - config.clip_level), axis=-1)
        trusted &= (confidence >= config.min_confidence) | clipped
    images = np.empty_like(burst.images)
    valid = np.empty((n_frames, height, width), bool)
    for i in range(n_frames):
        if i == burst.reference:
            images[i], valid[i] = burst.images[i], True
            continue
        camera = points @ reconstruction.cam_from_world_R[i].T + reconstruction.cam_from_world_t[i]
        z = np.where(trusted, camera[..., 2], 1.0)
        map_x = (burst.K[0, 0] * camera[..., 0] / z + burst.K[0, 2]).astype(np.float32)
        map_y = (burst.K[1, 1] * camera[..., 1] / z + burst.K[1, 2]).astype(np.float32)
        m = config.margin_px
        inside = (map_x >= m) & (map_x <= width - 1 - m) & (map_y >= m) & (map_y <= height - 1 - m)
        valid[i] = trusted & inside & (camera[..., 2] > 0)
        valid[i] &= ~occluded(map_x, map_y, camera[..., 2], valid[i], config.occlusion_tolerance)
        warped = cv2.remap(burst.images[i], map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        images[i] = np.clip(warped, 0.0, 1.0)  # bicubic overshoots
    return AlignedBurst(images, valid, burst.reference)


def valid_mean(images: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-pixel mean (H, W, 3) of frames (F, H, W, 3) over the frames valid there (F, H, W); 0 where none is."""
    weights = valid.astype(np.float32)[..., None]
    return (images * weights).sum(axis=0) / np.maximum(weights.sum(axis=0), 1e-6)
