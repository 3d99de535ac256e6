"""The PNG writer (png.py): files libpng (OpenCV's reader) decodes back to the same codes, checksums included."""

import cv2
import numpy as np
import pytest

from burstdepth import png
from burstdepth.outputs import write_png


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("shape", [(1, 1), (37, 23), (37, 23, 3), (37, 23, 4), (1, 301, 3)])
def test_every_code_reads_back_as_written(tmp_path, monkeypatch, shape, dtype):
    monkeypatch.setattr(png, "_BAND_BYTES", 200)  # many bands, so many IDAT chunks, some of them empty
    codes = np.random.default_rng(0).integers(0, np.iinfo(dtype).max + 1, shape, dtype=dtype)
    path = tmp_path / "image.png"
    png.write_png(path, codes)
    decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # BGR(A): libpng checks every chunk's CRC
    if len(shape) == 3:
        decoded = cv2.cvtColor(decoded, cv2.COLOR_BGR2RGB if shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    assert decoded.dtype == dtype
    np.testing.assert_array_equal(decoded, codes)


def test_outputs_write_png_takes_opencvs_channel_order(tmp_path):
    bgra = np.random.default_rng(1).integers(0, 256, (20, 30, 4), dtype=np.uint8)
    write_png(tmp_path / "bgra.png", bgra)
    write_png(tmp_path / "bgr.png", bgra[..., :3])
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "bgra.png"), cv2.IMREAD_UNCHANGED), bgra)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "bgr.png"), cv2.IMREAD_UNCHANGED), bgra[..., :3])


def test_a_smooth_image_is_compressed(tmp_path):
    ramp = np.tile(np.arange(256, dtype=np.uint8), (256, 1))
    png.write_png(tmp_path / "ramp.png", np.dstack([ramp] * 3))
    assert (tmp_path / "ramp.png").stat().st_size < ramp.size * 3 / 4  # left differences are all 1


@pytest.mark.parametrize("image", [np.zeros((4, 4, 2), np.uint8), np.zeros((4, 4), np.float32),
                                   np.zeros((0, 4, 3), np.uint8)])
def test_what_png_cannot_hold_is_refused(tmp_path, image):
    with pytest.raises(ValueError, match="cannot write a PNG"):
        png.write_png(tmp_path / "x.png", image)
    assert not (tmp_path / "x.png").exists()


def test_an_unwritable_path_raises_oserror(tmp_path):
    with pytest.raises(OSError):
        png.write_png(tmp_path / "missing" / "x.png", np.zeros((4, 4), np.uint8))
