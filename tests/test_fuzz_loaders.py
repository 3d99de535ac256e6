"""Property-based fuzzing of the loaders: whatever the bytes, a loader returns a sane value or raises
BurstInputError, never another exception."""

import json
import math
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from burstdepth.errors import BurstInputError
from burstdepth.io import load_burst, read_image, read_intrinsics, read_video

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def _pattern(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (24, 32, 3), dtype=np.uint8)


VALID = {suffix: cv2.imencode(suffix, _pattern())[1].tobytes() for suffix in (".png", ".jpg", ".tif")}


def _video_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "clip.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (32, 24))
        for seed in range(4):
            writer.write(_pattern(seed))
        writer.release()
        return path.read_bytes()


VIDEO = _video_bytes()


def _mutated(valid: bytes) -> st.SearchStrategy[bytes]:
    """A valid file cut short, with bytes overwritten, or both."""
    cut = st.integers(0, len(valid)).map(lambda n: valid[:n])

    def overwrite(data: bytes, at: int, junk: bytes) -> bytes:
        at = min(at, len(data))
        return data[:at] + junk + data[at + len(junk):]

    flipped = st.builds(overwrite, st.just(valid), st.integers(0, len(valid)), st.binary(min_size=1, max_size=64))
    return st.one_of(cut, flipped, st.builds(overwrite, cut, st.integers(0, len(valid)), st.binary(max_size=16)))


def _write(data: bytes, suffix: str) -> Path:
    folder = Path(tempfile.mkdtemp())
    path = folder / f"frame{suffix}"
    path.write_bytes(data)
    return path


def _assert_image(image: np.ndarray, bit_depth: int) -> None:
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.float32
    assert bit_depth in (8, 16) and np.isfinite(image).all() and 0 <= image.min() and image.max() <= 1


@pytest.mark.parametrize("suffix", sorted(VALID))
@FUZZ
@given(data=st.data())
def test_image_loader_on_random_and_damaged_bytes(suffix, data):
    content = data.draw(st.one_of(st.binary(max_size=2048), _mutated(VALID[suffix])))
    try:
        image, bit_depth = read_image(_write(content, suffix))
    except BurstInputError:
        return
    _assert_image(image, bit_depth)


@FUZZ
@given(content=st.one_of(st.binary(max_size=4096), _mutated(VIDEO)), suffix=st.sampled_from([".avi", ".mp4"]))
def test_video_loader_on_random_and_damaged_bytes(content, suffix):
    try:
        frames = read_video(_write(content, suffix))
    except BurstInputError:
        return
    assert frames and all(frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8 for frame in frames)


_NUMBERS = st.one_of(st.integers(), st.integers(-10**400, 10**400), st.floats(allow_nan=True, allow_infinity=True), st.booleans())
_JSON = st.recursive(
    st.one_of(st.none(), _NUMBERS, st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.sampled_from(["fx", "fy", "cx", "cy", "width", "height", "k"]), inner,
                                            max_size=7)),
    max_leaves=12,
)
_INTRINSICS = st.fixed_dictionaries({key: _NUMBERS for key in ("fx", "fy", "cx", "cy")},
                                    optional={"width": _NUMBERS, "height": _NUMBERS})


@FUZZ
@given(content=st.one_of(_JSON.map(json.dumps), _INTRINSICS.map(json.dumps), st.binary(max_size=256)))
def test_intrinsics_loader_on_random_json_and_bytes(content):
    path = _write(content if isinstance(content, bytes) else content.encode(), ".json")
    try:
        K, size = read_intrinsics(path)
    except BurstInputError:
        return
    assert K.shape == (3, 3) and np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0
    assert size is None or all(isinstance(v, int) and v > 0 for v in size)
    values = json.loads(content)
    assert all(not isinstance(values[key], bool) and math.isfinite(values[key]) for key in ("fx", "fy", "cx", "cy"))


@settings(max_examples=25, deadline=None, derandomize=True)
@given(content=_mutated(VALID[".jpg"]), intrinsics=_INTRINSICS)
def test_a_burst_with_one_damaged_frame_and_random_intrinsics(content, intrinsics):
    folder = Path(tempfile.mkdtemp())
    for i in range(3):
        (folder / f"{i:03d}.jpg").write_bytes(VALID[".jpg"] if i != 1 else content)
    (folder / "K.json").write_text(json.dumps(intrinsics))
    try:
        K, size = read_intrinsics(folder / "K.json")
        burst = load_burst([folder], K, intrinsics_size=size)
    except BurstInputError:
        return
    assert burst.n_frames == 3 and burst.images.shape == (3, 24, 32, 3)
