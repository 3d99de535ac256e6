"""Pictures and line-chart helpers shared by the benchmarks, drawn with OpenCV."""

import cv2
import numpy as np


def picture_row(tiles: list[np.ndarray], width_px: int = 320) -> np.ndarray:
    """(h, n width_px, 3) uint8 BGR: (H, W, 3) uint8 BGR tiles side by side, each area-resized to ``width_px``
    wide (its aspect kept)."""
    resized = []
    for tile in tiles:
        height, width = tile.shape[:2]
        resized.append(cv2.resize(tile, (width_px, round(width_px * height / width)), interpolation=cv2.INTER_AREA))
    return np.hstack(resized)


def nice_ticks(low: float, high: float, count: int = 6) -> np.ndarray:
    """Round tick values (1, 2 or 5 times a power of ten apart) covering [low, high]."""
    raw = (high - low) / count
    magnitude = 10.0 ** np.floor(np.log10(raw))
    step = next(m * magnitude for m in (1.0, 2.0, 5.0, 10.0) if m * magnitude >= raw)
    return np.arange(np.ceil(low / step) * step, high + 1e-9 * (high - low), step)


def dashed_line(image: np.ndarray, start: tuple[int, int], end: tuple[int, int], colour, dash_px: int = 8) -> None:
    """A dashed straight line (drawn into ``image``)."""
    a, b = np.array(start, float), np.array(end, float)
    length = np.linalg.norm(b - a)
    for s in np.arange(0.0, length, 2 * dash_px):
        p = a + (b - a) * s / length
        q = a + (b - a) * min(s + dash_px, length) / length
        cv2.line(image, tuple(int(v) for v in np.round(p)), tuple(int(v) for v in np.round(q)), colour, 1, cv2.LINE_AA)
