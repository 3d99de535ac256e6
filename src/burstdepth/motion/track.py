"""Feature tracking: Harris corners on the reference, pyramidal KLT to every frame.

Tracking runs on histogram-equalised 8-bit grey copies of the frames, so that
frames of different exposures look alike (the paper, Sec. 2.1); the copies are
used for nothing else.

**Beyond** the paper: a window-size consistency check. A KLT window that
straddles a depth edge sees two motions and follows a blend of them, which
looks like a rigid point at a wrong depth, and the bundle adjustment cannot
reject it. Such a track moves when the window shrinks; a track on one surface
does not (up to noise). Tracks whose median disagreement between the two window
sizes is well above the burst's typical disagreement are dropped.
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from ..errors import ReconstructionError
from ..types import Burst, Tracks

_MAX_CORNERS = 4000  # Harris corners detected on the reference
_DETECTION_BLUR_PX = 1.5  # Gaussian sigma applied before detection, so that noise makes no corners
_CORNER_QUALITY = 0.0005  # relative to the strongest corner response
_MIN_CORNER_DISTANCE_PX = 4.0
_BORDER_PX = 8  # no corners this close to the image border
_WINDOW_PX = 21  # KLT window side
_PYRAMID_LEVELS = 3  # KLT pyramid levels above the full resolution
_KLT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)  # at most 30 iterations, or a 0.01 px update
_MAX_FORWARD_BACKWARD_PX = 0.5  # forward-backward disagreement allowed
_MAX_WINDOW_DISAGREEMENT = 2.0  # consistency check: drop tracks above this many times the median disagreement ...
_MIN_WINDOW_DISAGREEMENT_PX = 0.1  # ... or above this, whichever is larger
_MIN_VISIBLE_FRACTION = 0.6  # keep tracks followed into at least this share of frames
_MIN_TRACKS = 50  # fewer surviving tracks: the burst has too little texture
MIN_TRACKS_PER_FRAME = 15  # fewer in a frame: it cannot be posed
# a reference without corners is called saturated or black, not textureless, when at least this share of its
# pixels is at or above _CLIPPED_HIGH or at or below _CLIPPED_LOW in every channel
_MOSTLY_CLIPPED = 0.5
_CLIPPED_HIGH, _CLIPPED_LOW = 254.5 / 255, 0.5 / 255
_THREADS = 2  # frames tracked concurrently (OpenCV releases the GIL)
EQUALIZATIONS = ("global", "clahe")


@dataclass(frozen=True)
class TrackConfig:
    equalization: Literal["global", "clahe"] = "global"  # histogram equalisation of the tracking copies
    consistency_window_px: int = 11  # second, smaller KLT window of the consistency check (0: no check)

    def __post_init__(self):
        if self.equalization not in EQUALIZATIONS:
            raise ValueError(f"unknown equalization {self.equalization!r}: use 'global' or 'clahe'")
        if self.consistency_window_px != 0 and not 3 <= self.consistency_window_px < _WINDOW_PX:
            raise ValueError(f"the consistency check's KLT window must be 0 (no check) or 3 to {_WINDOW_PX - 1} px, "
                             f"got {self.consistency_window_px}")


def tracking_copy(image: np.ndarray, equalization: str) -> np.ndarray:
    """The 8-bit, histogram-equalised grey image that tracking uses.

    Args:
        image: (H, W, 3) float32 RGB in [0, 1].
        equalization: "global" (cv2.equalizeHist, as the paper) or "clahe".

    Returns:
        (H, W) uint8.
    """
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    grey_u8 = np.clip(grey * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if equalization == "global":
        return cv2.equalizeHist(grey_u8)
    if equalization == "clahe":
        return cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(grey_u8)
    raise ValueError(f"unknown equalization {equalization!r}: use 'global' or 'clahe'")


def equalized_frames(images: np.ndarray) -> np.ndarray:
    """Every frame with each colour channel histogram-equalised (cv2.equalizeHist on 8 bits).

    The paper fed its baselines such frames on bracketed input (Sec. 3.2): a
    monotone tone curve per frame that maps every exposure to a flat histogram.

    Args:
        images: (F, H, W, 3) float32 RGB in [0, 1].

    Returns:
        (F, H, W, 3) float32 in [0, 1].
    """
    equalized = np.empty_like(images, dtype=np.float32)
    for i, image in enumerate(images):
        image_u8 = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
        for channel in range(image.shape[-1]):
            equalized[i, ..., channel] = cv2.equalizeHist(np.ascontiguousarray(image_u8[..., channel])) / np.float32(255)
    return equalized


def detect_corners(grey: np.ndarray) -> np.ndarray:
    """Harris corners of the reference, (P, 2) float32 pixel positions.

    Detected on a blurred copy: at high ISO, noise alone makes Harris corners
    that cannot be tracked. (Any position is a valid track start; tracking
    itself uses the unblurred frames.)
    """
    height, width = grey.shape
    grey = cv2.GaussianBlur(grey, (0, 0), _DETECTION_BLUR_PX)
    mask = np.zeros_like(grey)
    b = _BORDER_PX
    mask[b : height - b, b : width - b] = 255
    corners = cv2.goodFeaturesToTrack(
        grey,
        maxCorners=_MAX_CORNERS,
        qualityLevel=_CORNER_QUALITY,
        minDistance=_MIN_CORNER_DISTANCE_PX,
        mask=mask,
        useHarrisDetector=True,
        k=0.04,
    )
    if corners is None:
        return np.zeros((0, 2), np.float32)
    return corners.reshape(-1, 2)


def track(burst: Burst, config: TrackConfig = TrackConfig()) -> Tracks:
    """Follow reference corners into every frame, with a forward-backward check.

    Each frame is tracked from the reference directly (no chaining, so no
    drift); motion in a hand-held burst is small.

    Raises:
        ReconstructionError: too few corners or surviving tracks (no texture). A frame into which few tracks
            survive is not an error here (see :func:`weak_frames`).
    """
    greys = [tracking_copy(burst.frame(i), config.equalization) for i in range(burst.n_frames)]
    ref = burst.reference
    corners = detect_corners(greys[ref])
    if len(corners) < _MIN_TRACKS:
        reference = burst.frame(ref)
        clipped = float(np.mean((reference.min(axis=-1) >= _CLIPPED_HIGH) | (reference.max(axis=-1) <= _CLIPPED_LOW)))
        why = (f"{100 * clipped:.0f} % of it is saturated or black; choose a better exposed --reference"
               if clipped >= _MOSTLY_CLIPPED else "the scene has too little texture to track")
        raise ReconstructionError(
            f"only {len(corners)} corners found in the reference frame {burst.files[ref]} (need {_MIN_TRACKS}): {why}"
        )

    start = corners.reshape(-1, 1, 2)
    height, width = greys[ref].shape

    def klt(source: np.ndarray, target: np.ndarray, points: np.ndarray, window_px: int, guess=None):
        """Pyramidal KLT: (P, 2) positions in ``target`` and (P,) success flags."""
        if len(points) == 0:
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        flags = 0 if guess is None else cv2.OPTFLOW_USE_INITIAL_FLOW
        found, ok, _ = cv2.calcOpticalFlowPyrLK(
            source, target, points, guess, winSize=(window_px, window_px),
            maxLevel=_PYRAMID_LEVELS, criteria=_KLT_CRITERIA, flags=flags,
        )
        return found.reshape(-1, 2), ok.ravel() == 1

    def follow(frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (P, 2), success (P,), and disagreement with the small window (P,) px.

        Each check follows only the corners that passed the ones before (KLT follows every point on its own).
        """
        forward, ok = klt(greys[ref], greys[frame], start, _WINDOW_PX)
        ok &= (forward[:, 0] >= 0) & (forward[:, 0] <= width - 1) & (forward[:, 1] >= 0) & (forward[:, 1] <= height - 1)
        checked = np.flatnonzero(ok)
        backward, ok_backward = klt(greys[frame], greys[ref], forward[checked].reshape(-1, 1, 2), _WINDOW_PX,
                                    start[checked].copy())
        ok[checked] = ok_backward & (np.linalg.norm(backward - corners[checked], axis=1) < _MAX_FORWARD_BACKWARD_PX)
        disagreement_px = np.full(len(corners), np.nan)
        if config.consistency_window_px:
            checked = np.flatnonzero(ok)
            small, ok_small = klt(greys[ref], greys[frame], start[checked], config.consistency_window_px,
                                  forward[checked].reshape(-1, 1, 2).copy())
            both = checked[ok_small]
            disagreement_px[both] = np.linalg.norm(small[ok_small] - forward[both], axis=1)
        return forward, ok, disagreement_px

    others = [i for i in range(burst.n_frames) if i != ref]
    with ThreadPoolExecutor(max_workers=_THREADS) as pool:
        results = dict(zip(others, pool.map(follow, others)))

    n_frames, n_corners = burst.n_frames, len(corners)
    xy = np.full((n_frames, n_corners, 2), np.nan)
    visible = np.zeros((n_frames, n_corners), bool)
    disagreement_px = np.full((n_frames, n_corners), np.nan)
    xy[ref], visible[ref] = corners, True
    for frame, (positions, ok, disagreement) in results.items():
        xy[frame, ok] = positions[ok]
        visible[frame] = ok
        disagreement_px[frame] = disagreement

    keep = visible.sum(axis=0) >= max(2, _MIN_VISIBLE_FRACTION * n_frames)
    if config.consistency_window_px and keep.any():
        track_disagreement_px = _nan_median(disagreement_px[:, keep])
        threshold_px = max(_MIN_WINDOW_DISAGREEMENT_PX,
                           _MAX_WINDOW_DISAGREEMENT * float(np.nanmedian(track_disagreement_px)))
        keep[keep] = track_disagreement_px <= threshold_px
    if keep.sum() < _MIN_TRACKS:
        raise ReconstructionError(
            f"only {keep.sum()} of {n_corners} features could be tracked through the burst "
            f"(need {_MIN_TRACKS}): too little texture, too much blur, or frames of a different scene"
        )
    return Tracks(xy=xy[:, keep], visible=visible[:, keep], reference=ref)


def weak_frames(tracks: Tracks) -> list[int]:
    """The frames too few tracks were followed into for them to be posed (saturated, black, blurred or of
    another scene)."""
    return [int(i) for i in np.flatnonzero(tracks.visible.sum(axis=1) < MIN_TRACKS_PER_FRAME)]


def _nan_median(values: np.ndarray) -> np.ndarray:
    """Median over axis 0 ignoring NaN; +inf for columns that are all NaN. (F, P) -> (P,)."""
    counts = np.sum(~np.isnan(values), axis=0)
    filled = np.where(np.isnan(values), np.inf, values)
    ordered = np.sort(filled, axis=0)
    lower = ordered[np.maximum((counts - 1) // 2, 0), np.arange(values.shape[1])]
    upper = ordered[np.maximum(counts // 2, 0), np.arange(values.shape[1])]
    return np.where(counts > 0, 0.5 * (lower + upper), np.inf)
