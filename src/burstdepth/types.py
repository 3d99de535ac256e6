"""The artifacts passed from stage to stage.

Letters used in shapes throughout: F frames, P points (tracks), H, W, C.
Poses are ``cam_from_world``: ``X_cam = R @ X_world + t``; world is the
reference camera frame.
"""

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

GAMMA = 2.2  # the assumed response curve: gamma-encoded values are linear light ** (1 / GAMMA), close to sRGB
CLIP_LEVEL = 0.02  # a gamma-encoded channel within this of 0 or 1 is clipped (image units)
CHI2_MEDIAN = 0.4549  # median of a chi-square variable of one degree of freedom (its mean is 1): robust variances
# the network's input normalisations (nets.model.normalise_input; weights files say which they need), named here so
# that the command line lists them without importing torch
INPUT_NORMALISATIONS = ("per_image", "imagenet")


def to_unit(image: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Gamma-encoded pixels as float32 in [0, 1]: uint8/uint16 codes divided by their peak, float32 as it is.

    Args:
        image: any shape, uint8, uint16 or float32.
        out: float32 array of the same shape to write into, or None (a new one; float32 input is returned
            itself).
    """
    if image.dtype == np.float32:
        if out is None:
            return image
        out[...] = image
        return out
    return np.multiply(image, np.float32(1.0 / np.iinfo(image.dtype).max), out=out, dtype=np.float32,
                       casting="unsafe")


def to_codes(image: np.ndarray, bit_depth: int) -> np.ndarray:
    """Float values in [0, 1] (clipped) -> uint8 (bit_depth 8) or uint16 (16) codes, rounded; any shape."""
    peak, dtype = (255, np.uint8) if bit_depth == 8 else (65535, np.uint16)
    scaled = np.clip(image, 0.0, 1.0) * np.float32(peak)
    return np.rint(scaled, out=scaled).astype(dtype)


@dataclass(frozen=True)
class Burst:
    """A burst of frames of one scene and the camera's intrinsics.

    Attributes:
        images: (F, H, W, 3) RGB, gamma-encoded as stored in the files: float32 in [0, 1], or the files'
            own uint8/uint16 codes (``code / peak``; see :meth:`frame`), which load_burst keeps (a quarter
            of the memory: 1 GB instead of 4 for 28 frames of 12 megapixels).
        K: (3, 3) float64 calibration matrix, pixels.
        files: F file names (no folder), in input order.
        reference: index of the reference frame.
        bit_depth: 8 or 16, the bit depth of the input files.
        intrinsics_source: "given", or a sentence saying how K was guessed.
        exposure_times_s: F EXIF exposure times in seconds, or None unless every frame has one.
        notes: sentences for the user about how the burst was read (files skipped), empty when there are none.
    """

    images: np.ndarray
    K: np.ndarray
    files: tuple[str, ...]
    reference: int = 0
    bit_depth: int = 8
    intrinsics_source: str = "given"
    exposure_times_s: tuple[float, ...] | None = None
    notes: tuple[str, ...] = ()

    @property
    def n_frames(self) -> int:
        return self.images.shape[0]

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.images.shape[2], self.images.shape[1]

    def frame(self, i: int) -> np.ndarray:
        """Frame i, (H, W, 3) float32 RGB in [0, 1]."""
        return to_unit(self.images[i])

    def select(self, frames: Sequence[int]) -> "Burst":
        """The burst of some of its frames (indices in capture order, the reference among them)."""
        frames = list(frames)
        if frames == list(range(self.n_frames)):
            return self
        times = None if self.exposure_times_s is None else tuple(self.exposure_times_s[i] for i in frames)
        return replace(self, images=self.images[frames], files=tuple(self.files[i] for i in frames),
                       reference=frames.index(self.reference), exposure_times_s=times)

    def as_float(self) -> "Burst":
        """The burst with its images as float32 in [0, 1] (itself when they are already)."""
        if self.images.dtype == np.float32:
            return self
        return replace(self, images=to_unit(self.images))


@dataclass(frozen=True)
class Tracks:
    """Feature tracks from the reference frame to every frame.

    Attributes:
        xy: (F, P, 2) float64 pixel positions of each track in each frame; NaN where lost.
            Row ``reference`` holds the detected corners themselves.
        visible: (F, P) bool, True where the track was followed into that frame.
        reference: index of the reference frame.
    """

    xy: np.ndarray
    visible: np.ndarray
    reference: int

    @property
    def n_points(self) -> int:
        return self.xy.shape[1]

    def save(self, path: str | Path) -> None:
        np.savez_compressed(path, xy=self.xy, visible=self.visible, reference=self.reference)

    @classmethod
    def load(cls, path: str | Path) -> "Tracks":
        with np.load(path) as data:
            return cls(data["xy"], data["visible"], int(data["reference"]))


@dataclass(frozen=True)
class Reconstruction:
    """Camera motion and sparse structure from the bundle adjustment.

    Gauge: the reference camera is the identity and the median sparse depth is 1.

    Attributes:
        cam_from_world_R: (F, 3, 3) float64 rotations.
        cam_from_world_t: (F, 3) float64 translations, in the gauge's unit of length.
        track_indices: (P,) int64 index of each kept track in the :class:`Tracks` it came from.
        reference_xy: (P, 2) float64 reference-frame pixel positions of the kept tracks, as refined
            by the bundle adjustment (the detected corners plus the estimated offsets).
        inverse_depth: (P,) float64 inverse z-depths of those tracks in the reference frame.
        inliers: (F, P) bool observations the final solve used (reference row all True).
        reprojection_rms_px: RMS of the inlier reprojection errors in the non-reference
            frames, pixels (the 2-D error norm).
        reference: index of the reference frame.
    """

    cam_from_world_R: np.ndarray
    cam_from_world_t: np.ndarray
    track_indices: np.ndarray
    reference_xy: np.ndarray
    inverse_depth: np.ndarray
    inliers: np.ndarray
    reprojection_rms_px: float
    reference: int

    @property
    def n_points(self) -> int:
        return self.inverse_depth.shape[0]

    def save(self, path: str | Path) -> None:
        np.savez_compressed(
            path,
            cam_from_world_R=self.cam_from_world_R,
            cam_from_world_t=self.cam_from_world_t,
            track_indices=self.track_indices,
            reference_xy=self.reference_xy,
            inverse_depth=self.inverse_depth,
            inliers=self.inliers,
            reprojection_rms_px=self.reprojection_rms_px,
            reference=self.reference,
        )

    @classmethod
    def load(cls, path: str | Path) -> "Reconstruction":
        with np.load(path) as data:
            return cls(
                data["cam_from_world_R"],
                data["cam_from_world_t"],
                data["track_indices"],
                data["reference_xy"],
                data["inverse_depth"],
                data["inliers"],
                float(data["reprojection_rms_px"]),
                int(data["reference"]),
            )


@dataclass(frozen=True)
class SparseDepth:
    """Sparse inverse depths in the reference view.

    Attributes:
        xy: (P, 2) float64 reference pixel positions (grid samples: the grid pixel plus the fitted offset).
        inverse_depth: (P,) float64 inverse z-depths, in the gauge of the reconstruction.
        rms_px: (P,) float64 RMS residual of the fit over the frames used, pixels (0 for tracks).
    """

    xy: np.ndarray
    inverse_depth: np.ndarray
    rms_px: np.ndarray
