"""Depth-based alignment (paper Eq. 9): every frame warped into the reference view.

A reference pixel p with depth z is the point ``X = z K^-1 p``; frame i sees it
at ``x_i = pi(K (R_i X + t_i))``, and the aligned frame takes frame i's colour
there (bicubic). Unlike a homography this is right at every depth, so parallax
does not break it. With the inverse depth w = 1/z this is the plane-induced form
``x_i ~ H_i p + e_i w`` (H_i = K R_i K^-1, e_i = K t_i), a few float32 passes per
frame.

A pixel of an aligned frame is unseen where x_i falls outside frame i, where
the depth is unknown, or where it is occluded in frame i: a nearer reference
pixel lands on the same pixel of frame i (a z-buffer of the reference's own
points; the parts of frame i that the reference does not see cannot occlude
and are not tested). It is valid where it is seen and the depth is trusted
there: its confidence is not low (or the reference itself clips: there the
confidence is 0 by construction). The merge (photo.merge) takes every pixel
seen, as its own test of each frame against the reference rejects what a
wrong depth misaligns: a depth of low confidence is often right, and there the
frames still denoise the reference; aligned/NNN.png's alpha is the validity.

Aligned frames are stored as the input's integer codes (8 or 16 bit): what is
merged is exactly what is written to aligned/NNN.png, and a 12-megapixel burst
of 28 frames takes 1 GB instead of 4.
"""

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from ..types import CLIP_LEVEL, Burst, Reconstruction, to_codes, to_unit

_MIN_CONFIDENCE = 0.1  # pixels of lower depth confidence are invalid in every frame but the reference
_MARGIN_PX = 1.5  # x_i this close to frame i's border is invalid (the bicubic kernel's reach)


@dataclass(frozen=True)
class AlignConfig:
    occlusion_tolerance: float = 0.03  # occluded: farther than this share of depth behind the nearest point there

    def __post_init__(self):
        if not self.occlusion_tolerance >= 0:
            raise ValueError(f"occlusion_tolerance must be at least 0, got {self.occlusion_tolerance}")


@dataclass(frozen=True)
class AlignedBurst:
    """Frames in the reference view.

    Attributes:
        codes: (F, H, W, 3) uint8 or uint16 RGB codes, gamma-encoded as the input (``code / peak`` in [0, 1]);
            the reference is the input frame itself.
        seen: (F, H, W) bool, True where frame i saw the reference pixel at its depth; the reference all True.
        reference: index of the reference frame.
        trusted: (H, W) bool, where the depth is trusted, or None: everywhere.
    """

    codes: np.ndarray
    seen: np.ndarray
    reference: int
    trusted: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        """(F, H, W) bool: seen where the depth is trusted (the reference all True)."""
        return np.stack([self.frame_valid(i) for i in range(self.n_frames)])

    def frame_valid(self, i: int) -> np.ndarray:
        """(H, W) bool: where frame i saw the reference pixel at a trusted depth."""
        if self.trusted is None or i == self.reference:
            return self.seen[i]
        return self.seen[i] & self.trusted

    @property
    def n_frames(self) -> int:
        return self.codes.shape[0]

    @property
    def peak(self) -> int:
        """The code of full scale: 255 or 65535."""
        return int(np.iinfo(self.codes.dtype).max)

    def image(self, i: int) -> np.ndarray:
        """Frame i, (H, W, 3) float32 RGB in [0, 1]."""
        return to_unit(self.codes[i])

    def images(self) -> np.ndarray:
        """All frames, (F, H, W, 3) float32 RGB in [0, 1] (four times the memory of the codes)."""
        return to_unit(self.codes)


_BAND_PIXELS = 2**17  # reference pixels whose landing places are computed at a time (their arrays stay in cache)


