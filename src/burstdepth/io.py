"""Reading bursts and intrinsics, writing results.

Images are read with OpenCV, which applies EXIF orientation, and camera RAW
files with rawpy (LibRaw), which applies the RAW's orientation; intrinsics
refer to the images as oriented on screen. A file the decoder can read only in
part (a truncated or corrupt JPEG, which libjpeg fills with grey) is refused,
and what the decoders print is kept off the terminal.
"""

import functools
import json
import logging
import math
import os
import sys
import tempfile
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .errors import BurstInputError
from .geometry.camera import intrinsics_matrix
from .types import GAMMA, Burst, Reconstruction, to_codes, to_unit

RAW_SUFFIXES = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", *RAW_SUFFIXES)
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".m4v")
DEFAULT_VIDEO_FRAMES = 30  # a burst is 10-30 frames; a clip's first ones are used
MIN_FRAMES = 3
_INTRINSICS_KEYS = ("fx", "fy", "cx", "cy")
DEFAULT_HORIZONTAL_FOV_DEG = 60.0  # assumed when neither intrinsics nor EXIF focal length are given
FILM_DIAGONAL_MM = 43.27  # the 35 mm equivalent focal length is defined on this diagonal
FOCAL_RANGE = (0.1, 20.0)  # plausible focal lengths, times the image width
# what libjpeg prints when it fills a damaged file with grey (or guesses at it) instead of failing
_CORRUPTION_MESSAGES = ("Premature end of JPEG file", "Corrupt JPEG data", "Invalid JPEG file structure")


def list_frame_files(frames: Sequence[str | Path]) -> tuple[list[Path], list[str]]:
    """The frame files a user named: one folder (its images, sorted by name; hidden files such as macOS's
    ``._name`` skipped) or files; and notes on what was skipped.

    Raises:
        BurstInputError: a path does not exist, or the folder holds no images.
    """
    paths = [Path(p) for p in frames]
    if not paths:
        raise BurstInputError("no frames given")
    if len(paths) == 1 and paths[0].is_dir():
        folder = paths[0]
        images = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        hidden = [p.name for p in images if p.name.startswith(".")]
        files = [p for p in images if not p.name.startswith(".")]
        if not files:
            raise BurstInputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in folder {folder}")
        notes = [f"skipped {len(hidden)} hidden file{'s' if len(hidden) > 1 else ''} in {folder} "
                 f"({', '.join(hidden[:3])}{', ...' if len(hidden) > 3 else ''})"] if hidden else []
        return files, notes
    for p in paths:
        if p.is_dir():
            raise BurstInputError(f"{p} is a folder: give either one folder or a list of image files")
        if not p.exists():
            raise BurstInputError(f"frame file not found: {p}")
    return paths, []


@contextmanager
def _decoder_messages() -> Iterator[list[str]]:
    """Keep what C decoders (libjpeg, libpng, libtiff, FFmpeg) print on the process's stderr off the terminal;
    the list yielded holds its lines once the block ends."""
    sys.stderr.flush()
    saved = os.dup(2)
    messages: list[str] = []
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield messages
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            messages.extend(sink.read().decode(errors="replace").splitlines())


def _is_truncated_jpeg(path: Path) -> bool:
    """Whether a JPEG file ends before its image does: no end-of-image marker after its first scan.

    The segments before the scan are stepped over by their lengths (an EXIF thumbnail, with markers of its own,
    sits inside one); inside the entropy-coded scan a 0xFF byte is always followed by 0x00 or a restart marker,
    so 0xFF 0xD9 there is the end of the image.
    """
    with open(path, "rb") as file:
        if file.read(2) != b"\xff\xd8":
            return False  # not a JPEG: the decoder says what it is
        file.seek(0)
        data = file.read()
    position = 2
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            return True  # the segment structure is broken
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte
            position += 1
            continue
        if marker == 0xDA:  # start of scan: the image's end follows somewhere after it
            return data.find(b"\xff\xd9", position + 2) < 0
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # markers without a length
            position += 2
            continue
        position += 2 + int.from_bytes(data[position + 2:position + 4], "big")
    return True


