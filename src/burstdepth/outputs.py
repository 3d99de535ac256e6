"""Outputs written by ``burstdepth run``: depth files, confidence, point cloud, aligned frames, photographs.

Depth is the z-depth of the reference view in the gauge of cameras.json
(reference camera = identity, median sparse depth = 1), 0 where unknown.
"""

import json
from collections.abc import Sequence
from concurrent.futures import Executor, Future
from pathlib import Path

import cv2
import numpy as np

from . import png
from .io import write_json
from .photo.align import AlignedBurst
from .types import to_codes, to_unit

PNG_MAX = 65535  # 16-bit depth.png: depth = value * scale


def write_png(path: Path, image: np.ndarray) -> None:
    """Write (H, W[, C]) uint8/uint16 codes in OpenCV's channel order (BGR(A)) as a PNG; OSError if it cannot be
    written."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB if image.shape[-1] == 3 else cv2.COLOR_BGRA2RGBA)
    png.write_png(path, image)


def write_image(path: Path, image: np.ndarray, bit_depth: int) -> None:
    """Write a float RGB(A) image (H, W, C) in [0, 1] as a PNG of the input's bit depth (8 or 16)."""
    png.write_png(path, to_codes(image, bit_depth))


def depth_from_inverse_depth(inverse_depth: np.ndarray) -> np.ndarray:
    """z-depth (H, W) float32 from inverse depth; 0 where the inverse depth is not positive and finite."""
    known = np.isfinite(inverse_depth) & (inverse_depth > 0)
    depth = np.zeros(inverse_depth.shape, np.float32)
    depth[known] = 1.0 / inverse_depth[known]
    return depth


def inverse_depth_preview(inverse_depth: np.ndarray, known: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 BGR turbo rendering of inverse depth, normalised to its 2-98 percentiles (near = red)."""
    known = np.isfinite(inverse_depth) & (inverse_depth > 0) if known is None else known
    preview = np.zeros(inverse_depth.shape + (3,), np.uint8)
    if not known.any():
        return preview
    low, high = np.percentile(inverse_depth[known], [2, 98])
    gain = 255.0 / max(high - low, 1e-12)
    # codes 0-255 over [low, high], rounded and saturated by OpenCV (clamped at low first: it takes magnitudes)
    codes = cv2.convertScaleAbs(cv2.max(inverse_depth, float(low)), alpha=gain, beta=-gain * low)
    cv2.copyTo(cv2.applyColorMap(codes, cv2.COLORMAP_TURBO), known.view(np.uint8), preview)
    return preview


def write_depth(out: Path, inverse_depth: np.ndarray, confidence: np.ndarray | None = None, reliable: bool = True,
                warnings: Sequence[str] = (), notes: Sequence[str] = ()) -> None:
    """Write depth.npy, depth.png + depth.json, depth_preview.png (and confidence.npy) into ``out``.

    Args:
        inverse_depth: (H, W) inverse z-depth of the reference view, gauge of cameras.json.
        confidence: (H, W) float in [0, 1], or None.
        reliable: False where the depth cannot be trusted; depth.json records it with ``warnings`` (why)
            and ``notes`` (e.g. frames left out).
    """
    depth = depth_from_inverse_depth(inverse_depth)
    np.save(out / "depth.npy", depth)
    scale = float(depth.max()) / PNG_MAX if depth.max() > 0 else 1.0
    png = np.clip(np.round(depth / scale), 0, PNG_MAX).astype(np.uint16)
    write_png(out / "depth.png", png)
    write_json(out / "depth.json", {
        "scale": scale,
        "meaning": "depth = png_value * scale; 0 = unknown",
        "unit": "the gauge of cameras.json (reference camera = identity, median sparse depth = 1)",
        "reliable": reliable,
        "warnings": list(warnings),
        "notes": list(notes),
    })
    write_png(out / "depth_preview.png", inverse_depth_preview(inverse_depth, depth > 0))
    if confidence is not None:
        np.save(out / "confidence.npy", np.clip(confidence, 0.0, 1.0).astype(np.float32))


def read_depth_png(out: Path) -> np.ndarray:
    """The depth (H, W) float32 stored in depth.png and depth.json of ``out``."""
    scale = json.loads((out / "depth.json").read_text())["scale"]
    return cv2.imread(str(out / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) * scale


def write_point_cloud(path: Path, depth: np.ndarray, K: np.ndarray, colours: np.ndarray, keep: np.ndarray) -> int:
    """Write the reference view's dense points as a binary little-endian PLY (x, y, z float32; RGB uint8).

    Args:
        depth: (H, W) z-depth, 0 = unknown (skipped).
        K: (3, 3) intrinsics.
        colours: (H, W, 3) RGB, integer codes or float32 in [0, 1].
        keep: (H, W) bool, the pixels to write (with depth > 0).

    Returns:
        The number of points written. Coordinates are the reference camera's
        (x right, y down, z forward), the gauge of cameras.json.
    """
    written = keep & (depth > 0)
    z = depth[written].astype(np.float32)
    height, width = depth.shape
    x, y = np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32)[:, None]
    vertex = np.empty(len(z), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for name, (a, b, c) in zip("xy", np.linalg.inv(K).astype(np.float32)):  # z K^-1 [x, y, 1], in float32
        vertex[name] = (a * x + (b * y + c))[written] * z
    vertex["z"] = z  # K's last row is (0, 0, 1)
    rgb = to_codes(to_unit(colours[written]), 8)
    vertex["red"], vertex["green"], vertex["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment burstdepth: reference camera frame, gauge of cameras.json\n"
        f"element vertex {len(z)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as file:
        file.write(header.encode("ascii"))
        file.write(memoryview(vertex))  # no copy
    return len(z)


def encode_image(image: np.ndarray, bit_depth: int) -> np.ndarray:
    """Float RGB(A) in [0, 1] -> uint8/uint16 BGR(A) for cv2.imwrite."""
    return cv2.cvtColor(to_codes(image, bit_depth), cv2.COLOR_RGBA2BGRA if image.shape[-1] == 4 else cv2.COLOR_RGB2BGR)


def submit_aligned_frames(out: Path, aligned: AlignedBurst, pool: Executor) -> list[Future]:
    """Queue the writing of aligned/NNN.png (RGBA at the input's bit depth, alpha = validity; NNN = input index).

    PNG compression is most of the cost and zlib-ng releases the interpreter while it compresses, so the
    frames are written by ``pool``'s threads while the caller goes on; the futures raise what went wrong.
    """
    folder = out / "aligned"
    folder.mkdir(parents=True, exist_ok=True)

    def write_aligned(index: int) -> None:
        rgba = cv2.cvtColor(aligned.codes[index], cv2.COLOR_RGB2RGBA)
        rgba[..., 3] = aligned.frame_valid(index) * aligned.codes.dtype.type(aligned.peak)
        png.write_png(folder / f"{index:03d}.png", rgba)

    return [pool.submit(write_aligned, index) for index in range(aligned.n_frames)]


def write_photographs(out: Path, denoised: np.ndarray, fused: np.ndarray, bit_depth: int) -> None:
    """Write denoised.png and fused.png, (H, W, 3) in [0, 1], at the input's bit depth (8 or 16)."""
    write_image(out / "denoised.png", denoised, bit_depth)
    write_image(out / "fused.png", fused, bit_depth)
