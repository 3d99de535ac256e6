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

Sub-pixel residual flow (beyond the paper): where the depth is slightly wrong, a
frame warped with it is off by a fraction of a pixel, which the merge either
rejects (fewer frames averaged) or averages (blur). Each warped frame is
therefore matched to the reference by a dense Lucas-Kanade flow r (the frame's
grey, scaled to the reference's exposure, against the reference's; Gaussian
windows of _FLOW_WINDOW_PX, a zero-mean prior of _FLOW_PRIOR_PX, a few
Gauss-Newton steps), and the frame is warped once, from the start, with the
warp composed with r: ``x_i(p + r(p))``. A pixel keeps its flow only where
it explains the frame's difference to the reference significantly better than
no flow (the windowed gain in squared difference, in units of its noise, at
least _FLOW_GATE), so that where the depth is right nothing changes.
Large images are matched at a reduced resolution (_FLOW_MAX_PIXELS).

Aligned frames are stored as the input's integer codes (8 or 16 bit): what is
merged is exactly what is written to aligned/NNN.png, and a 12-megapixel burst
of 28 frames takes 1 GB instead of 4. Where each frame is seen is stored packed,
a bit a pixel (an eighth of a boolean mask's memory).
"""

import math
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from ..types import CHI2_MEDIAN, CLIP_LEVEL, Burst, Reconstruction, to_codes, to_unit

_MIN_CONFIDENCE = 0.1  # pixels of lower depth confidence are invalid in every frame but the reference
_MARGIN_PX = 1.5  # x_i this close to frame i's border is invalid (the bicubic kernel's reach)
_FLOW_WINDOW_PX = 2.0  # sigma of the residual flow's Gaussian windows, pixels of the flow's resolution
_FLOW_PRIOR_PX = 0.25  # standard deviation of the flow's zero-mean prior, pixels of the input
_FLOW_ITERATIONS = 3  # Gauss-Newton steps of the residual flow
_FLOW_GATE = 30.0  # noise units by which a flow must lower the windowed squared difference (kept fully at twice)
_FLOW_MAX_PIXELS = 2**20  # the residual flow is estimated at a resolution of at most this many pixels
_FLOW_MIN_PIXELS = 1024  # a frame needs this many usable pixels (seen, unclipped) for a residual flow
_FLOW_NOISE_FLOOR = 1e-6  # least variance of a grey difference (noise-free frames: the 8-bit quantisation)


@dataclass(frozen=True)
class AlignConfig:
    occlusion_tolerance: float = 0.03  # occluded: farther than this share of depth behind the nearest point there
    residual_flow: bool = True  # refine every frame's warp by a sub-pixel flow to the reference

    def __post_init__(self):
        if not self.occlusion_tolerance >= 0:
            raise ValueError(f"occlusion_tolerance must be at least 0, got {self.occlusion_tolerance}")


@dataclass(frozen=True)
class AlignedBurst:
    """Frames in the reference view.

    Attributes:
        codes: (F, H, W, 3) uint8 or uint16 RGB codes, gamma-encoded as the input (``code / peak`` in [0, 1]);
            the reference is the input frame itself.
        packed_seen: (F, H, ceil(W / 8)) uint8, where frame i saw the reference pixel at its depth, a bit a
            pixel (``np.packbits(seen, axis=-1)``); the reference all seen. Read it by seen_rows or frame_seen.
        reference: index of the reference frame.
        trusted: (H, W) bool, where the depth is trusted, or None: everywhere.
    """

    codes: np.ndarray
    packed_seen: np.ndarray
    reference: int
    trusted: np.ndarray | None = None

    def __post_init__(self):
        n_frames, height, width = self.codes.shape[:3]
        if self.packed_seen.dtype != np.uint8 or self.packed_seen.shape != (n_frames, height, (width + 7) // 8):
            raise ValueError(f"packed_seen must be ({n_frames}, {height}, {(width + 7) // 8}) uint8 for codes of "
                             f"shape {self.codes.shape}, got {self.packed_seen.shape} {self.packed_seen.dtype} "
                             "(AlignedBurst.of packs boolean masks)")

    @classmethod
    def of(cls, codes: np.ndarray, seen: np.ndarray, reference: int,
           trusted: np.ndarray | None = None) -> "AlignedBurst":
        """The aligned burst of these codes and (F, H, W) bool masks of where each frame is seen."""
        return cls(codes, np.packbits(seen, axis=-1), reference, trusted)

    @property
    def seen(self) -> np.ndarray:
        """(F, H, W) bool: where each frame is seen (unpacked: 8 times the memory of packed_seen)."""
        return self.seen_rows(slice(None))

    def seen_rows(self, rows: slice | np.ndarray) -> np.ndarray:
        """(F, h, W) bool: where each frame is seen, in these image rows (a slice or indices)."""
        return np.unpackbits(self.packed_seen[:, rows], axis=-1, count=self.codes.shape[2]).view(bool)

    def frame_seen(self, i: int) -> np.ndarray:
        """(H, W) bool: where frame i is seen."""
        return np.unpackbits(self.packed_seen[i], axis=-1, count=self.codes.shape[2]).view(bool)

    @property
    def valid(self) -> np.ndarray:
        """(F, H, W) bool: seen where the depth is trusted (the reference all True)."""
        return np.stack([self.frame_valid(i) for i in range(self.n_frames)])

    def frame_valid(self, i: int) -> np.ndarray:
        """(H, W) bool: where frame i saw the reference pixel at a trusted depth."""
        seen = self.frame_seen(i)
        if self.trusted is None or i == self.reference:
            return seen
        return seen & self.trusted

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
    """One thread's full-frame work arrays for _warp_maps and _refined_warp, reused from frame to frame (a fresh
    12-megapixel array costs page faults; five of them per frame add up to seconds). The residual flow's grid and
    composed warp live in the arrays of the z-buffer and of the warped grey, which are done with by then."""

    def __init__(self, height: int, width: int, warped_dtype: np.dtype | None):
        self.map_x, self.map_y = np.empty((height, width), np.float32), np.empty((height, width), np.float32)
        # the warped frame's codes before they are copied over the frame itself (align's overwrite_frames)
        self.warped = None if warped_dtype is None else np.empty((height, width, 3), warped_dtype)
        self.seen = np.empty((height, width), bool)  # where the frame is seen, before it is packed
        self.z = np.empty((height, width), np.float32)
        # the rounded landing pixel, height * width where not tested (intp: NumPy's scatter and gather of it are
        # faster than of int32, which they convert)
        self.cells = np.empty((height, width), np.intp)
        self.nearest = np.empty(height * width + 1, np.float32)
        # the residual flow's: the frame's grey, the warped frame's grey, where it is seen (255, else 0), p + r,
        # whether all pixels around p + r are seen (255), and the composed warp
        self.source_grey, self.grey = np.empty((height, width), np.float32), np.empty((height, width), np.float32)
        self.seen_codes = np.empty((height, width), np.uint8)
        self.grid_x, self.grid_y = self.z, self.nearest[:-1].reshape(height, width)
        self.seen_around = np.empty((height, width), np.uint8)
        self.composed_x = self.grey
        self.composed_y = self.cells.view(np.float32).reshape(-1)[: height * width].reshape(height, width)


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
            landing = np.rint(v).astype(np.intp) * width + np.rint(u).astype(np.intp)
        inside = (u >= m) & (u <= width - 1 - m) & (v >= m) & (v <= height - 1 - m)
        seen[rows] = candidates = known[rows] & inside & (d > 0)
        z[rows] = np.divide(d, w, out=np.full_like(d, np.inf), where=candidates)
        cells[rows] = np.where(candidates, landing, height * width)
    nearest.fill(np.inf)
    np.minimum.at(nearest, cells.ravel(), z.ravel())
    for top in range(0, height, rows_per_band):
        rows = slice(top, top + rows_per_band)
        seen[rows] &= z[rows] <= np.take(nearest, cells[rows]) * np.float32(1.0 + config.occlusion_tolerance)
    return map_x, map_y


def _grey(image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 grey in [0, 1] of an (H, W, 3) RGB image (integer codes or float32 in [0, 1]), into ``out``
    where given."""
    return to_unit(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), out=out)