def read_raw(path: Path) -> np.ndarray:
    """A camera RAW file (DNG, CR2, NEF, ...) as (H, W, 3) uint16 RGB codes, gamma-encoded like the other inputs.

    LibRaw demosaics it to linear 16-bit with the camera's white balance,
    without auto-brightening and without its default "maximum adjustment"
    (which rescales a frame whose brightest pixel is within 75 % of the white
    level): both would change the exposure ratios of a bracket by a factor
    per frame. The result is encoded with the pipeline's
    assumed gamma (types.GAMMA), so that linearising it gives back the
    sensor's linear values.

    Raises:
        BurstInputError: the file is not a RAW file LibRaw can decode.
    """
    import rawpy

    try:
        with rawpy.imread(os.fspath(path)) as raw:
            linear = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True,
                                     adjust_maximum_thr=0.0)
    except (rawpy.LibRawError, OSError, ValueError) as exc:
        reason = exc.args[0] if exc.args else type(exc).__name__
        if isinstance(reason, bytes):  # LibRaw's messages arrive as bytes
            reason = reason.decode(errors="replace")
        raise BurstInputError(f"cannot read {path} as a camera RAW file: {reason}") from None
    return _gamma_encoding_table()[linear]


@functools.cache
def _gamma_encoding_table() -> np.ndarray:
    """(65536,) uint16: the gamma-encoded code (types.GAMMA) of every linear 16-bit code."""
    return to_codes((np.arange(65536) / 65535.0) ** (1.0 / GAMMA), 16)


