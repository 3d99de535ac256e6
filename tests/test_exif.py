"""Intrinsics guessed from EXIF: a JPEG with a hand-written EXIF block."""

import struct

import cv2
import numpy as np
import pytest

from burstdepth.errors import BurstInputError
from burstdepth.io import FILM_DIAGONAL_MM, exposure_time_from_exif, focal_35mm_from_exif, guess_intrinsics, load_burst


def _jpeg_with_focal_35mm(path, focal_mm: int, width=64, height=48, exposure=(1, 250), orientation=None, image=None):
    """Write a JPEG whose EXIF holds ExposureTime (0x829A, RATIONAL) and FocalLengthIn35mmFilm (0xA405, SHORT),
    and Orientation (0x0112, SHORT) in IFD0 when given."""
    pixels = np.full((height, width, 3), 100, np.uint8) if image is None else image
    ok, encoded = cv2.imencode(".jpg", pixels)
    assert ok
    # little-endian TIFF: header, IFD0 (Orientation, ExifIFD pointer), Exif IFD with two entries, the rational
    ifd0_entries = [] if orientation is None else [struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0)]
    ifd0_offset = 8
    exif_offset = ifd0_offset + 2 + 12 * (len(ifd0_entries) + 1) + 4
    rational_offset = exif_offset + 2 + 2 * 12 + 4
    ifd0_entries.append(struct.pack("<HHII", 0x8769, 4, 1, exif_offset))
    tiff = b"II" + struct.pack("<HI", 42, ifd0_offset)
    tiff += struct.pack("<H", len(ifd0_entries)) + b"".join(ifd0_entries) + struct.pack("<I", 0)
    tiff += struct.pack("<H", 2) + struct.pack("<HHII", 0x829A, 5, 1, rational_offset)
    tiff += struct.pack("<HHIHH", 0xA405, 3, 1, focal_mm, 0) + struct.pack("<I", 0)
    tiff += struct.pack("<II", *exposure)
    app1 = b"Exif\x00\x00" + tiff
    segment = b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1
    data = encoded.tobytes()
    path.write_bytes(data[:2] + segment + data[2:])


def test_focal_length_from_the_35mm_equivalent(tmp_path):
    path = tmp_path / "frame.jpg"
    _jpeg_with_focal_35mm(path, 26)
    assert cv2.imread(str(path)).shape == (48, 64, 3)
    assert focal_35mm_from_exif(path) == 26.0
    assert exposure_time_from_exif(path) == pytest.approx(1 / 250)
    K, source = guess_intrinsics(64, 48, focal_35mm_from_exif(path), path.name)
    assert K[0, 0] == pytest.approx(26.0 * 80.0 / FILM_DIAGONAL_MM)
    assert (K[0, 2], K[1, 2]) == (31.5, 23.5) and "EXIF" in source


@pytest.mark.parametrize("focal_mm", [0, 65000])
def test_absurd_exif_focal_lengths_fall_back_to_the_default_field_of_view(tmp_path, focal_mm):
    path = tmp_path / "frame.jpg"
    _jpeg_with_focal_35mm(path, focal_mm)
    K, source = guess_intrinsics(64, 48, focal_35mm_from_exif(path), path.name)
    assert K[0, 0] == pytest.approx(32.0 / np.tan(np.radians(30.0))) and "field of view" in source


def test_no_exif_falls_back_to_the_default_field_of_view(tmp_path):
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), np.zeros((48, 64, 3), np.uint8))
    assert focal_35mm_from_exif(path) is None


def test_exposure_times_reach_the_burst_only_when_every_frame_has_one(tmp_path):
    for i, denominator in enumerate((250, 125, 500)):
        _jpeg_with_focal_35mm(tmp_path / f"{i}.jpg", 26, exposure=(1, denominator))
    assert load_burst([tmp_path], None).exposure_times_s == pytest.approx((1 / 250, 1 / 125, 1 / 500))
    cv2.imwrite(str(tmp_path / "3.png"), np.zeros((48, 64, 3), np.uint8))
    assert load_burst([tmp_path], None).exposure_times_s is None


def test_exif_orientation_turns_the_frames_and_their_intrinsics(tmp_path):
    image = np.full((48, 64, 3), 40, np.uint8)
    image[:, :8] = 220  # a bright left edge: after a 90-degree clockwise turn it is the top edge
    for i in range(3):
        _jpeg_with_focal_35mm(tmp_path / f"{i}.jpg", 26, orientation=6, image=image)
    burst = load_burst([tmp_path], None)
    assert burst.size == (48, 64)  # (width, height) as displayed
    top, bottom = burst.images[0, :8].mean(), burst.images[0, -8:].mean()
    assert top > bottom + 0.5
    assert (burst.K[0, 2], burst.K[1, 2]) == (23.5, 31.5)
    assert burst.K[0, 0] == pytest.approx(26.0 * 80.0 / FILM_DIAGONAL_MM)  # the diagonal is the same either way


def test_a_folder_mixing_orientations_fails_in_one_line(tmp_path):
    image = np.full((48, 64, 3), 40, np.uint8)
    for i, orientation in enumerate((1, 6, 1)):
        _jpeg_with_focal_35mm(tmp_path / f"{i}.jpg", 26, orientation=orientation, image=image)
    with pytest.raises(BurstInputError, match="differ in size.*orientation"):
        load_burst([tmp_path], None)