def _downsampled(image: np.ndarray, scale: int) -> np.ndarray:
    """(H // scale, W // scale) area average of an (H, W) image; the image itself at scale 1."""
    if scale == 1:
        return image
    height, width = image.shape
    return cv2.resize(image, (width // scale, height // scale), interpolation=cv2.INTER_AREA)


@dataclass(frozen=True)
class _FlowTarget:
    """The reference as the residual flow matches frames to it, at the flow's resolution (h, w)."""

    grey: np.ndarray  # (h, w) float32 grey in [0, 1]
    unclipped: np.ndarray  # (h, w) bool
    gradient_x: np.ndarray  # (h, w) float32, grey per flow pixel
    gradient_y: np.ndarray
    scale: int  # input pixels per flow pixel


def _flow_target(reference: np.ndarray) -> _FlowTarget:
    """The residual flow's target from the (H, W, 3) reference frame."""
    height, width = reference.shape[:2]
    scale = max(1, math.ceil(math.sqrt(height * width / _FLOW_MAX_PIXELS)))
    grey = _downsampled(_grey(reference), scale)
    return _FlowTarget(grey, (grey > CLIP_LEVEL) & (grey < 1.0 - CLIP_LEVEL),
                       cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3, scale=0.125),
                       cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3, scale=0.125), scale)