def _read_pixels(path: Path) -> tuple[np.ndarray, int]:
    """One image as it is stored: (H, W, 3) RGB uint8 or uint16 codes, and its bit depth (8 or 16).

    Raises:
        BurstInputError: the file cannot be decoded as an 8- or 16-bit image or a camera RAW file.
    """
    if Path(path).suffix.lower() in RAW_SUFFIXES:
        return read_raw(path), 16
    if _is_truncated_jpeg(path):
        raise BurstInputError(f"{path} is truncated: the JPEG ends before its image does")
    image = cv2.imread(os.fspath(path), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    if image is None:
        raise BurstInputError(f"cannot read {path} as an image (PNG, JPEG or TIFF)")
    if image.dtype not in (np.uint8, np.uint16):
        raise BurstInputError(f"{path}: unsupported pixel type {image.dtype} (8- or 16-bit images only)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB), 8 * image.dtype.itemsize


def read_image(path: Path) -> tuple[np.ndarray, int]:
    """One image as float32 RGB in [0, 1] and its bit depth (8 or 16; 16 for RAW files).

    Grey images are expanded to three channels; alpha is dropped.

    Raises:
        BurstInputError: the file cannot be decoded as an 8- or 16-bit image or a camera RAW file.
    """
    with _decoder_messages() as messages:
        pixels, bit_depth = _read_pixels(path)
    _refuse_corrupt(messages, [Path(path)])
    return to_unit(pixels), bit_depth


def _refuse_corrupt(messages: list[str], files: Sequence[Path]) -> None:
    """Raise BurstInputError naming the file whose decoding made libjpeg report damage in ``messages`` (the
    files decoded again one by one to find it)."""
    if not any(line.startswith(_CORRUPTION_MESSAGES) for line in messages):
        return
    for path in files:
        with _decoder_messages() as own:
            _read_pixels(path)
        damage = [line for line in own if line.startswith(_CORRUPTION_MESSAGES)]
        if damage:
            raise BurstInputError(f"{path} is corrupt: {damage[0].strip()}")
    raise BurstInputError(f"a frame is corrupt: {next(line for line in messages if line.startswith(_CORRUPTION_MESSAGES))}")


def _read_pixels_and_exif(path: Path) -> tuple[np.ndarray, int, dict[str, float]]:
    """_read_pixels and _exif_numbers of one file."""
    return *_read_pixels(path), _exif_numbers(path)


def _read_frames(files: Sequence[Path]) -> tuple[np.ndarray, int, list[dict[str, float]]]:
    """All frames as they are stored, in one preallocated (F, H, W, 3) uint8 or uint16 array, their bit depth and
    each file's EXIF numbers (_exif_numbers).

    Two files are read at a time: OpenCV releases the interpreter while it decodes one, and the EXIF of the other
    is parsed meanwhile (exifread, in Python, walks every chunk of a PNG).

    Raises:
        BurstInputError: a file cannot be read, or it differs in size or bit depth from the first.
    """
    with _decoder_messages() as messages, ThreadPoolExecutor(max_workers=2) as pool:
        decoded = pool.map(_read_pixels_and_exif, files)
        first, bit_depth, first_exif = next(decoded)
        images = np.empty((len(files), *first.shape), first.dtype)
        images[0] = first
        exif = [first_exif]
        for i, (path, (pixels, _, numbers)) in enumerate(zip(files[1:], decoded), start=1):
            if pixels.shape != first.shape:
                turned = " (turned by its EXIF orientation?)" if pixels.shape[:2] == first.shape[1::-1] else ""
                raise BurstInputError(f"frames differ in size: {files[0].name} is {first.shape[1]}x{first.shape[0]}, "
                                      f"{path.name} is {pixels.shape[1]}x{pixels.shape[0]}{turned}")
            if pixels.dtype != first.dtype:
                raise BurstInputError(f"frames mix 8-bit and 16-bit files: {files[0].name} and {path.name}")
            images[i] = pixels
            exif.append(numbers)
    _refuse_corrupt(messages, files)
    return images, bit_depth, exif


def read_intrinsics(path: str | Path) -> tuple[np.ndarray, tuple[int, int] | None]:
    """The (3, 3) calibration matrix from a JSON file ``{"fx", "fy", "cx", "cy"}`` (pixels), and the image size
    (width, height) the file states it is for, if it has "width" and "height" (load_burst checks it).

    Other keys are ignored.

    Raises:
        BurstInputError: the file is missing or not JSON; a key is missing; a value is not a finite number
            (true and false are not numbers), a focal length not positive, a size not a positive whole number.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise BurstInputError(f"intrinsics file not found: {path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BurstInputError(f"cannot read intrinsics file {path}: {exc}") from None
    except RecursionError:
        raise BurstInputError(f"cannot read intrinsics file {path}: nested too deeply") from None
    if not isinstance(data, dict):
        raise BurstInputError(f"intrinsics file {path} must hold a JSON object with keys fx, fy, cx, cy")
    missing = [key for key in _INTRINSICS_KEYS if key not in data]
    if missing:
        raise BurstInputError(f"intrinsics file {path} lacks {', '.join(missing)} (needs fx, fy, cx, cy)")
    values = [data[key] for key in _INTRINSICS_KEYS]
    if not all(_is_finite_number(v) for v in values):
        raise BurstInputError(f"intrinsics file {path}: fx, fy, cx, cy must be finite numbers, got "
                              + ", ".join(json.dumps(v) for v in values))
    fx, fy, cx, cy = (float(v) for v in values)
    if not (fx > 0 and fy > 0):
        raise BurstInputError(f"intrinsics file {path}: the focal lengths fx, fy must be positive, got {fx:g}, {fy:g}")
    size = None
    if "width" in data or "height" in data:
        size = (data.get("width"), data.get("height"))
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size):
            raise BurstInputError(f"intrinsics file {path}: width and height must be positive whole numbers, got "
                                  + ", ".join(json.dumps(v) for v in size))
    return intrinsics_matrix(fx, fy, cx, cy), size


def _is_finite_number(value) -> bool:
    """Whether a JSON value is a number (not true or false) that a float holds finitely."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:  # an integer beyond any float
        return False


def load_intrinsics(path: str | Path) -> np.ndarray:
    """The (3, 3) calibration matrix of a JSON file ``{"fx", "fy", "cx", "cy"}`` (see :func:`read_intrinsics`)."""
    return read_intrinsics(path)[0]


def check_intrinsics(K: np.ndarray, size: tuple[int, int], stated_size: tuple[int, int] | None = None) -> None:
    """Raise BurstInputError unless K (3, 3) fits images of ``size`` (width, height), px: focal lengths within
    FOCAL_RANGE times the width, the principal point inside the image, and the size the intrinsics state (if
    any) equal to the images'."""
    width, height = size
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise BurstInputError(f"the intrinsics must be a finite 3x3 matrix, got shape {K.shape}")
    if stated_size is not None and tuple(stated_size) != (width, height):
        raise BurstInputError(f"the intrinsics are for {stated_size[0]}x{stated_size[1]} images, the frames are "
                              f"{width}x{height}")
    low, high = FOCAL_RANGE[0] * width, FOCAL_RANGE[1] * width
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (low <= fx <= high and low <= fy <= high):
        raise BurstInputError(f"implausible focal length fx {fx:g}, fy {fy:g} px for {width} px wide frames "
                              f"(expected {low:g} to {high:g} px)")
    if not (0 <= cx <= width - 1 and 0 <= cy <= height - 1):
        raise BurstInputError(f"the principal point ({cx:g}, {cy:g}) lies outside the {width}x{height} frames")


def _exif_numbers(path: Path) -> dict[str, float]:
    """EXIF numbers of an image file: "focal_35mm" (mm) and "exposure_time" (s), where present and sane."""
    import exifread

    logging.getLogger("exifread").setLevel(logging.ERROR)  # it logs a warning for every file without EXIF

    try:
        with open(path, "rb") as file:
            tags = exifread.process_file(file, details=False, stop_tag="FocalLengthIn35mmFilm")
    except Exception:  # exifread raises assorted errors on malformed EXIF; EXIF is optional
        return {}
    numbers = {}
    for name, key, low, high in (("focal_35mm", "FocalLengthIn35mmFilm", 4.0, 2000.0),
                                 ("exposure_time", "ExposureTime", 1e-6, 3600.0)):
        tag = tags.get(f"EXIF {key}", tags.get(f"Image {key}"))  # "Image": in IFD0, as DNG files may store it
        try:
            value = float(tag.values[0]) if tag is not None else None
        except (TypeError, ValueError, IndexError, ZeroDivisionError):
            value = None
        if value is not None and low <= value <= high:
            numbers[name] = value
    return numbers


def focal_35mm_from_exif(path: Path) -> float | None:
    """The EXIF 35 mm equivalent focal length of an image file in millimetres, or None when absent or absurd."""
    return _exif_numbers(path).get("focal_35mm")


def exposure_time_from_exif(path: Path) -> float | None:
    """The EXIF exposure time of an image file in seconds, or None when absent or absurd."""
    return _exif_numbers(path).get("exposure_time")


def guess_intrinsics(width: int, height: int, focal_35mm: float | None, source_name: str) -> tuple[np.ndarray, str]:
    """Intrinsics without a calibration: from a 35 mm equivalent focal length (EXIF), else a default field of view.

    Args:
        width, height: image size, pixels.
        focal_35mm: the 35 mm equivalent focal length in mm, or None.
        source_name: the file it was read from, for the sentence.

    Returns:
        K (3, 3) with the principal point at the image centre, and a sentence
        saying where the focal length came from.
    """
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    if focal_35mm is not None:
        f = focal_35mm * float(np.hypot(width, height)) / FILM_DIAGONAL_MM
        source = f"focal length {f:.1f} px from the EXIF 35 mm equivalent ({focal_35mm:g} mm) of {source_name}"
    else:
        f = (width / 2.0) / np.tan(np.radians(DEFAULT_HORIZONTAL_FOV_DEG) / 2.0)
        source = (f"no intrinsics and no EXIF focal length: assuming a {DEFAULT_HORIZONTAL_FOV_DEG:g} degree "
                  f"horizontal field of view (focal length {f:.1f} px); pass --intrinsics for metric accuracy")
    return intrinsics_matrix(f, f, cx, cy), source


def read_video(path: Path, max_frames: int = DEFAULT_VIDEO_FRAMES, every: int = 1) -> list[np.ndarray]:
    """Frames 0, every, 2 every, ... of a video file (at most ``max_frames``), (H, W, 3) uint8 RGB.

    Raises:
        BurstInputError: the file cannot be opened or decoded.
    """
    if max_frames < 1 or every < 1:
        raise BurstInputError(f"--frames and --every must be at least 1 (got {max_frames} and {every})")
    with _decoder_messages():
        capture = cv2.VideoCapture(os.fspath(path))
        if not capture.isOpened():
            raise BurstInputError(f"cannot open {path} as a video")
        frames = []
        index = 0
        try:
            while len(frames) < max_frames:
                ok, image = capture.read()
                if not ok:
                    break
                if index % every == 0:
                    frames.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
                index += 1
        finally:
            capture.release()
    if not frames:
        raise BurstInputError(f"no frame could be decoded from the video {path}")
    return frames


def load_burst(
    frames: Sequence[str | Path], K: np.ndarray | None, reference: int = 0,
    video_frames: int = DEFAULT_VIDEO_FRAMES, video_every: int = 1, intrinsics_size: tuple[int, int] | None = None,
) -> Burst:
    """Read a burst: one folder of images (sorted by file name), a list of image files, or one video file.

    The frames keep the files' codes (``Burst.images`` uint8 or uint16; camera RAW files: 16 bit).

    Args:
        frames: a folder, image files in capture order, or a video (.avi, .mp4, .mov, .mkv, .m4v).
        K: (3, 3) calibration matrix of the images, pixels (checked by :func:`check_intrinsics`); None: guessed
            (see :func:`guess_intrinsics` from the first file's EXIF), and ``Burst.intrinsics_source`` says how.
        video_frames, video_every: from a video, read frames 0, every, 2 every, ... up to this many.
        reference: index of the reference frame in that order.
        intrinsics_size: (width, height) that K's file states it is for (:func:`read_intrinsics`), or None.

    Raises:
        BurstInputError: too few frames, unreadable, truncated or corrupt files, frames of different sizes
            or bit depths, a reference index out of range, implausible intrinsics.
    """
    if len(frames) == 1 and Path(frames[0]).suffix.lower() in VIDEO_SUFFIXES and Path(frames[0]).is_file():
        video = Path(frames[0])
        decoded = read_video(video, video_frames, video_every)
        names = [f"{video.name}#{i * video_every}" for i in range(len(decoded))]
        images, bit_depth, first_file, exif = np.stack(decoded), 8, video, [{}]
        files, notes = [Path(name) for name in names], []
    else:
        files, notes = list_frame_files(frames)
        images, bit_depth, first_file, exif = None, None, files[0], None
    if len(files) < MIN_FRAMES:
        raise BurstInputError(f"a burst needs at least {MIN_FRAMES} frames, got {len(files)}")
    if not -len(files) <= reference < len(files):
        raise BurstInputError(f"reference frame {reference} is out of range: the burst has {len(files)} frames")
    if images is None:
        images, bit_depth, exif = _read_frames(files)
    first_shape = images[0].shape  # every frame's (_read_frames checks; a video's frames share one size)
    source = "given"
    if K is None:
        K, source = guess_intrinsics(first_shape[1], first_shape[0], exif[0].get("focal_35mm"), first_file.name)
    else:
        check_intrinsics(K, (first_shape[1], first_shape[0]), intrinsics_size)
    times = [numbers.get("exposure_time") for numbers in exif]
    exposure_times = tuple(times) if all(t is not None for t in times) else None
    return Burst(
        images=images,
        K=np.asarray(K, dtype=np.float64),
        files=tuple(p.name for p in files),
        reference=reference % len(files),
        bit_depth=bit_depth,
        intrinsics_source=source,
        exposure_times_s=exposure_times,
        notes=tuple(notes),
    )


def cameras_json(burst: Burst, reconstruction: Reconstruction, distortion: tuple[float, float] = (0.0, 0.0),
                 notes: Sequence[str] = (), cameras_refined: int = 0) -> dict:
    """The content of ``cameras.json``: frames in input order, ``R``, ``t`` = cam_from_world; the input
    frames' radial distortion when it was calibrated (K and the depth are then the pinhole view's); ``notes``
    on the frames (those left out); where the poses come from (``cameras_refined``: how many frames' poses the
    photometric refinement moved)."""
    width, height = burst.size
    lens = {}
    if any(distortion):
        lens = {"radial_distortion": {
            "k1": distortion[0], "k2": distortion[1],
            "model": "x_u = x_d (1 + k1 r_d^2 + k2 r_d^4), x_d = K^-1 p of an input frame's pixel p, r_d = |x_d|",
            "meaning": "K, depth and aligned frames are of the frames undistorted by this model",
        }}
    return {
        "width": width,
        "height": height,
        "K": burst.K.tolist(),
        **lens,
        "intrinsics_source": burst.intrinsics_source,
        "reference": burst.reference,
        "poses": "bundle adjustment of the tracks" if not cameras_refined else (
            f"bundle adjustment of the tracks, then {cameras_refined} frames refined on the tracks and every "
            "confident pixel of the photometric depth"),
        "frames": [
            {"file": name, "R": R.tolist(), "t": t.tolist()}
            for name, R, t in zip(burst.files, reconstruction.cam_from_world_R, reconstruction.cam_from_world_t)
        ],
        "sparse": {
            "points": reconstruction.n_points,
            "reprojection_rms_px": reconstruction.reprojection_rms_px,
        },
        "notes": list(notes),
    }


def write_json(path: Path, content: dict) -> None:
    """Write JSON atomically: a reader never sees a half-written file."""
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(content, indent=2))
    partial.replace(path)
