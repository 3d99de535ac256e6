import json

import cv2
import numpy as np
import pytest

from burstdepth.errors import BurstInputError
from burstdepth.io import load_burst, load_intrinsics, read_image

K = np.array([[500.0, 0, 31.5], [0, 500.0, 23.5], [0, 0, 1]])


def _write_frames(folder, count, size=(64, 48), dtype=np.uint8, suffix=".png"):
    folder.mkdir(parents=True, exist_ok=True)
    peak = np.iinfo(dtype).max
    for i in range(count):
        image = np.full((size[1], size[0], 3), (i + 1) * peak // (count + 1), dtype)
        image[..., 0] = peak // 7  # a distinct red channel to check the BGR -> RGB order
        cv2.imwrite(str(folder / f"{i:03d}{suffix}"), image)
    return folder


def test_folder_is_read_in_name_order_as_rgb(tmp_path):
    folder = _write_frames(tmp_path / "frames", 4)
    (folder / "notes.txt").write_text("not a frame")
    burst = load_burst([folder], K, reference=2)
    assert burst.files == ("000.png", "001.png", "002.png", "003.png")
    assert burst.images.shape == (4, 48, 64, 3) and burst.images.dtype == np.uint8  # the files' own codes
    assert burst.reference == 2 and burst.bit_depth == 8
    assert burst.images[0, 0, 0, 2] == 255 // 7  # red was channel 0 in BGR: blue in RGB
    assert burst.frame(1)[0, 0, 0] == pytest.approx((2 * 255 // 5) / 255)
    floats = burst.as_float()
    assert floats.images.dtype == np.float32 and np.array_equal(floats.images[3], burst.frame(3))


def test_sixteen_bit_tiff_keeps_its_precision(tmp_path):
    folder = _write_frames(tmp_path / "frames", 3, dtype=np.uint16, suffix=".tif")
    burst = load_burst([folder], K)
    assert burst.bit_depth == 16 and burst.images.dtype == np.uint16
    assert burst.frame(0)[0, 0, 0] == pytest.approx((65535 // 4) / 65535, abs=1e-6)


def test_explicit_file_list_keeps_the_given_order(tmp_path):
    folder = _write_frames(tmp_path / "frames", 3)
    files = [folder / "002.png", folder / "000.png", folder / "001.png"]
    assert load_burst(files, K).files == ("002.png", "000.png", "001.png")


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d: [_write_frames(d / "f", 2)], "at least 3 frames"),
        (lambda d: [d / "missing"], "not found"),
        (lambda d: [(d / "empty").mkdir() or d / "empty"], "no images"),
    ],
)
def test_bad_bursts_are_refused_with_a_reason(tmp_path, make, message):
    with pytest.raises(BurstInputError, match=message):
        load_burst(make(tmp_path), K)


def test_frames_of_different_sizes_are_refused(tmp_path):
    folder = _write_frames(tmp_path / "f", 3)
    _write_frames(tmp_path / "g", 1, size=(32, 24))
    (tmp_path / "g" / "000.png").rename(folder / "003.png")
    with pytest.raises(BurstInputError, match="differ in size.*003.png is 32x24"):
        load_burst([folder], K)


def test_frames_mixing_bit_depths_are_refused(tmp_path):
    folder = _write_frames(tmp_path / "f", 3)
    _write_frames(tmp_path / "g", 1, dtype=np.uint16)
    (tmp_path / "g" / "000.png").rename(folder / "003.png")
    with pytest.raises(BurstInputError, match="mix 8-bit and 16-bit files: 000.png and 003.png"):
        load_burst([folder], K)


def test_unreadable_image_is_named(tmp_path):
    folder = _write_frames(tmp_path / "f", 3)
    (folder / "001.png").write_bytes(b"this is not a png")
    with pytest.raises(BurstInputError, match="001.png"):
        load_burst([folder], K)
    with pytest.raises(BurstInputError, match="cannot read"):
        read_image(folder / "001.png")


def test_reference_out_of_range(tmp_path):
    with pytest.raises(BurstInputError, match="out of range"):
        load_burst([_write_frames(tmp_path / "f", 3)], K, reference=3)


def test_intrinsics_file(tmp_path):
    path = tmp_path / "K.json"
    path.write_text(json.dumps({"fx": 500, "fy": 501, "cx": 320, "cy": 240, "model": "pinhole"}))
    assert np.array_equal(load_intrinsics(path), [[500, 0, 320], [0, 501, 240], [0, 0, 1]])


@pytest.mark.parametrize(
    "content, message",
    [
        (None, "not found"),
        ("{not json", "cannot read"),
        (json.dumps({"fx": 500, "fy": 500, "cx": 320}), "lacks cy"),
        (json.dumps({"fx": "wide", "fy": 500, "cx": 320, "cy": 240}), "must be finite numbers"),
        (json.dumps({"fx": -5, "fy": 500, "cx": 320, "cy": 240}), "positive"),
        (json.dumps([1, 2, 3]), "JSON object"),
    ],
)
def test_bad_intrinsics_are_refused_with_a_reason(tmp_path, content, message):
    path = tmp_path / "K.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(BurstInputError, match=message):
        load_intrinsics(path)


def _write_video(path, n_frames, width=64, height=48):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (width, height))
    for i in range(n_frames):
        writer.write(np.full((height, width, 3), 10 * i, np.uint8))
    writer.release()


def test_a_video_gives_every_kth_frame(tmp_path):
    video = tmp_path / "clip.avi"
    _write_video(video, 12)
    burst = load_burst([video], None, video_frames=4, video_every=3)
    assert burst.images.shape == (4, 48, 64, 3)
    assert burst.files == ("clip.avi#0", "clip.avi#3", "clip.avi#6", "clip.avi#9")
    np.testing.assert_allclose(burst.images[:, 0, 0, 0], [0, 30, 60, 90], atol=3)
    assert "field of view" in burst.intrinsics_source


def test_a_corrupt_or_short_video_is_a_clear_error(tmp_path):
    corrupt = tmp_path / "broken.avi"
    corrupt.write_bytes(b"not a video at all")
    with pytest.raises(BurstInputError, match="broken.avi"):
        load_burst([corrupt], None)
    short = tmp_path / "short.avi"
    _write_video(short, 2)
    with pytest.raises(BurstInputError, match="at least 3 frames, got 2"):
        load_burst([short], None)