def _window(values: np.ndarray) -> np.ndarray:
    """The residual flow's Gaussian-weighted local mean of an (h, w) float32 image."""
    return cv2.GaussianBlur(values, (0, 0), _FLOW_WINDOW_PX)


def _residual_flow(warped_grey: np.ndarray, seen: np.ndarray,
                   target: _FlowTarget) -> tuple[np.ndarray, np.ndarray] | None:
    """The flow r, its x and y parts (h, w) float32 in flow pixels, with which a warped frame's grey (h, w) at
    x + r(x) matches the reference at x; zero where it does not explain the difference significantly better than
    no flow; None where it is zero everywhere or fewer than _FLOW_MIN_PIXELS pixels are seen (h, w bool) and
    unclipped.

    Lucas-Kanade with the reference's gradients (fixed, so the normal equations' matrix is built once), each
    window's equations damped by the prior: ``(A + noise / (n * prior**2)) dr = -b``, n the window's pixels.
    """
    usable = seen & target.unclipped & (warped_grey > CLIP_LEVEL) & (warped_grey < 1.0 - CLIP_LEVEL)
    if np.count_nonzero(usable) < _FLOW_MIN_PIXELS:
        return None
    # the frame's exposure relative to the reference's, as a ratio of grey values (gamma-encoded: a gain's power)
    frame = warped_grey * np.float32(np.median(target.grey[usable] / warped_grey[usable]))
    weight = usable.astype(np.float32)
    gradient_x, gradient_y = target.gradient_x, target.gradient_y
    a_xx = _window(weight * gradient_x * gradient_x)
    a_xy = _window(weight * gradient_x * gradient_y)
    a_yy = _window(weight * gradient_y * gradient_y)
    height, width = frame.shape
    xs, ys = np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32)[:, None]
    flow_x, flow_y = np.zeros((height, width), np.float32), np.zeros((height, width), np.float32)
    window_pixels = 4.0 * math.pi * _FLOW_WINDOW_PX**2  # a normalised Gaussian window's independent samples
    for step in range(_FLOW_ITERATIONS + 1):
        moved = frame if step == 0 else cv2.remap(frame, xs + flow_x, ys + flow_y, cv2.INTER_LINEAR,
                                                   borderMode=cv2.BORDER_REPLICATE)
        difference = (moved - target.grey) * weight
        squared = _window(difference * difference)
        if step == 0:
            variance = max(float(np.median(np.square(difference[usable]))) / CHI2_MEDIAN, _FLOW_NOISE_FLOOR)
            damping = np.float32(variance / (window_pixels * (_FLOW_PRIOR_PX / target.scale) ** 2))
            a_xx += damping
            a_yy += damping
            determinant = a_xx * a_yy - a_xy * a_xy
            squared_without_flow = squared
        if step == _FLOW_ITERATIONS:
            break
        b_x, b_y = _window(gradient_x * difference), _window(gradient_y * difference)
        flow_x -= (a_yy * b_x - a_xy * b_y) / determinant
        flow_y -= (a_xx * b_y - a_xy * b_x) / determinant
    significance = (squared_without_flow - squared) * np.float32(window_pixels / variance)
    kept = np.clip(significance / np.float32(_FLOW_GATE) - 1.0, 0.0, 1.0) * weight
    if not kept.any():
        return None
    return flow_x * kept, flow_y * kept


