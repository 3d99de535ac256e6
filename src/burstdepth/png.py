"""A fast lossless PNG writer: every row filtered by its left neighbour (NumPy), Huffman-coded by zlib-ng.

OpenCV's PNG writer compresses with the system's zlib, whose entropy coder is most of the time spent writing
a large frame; zlib-ng's is faster at the same file size (docs/findings.md). The file is written a band of rows
at a time, one IDAT chunk a band, so that no full-size copy of the image is made; zlib-ng releases the
interpreter while it codes, so several images can be written at once on threads.
"""

import struct
from pathlib import Path

import numpy as np
from zlib_ng import zlib_ng

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOUR_TYPES = {1: 0, 3: 2, 4: 6}  # channels -> PNG colour type: grey, RGB, RGBA
_SUB_FILTER = 1  # each byte minus the byte one pixel to its left, modulo 256
_BAND_BYTES = 1 << 22  # rows filtered and coded at a time: about this many bytes of samples


def _chunk(kind: bytes, data: bytes) -> bytes:
    """One PNG chunk: length, type, data, CRC of type and data."""
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib_ng.crc32(data, zlib_ng.crc32(kind)))


def _sub_filtered(samples: np.ndarray) -> np.ndarray:
    """(h, W, B) sample bytes (B bytes a pixel) -> (h, 1 + W * B) filtered rows, each led by its filter type."""
    height, width, pixel_bytes = samples.shape
    rows = np.empty((height, 1 + width * pixel_bytes), np.uint8)
    rows[:, 0] = _SUB_FILTER
    filtered = rows[:, 1:].reshape(height, width, pixel_bytes)  # a view: its last axis is contiguous
    filtered[:, 0] = samples[:, 0]
    np.subtract(samples[:, 1:], samples[:, :-1], out=filtered[:, 1:])  # uint8: wraps modulo 256
    return rows


def write_png(path: Path, image: np.ndarray) -> None:
    """Write (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA uint8/uint16 codes as a PNG of that bit depth.

    Raises:
        OSError: the file cannot be written.
        ValueError: the image is not one of those shapes and types.
    """
    samples = image if image.ndim == 3 else image[..., None]
    height, width, channels = samples.shape
    if channels not in _COLOUR_TYPES or image.dtype not in (np.uint8, np.uint16) or height == 0 or width == 0:
        raise ValueError(f"cannot write a PNG of shape {image.shape} and type {image.dtype}")
    bit_depth = 8 * image.dtype.itemsize
    header = struct.pack(">IIBBBBB", width, height, bit_depth, _COLOUR_TYPES[channels], 0, 0, 0)
    band_rows = max(1, _BAND_BYTES // (width * channels * image.dtype.itemsize))
    coder = zlib_ng.compressobj(1, zlib_ng.DEFLATED, 15, 9, zlib_ng.Z_HUFFMAN_ONLY)
    with open(path, "wb") as file:
        file.write(_SIGNATURE + _chunk(b"IHDR", header))
        for top in range(0, height, band_rows):
            band = samples[top:top + band_rows]
            if bit_depth == 16:  # PNG's samples are big-endian
                band = np.ascontiguousarray(band, ">u2").view(np.uint8)
            coded = coder.compress(_sub_filtered(band))
            if coded:
                file.write(_chunk(b"IDAT", coded))
        file.write(_chunk(b"IDAT", coder.flush()) + _chunk(b"IEND", b""))