def _landing(homography: np.ndarray, epipole: np.ndarray, inverse_depth: np.ndarray, top: int,
             u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Where reference pixels of rows ``top, top + 1, ...`` (inverse depth (rows, W)) land in frame i.

    ``[u d, v d, d] = H p + e w``, in float32; the pixel (u, v) is written into ``u`` and ``v``
    ((rows, W) float32), d is returned: the pixel's z-depth in frame i is d / w.
    """
    rows, width = inverse_depth.shape
    xs = np.arange(width, dtype=np.float32)
    ys = np.arange(top, top + rows, dtype=np.float32)[:, None]
    d = np.empty_like(u)
    for (h0, h1, h2), shift, plane in zip(homography.astype(np.float32), epipole, (u, v, d)):
        np.multiply(inverse_depth, np.float32(shift), out=plane)
        plane += h0 * xs
        plane += h1 * ys + h2
    u /= d
    v /= d
    return d


class _WarpBuffers:
    """One thread's full-frame work arrays for _warp_maps, reused from frame to frame (a fresh 12-megapixel
    array costs page faults; five of them per frame add up to seconds)."""

    def __init__(self, height: int, width: int):
        self.map_x, self.map_y = np.empty((height, width), np.float32), np.empty((height, width), np.float32)
        self.z = np.empty((height, width), np.float32)
        self.cells = np.empty((height, width), np.int32)  # the rounded landing pixel; height * width where not tested
        self.nearest = np.empty(height * width + 1, np.float32)


def _warp_maps(homography: np.ndarray, epipole: np.ndarray, inverse_depth: np.ndarray, known: np.ndarray,
               config: AlignConfig, buffers: _WarpBuffers, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame i's remap coordinates map_x, map_y (H, W) float32 (in ``buffers``); where it is seen into ``seen``.

    Seen: of known depth, landing inside frame i (by the margin), in front of it and not occluded there. The
    occlusion test is a z-buffer of the reference's own points: a pixel is hidden when its z-depth in
    frame i exceeds the nearest z-depth landing on the same (rounded) pixel by the tolerance.
    """
    height, width = inverse_depth.shape
    map_x, map_y, z, cells, nearest = buffers.map_x, buffers.map_y, buffers.z, buffers.cells, buffers.nearest
    m = _MARGIN_PX
    rows_per_band = max(1, _BAND_PIXELS // width)
    for top in range(0, height, rows_per_band):
        rows = slice(top, top + rows_per_band)
        w = inverse_depth[rows]
        u, v = map_x[rows], map_y[rows]
        with np.errstate(divide="ignore", invalid="ignore"):  # points at or behind the camera plane: not candidates
            d = _landing(homography, epipole, w, top, u, v)
            landing = np.rint(v).astype(np.int32) * width + np.rint(u).astype(np.int32)
        inside = (u >= m) & (u <= width - 1 - m) & (v >= m) & (v <= height - 1 - m)
        seen[rows] = candidates = known[rows] & inside & (d > 0)
        z[rows] = np.divide(d, w, out=np.full_like(d, np.inf), where=candidates)
        cells[rows] = np.where(candidates, landing, height * width)
    nearest.fill(np.inf)
    np.minimum.at(nearest, cells.ravel(), z.ravel())
    for top in range(0, height, rows_per_band):
        rows = slice(top, top + rows_per_band)
        seen[rows] &= z[rows] <= nearest[cells[rows]] * np.float32(1.0 + config.occlusion_tolerance)
    return map_x, map_y


def align(burst: Burst, reconstruction: Reconstruction, depth: np.ndarray, confidence: np.ndarray | None = None,
          config: AlignConfig = AlignConfig()) -> AlignedBurst:
    """Warp every frame into the reference view with the depth and the full poses.

    Args:
        burst: the frames (F, H, W, 3), K and the input's bit depth (that of the aligned codes). Frames held
            as codes of that bit depth are warped as codes (OpenCV interpolates and rounds them itself).
        reconstruction: cam_from_world of every frame (gauge of ``depth``).
        depth: (H, W) z-depth of the reference view, 0 where unknown.
        confidence: (H, W) in [0, 1], or None (all trusted).
    """
    n_frames, height, width, _ = burst.images.shape
    known = depth > 0
    inverse_depth = np.zeros(depth.shape, np.float32)
    inverse_depth[known] = 1.0 / depth[known]
    reference = burst.frame(burst.reference)
    trusted = None
    if confidence is not None:
        # where the reference clips, the confidence is 0 for lack of evidence, not for evidence against the
        # depth; the other exposures are all there is to see there, so the depth is used as it is
        clipped = np.any((reference <= CLIP_LEVEL) | (reference >= 1.0 - CLIP_LEVEL), axis=-1)
        trusted = (confidence >= _MIN_CONFIDENCE) | clipped
    codes = np.empty(burst.images.shape, np.uint8 if burst.bit_depth == 8 else np.uint16)
    seen = np.empty((n_frames, height, width), bool)
    warp_codes = burst.images.dtype == codes.dtype  # else float frames, warped and then quantised
    codes[burst.reference] = burst.images[burst.reference] if warp_codes else to_codes(reference, burst.bit_depth)
    seen[burst.reference] = True
    K_inverse = np.linalg.inv(burst.K)
    local = threading.local()

    def align_frame(i: int) -> None:
        if not hasattr(local, "buffers"):
            local.buffers = _WarpBuffers(height, width)
        homography = burst.K @ reconstruction.cam_from_world_R[i] @ K_inverse
        map_x, map_y = _warp_maps(homography, burst.K @ reconstruction.cam_from_world_t[i], inverse_depth, known,
                                  config, local.buffers, seen[i])
        if warp_codes:  # OpenCV saturates the bicubic overshoot of integer images
            cv2.remap(burst.images[i], map_x, map_y, cv2.INTER_CUBIC, dst=codes[i], borderMode=cv2.BORDER_REPLICATE)
        else:
            warped = cv2.remap(burst.images[i], map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
            codes[i] = to_codes(warped, burst.bit_depth)  # clipped: bicubic overshoots

    # two frames at a time: NumPy works on one core per call and releases the interpreter meanwhile
    with ThreadPoolExecutor(max_workers=2) as pool:
        list(pool.map(align_frame, [i for i in range(n_frames) if i != burst.reference]))
    return AlignedBurst(codes, seen, burst.reference, trusted)


def valid_mean(images: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-pixel mean (H, W, 3) of frames (F, H, W, 3) over the frames valid there (F, H, W); 0 where none is."""
    weights = valid.astype(np.float32)[..., None]
    return (images * weights).sum(axis=0) / np.maximum(weights.sum(axis=0), 1e-6)