def _refined_warp(source_grey: np.ndarray, target: _FlowTarget, buffers: _WarpBuffers,
                  seen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame i's remap coordinates (H, W) composed with its residual flow, ``x_i(p + r(p))`` (in ``buffers``);
    ``seen`` (H, W) narrowed to where p + r falls among seen pixels and x_i stays inside the frame. The warp x_i
    (buffers.map_x, map_y) itself where there is no flow. ``source_grey``: frame i's (H, W) float32 grey.
    """
    height, width = seen.shape
    cv2.remap(source_grey, buffers.map_x, buffers.map_y, cv2.INTER_CUBIC, dst=buffers.grey,
              borderMode=cv2.BORDER_REPLICATE)
    scale = target.scale
    seen_codes = np.multiply(seen.view(np.uint8), np.uint8(255), out=buffers.seen_codes)
    seen_here = seen if scale == 1 else _downsampled(seen_codes, scale) == 255  # all of its input pixels seen
    flow = _residual_flow(_downsampled(buffers.grey, scale), seen_here, target)
    if flow is None:
        return buffers.map_x, buffers.map_y
    pixels = (np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32)[:, None])
    for part, pixel, grid in zip(flow, pixels, (buffers.grid_x, buffers.grid_y)):
        if scale > 1:  # the flow at the input's resolution, in its pixels
            cv2.resize(part, (width, height), dst=grid, interpolation=cv2.INTER_LINEAR)
            grid *= np.float32(scale)
            grid += pixel
        else:
            np.add(part, pixel, out=grid)
    for warp, composed in ((buffers.map_x, buffers.composed_x), (buffers.map_y, buffers.composed_y)):
        cv2.remap(warp, buffers.grid_x, buffers.grid_y, cv2.INTER_LINEAR, dst=composed,
                  borderMode=cv2.BORDER_REPLICATE)
    cv2.remap(seen_codes, buffers.grid_x, buffers.grid_y, cv2.INTER_LINEAR, dst=buffers.seen_around,
              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    m = _MARGIN_PX
    x, y = buffers.composed_x, buffers.composed_y
    seen &= (buffers.seen_around == 255) & (x >= m) & (x <= width - 1 - m) & (y >= m) & (y <= height - 1 - m)
    return x, y


def align(burst: Burst, reconstruction: Reconstruction, depth: np.ndarray, confidence: np.ndarray | None = None,
          config: AlignConfig = AlignConfig(), overwrite_frames: bool = False) -> AlignedBurst:
    """Warp every frame into the reference view with the depth and the full poses.

    Args:
        burst: the frames (F, H, W, 3), K and the input's bit depth (that of the aligned codes). Frames held
            as codes of that bit depth are warped as codes (OpenCV interpolates and rounds them itself).
        reconstruction: cam_from_world of every frame (gauge of ``depth``).
        depth: (H, W) z-depth of the reference view, 0 where unknown.
        confidence: (H, W) in [0, 1], or None (all trusted).
        overwrite_frames: where the frames are codes of that bit depth, write each aligned frame over its input
            frame: ``burst.images`` becomes the aligned codes (the reference's unchanged) and the burst's other
            frames are lost, and their memory serves the aligned ones.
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
    codes_dtype = np.dtype(np.uint8 if burst.bit_depth == 8 else np.uint16)
    warp_codes = burst.images.dtype == codes_dtype  # else float frames, warped and then quantised
    in_place = overwrite_frames and warp_codes
    codes = burst.images if in_place else np.empty(burst.images.shape, codes_dtype)
    packed_seen = np.empty((n_frames, height, (width + 7) // 8), np.uint8)
    codes[burst.reference] = burst.images[burst.reference] if warp_codes else to_codes(reference, burst.bit_depth)
    packed_seen[burst.reference] = np.packbits(np.ones((height, width), bool), axis=-1)
    K_inverse = np.linalg.inv(burst.K)
    target = _flow_target(reference) if config.residual_flow else None
    del reference  # the float copy of the reference (144 MB at 12 MP): the frames' work arrays reuse its memory
    local = threading.local()

    def align_frame(i: int) -> None:
        if not hasattr(local, "buffers"):
            local.buffers = _WarpBuffers(height, width, codes_dtype if in_place else None)
        homography = burst.K @ reconstruction.cam_from_world_R[i] @ K_inverse
        seen = local.buffers.seen
        map_x, map_y = _warp_maps(homography, burst.K @ reconstruction.cam_from_world_t[i], inverse_depth, known,
                                  config, local.buffers, seen)
        if target is not None:
            map_x, map_y = _refined_warp(_grey(burst.images[i], local.buffers.source_grey), target, local.buffers, seen)
        packed_seen[i] = np.packbits(seen, axis=-1)
        if warp_codes:  # OpenCV saturates the bicubic overshoot of integer images; it cannot remap in place
            warped = local.buffers.warped if in_place else codes[i]
            cv2.remap(burst.images[i], map_x, map_y, cv2.INTER_CUBIC, dst=warped, borderMode=cv2.BORDER_REPLICATE)
            if in_place:
                codes[i] = warped
        else:
            warped = cv2.remap(burst.images[i], map_x, map_y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
            codes[i] = to_codes(warped, burst.bit_depth)  # clipped: bicubic overshoots

    # two frames at a time: NumPy works on one core per call and releases the interpreter meanwhile
    with ThreadPoolExecutor(max_workers=2) as pool:
        list(pool.map(align_frame, [i for i in range(n_frames) if i != burst.reference]))
    return AlignedBurst(codes, packed_seen, burst.reference, trusted)


def valid_mean(images: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-pixel mean (H, W, 3) of frames (F, H, W, 3) over the frames valid there (F, H, W); 0 where none is."""
    weights = valid.astype(np.float32)[..., None]
    return (images * weights).sum(axis=0) / np.maximum(weights.sum(axis=0), 1e-6)
