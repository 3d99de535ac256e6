"""Camera RAW input: tiny DNGs written with tifffile, read through rawpy (LibRaw)."""

import numpy as np
import pytest

from burstdepth.cli import main
from burstdepth.errors import BurstInputError
from burstdepth.io import load_burst, read_image
from burstdepth.photo.merge import GAMMA

tifffile = pytest.importorskip("tifffile")
WHITE = 4095  # 12-bit sensor


def _write_dng(path, linear_rgb: np.ndarray, exposure_s: tuple[int, int]) -> None:
    """An uncompressed RGGB Bayer DNG of a linear scene (H, W, 3) in [0, 1], with its ExposureTime."""
    height, width, _ = linear_rgb.shape
    cfa = np.empty((height, width), np.uint16)
    for (row, col), channel in {(0, 0): 0, (0, 1): 1, (1, 0): 1, (1, 1): 2}.items():
        cfa[row::2, col::2] = np.round(WHITE * linear_rgb[row::2, col::2, channel])
    # ColorMatrix1 (XYZ to camera) = XYZ to linear sRGB: the camera's channels are linear sRGB
    xyz_to_srgb = ((32406, -15372, -4986), (-9689, 18758, 415), (557, -2040, 10570))
    colour_matrix = tuple(v for row in xyz_to_srgb for value in row for v in (value, 10000))
    tags = [
        (50706, "B", 4, (1, 4, 0, 0), True),  # DNGVersion
        (50708, "s", 0, "burstdepth test camera", True),  # UniqueCameraModel
        (33421, "H", 2, (2, 2), True),  # CFARepeatPatternDim
        (33422, "B", 4, (0, 1, 1, 2), True),  # CFAPattern: RGGB
        (50714, "I", 1, 0, True),  # BlackLevel
        (50717, "I", 1, WHITE, True),  # WhiteLevel
        (50721, "2i", 9, colour_matrix, True),
        (50728, "2I", 3, (1, 1, 1, 1, 1, 1), True),  # AsShotNeutral
        (33434, "2I", 1, exposure_s, True),  # ExposureTime
    ]
    tifffile.imwrite(path, cfa, photometric=32803, extratags=tags, subfiletype=0)


def _scene(height=32, width=48) -> np.ndarray:
    ramp = np.linspace(0.05, 0.2, width)[None, :, None]
    return np.broadcast_to(ramp, (height, width, 3)) * np.array([0.9, 1.0, 1.1])


def test_a_dng_is_read_as_linear_data_without_auto_brightening(tmp_path):
    _write_dng(tmp_path / "short.dng", _scene(), (1, 100))
    _write_dng(tmp_path / "long.dng", 4.0 * _scene(), (1, 25))
    short, bit_depth = read_image(tmp_path / "short.dng")
    long, _ = read_image(tmp_path / "long.dng")
    assert bit_depth == 16 and short.shape == (32, 48, 3) and short.dtype == np.float32
    inner = (slice(4, -4), slice(4, -4), 1)  # green, away from the demosaicing border
    ratio = np.median(long[inner] ** GAMMA / short[inner] ** GAMMA)
    assert ratio == pytest.approx(4.0, rel=0.03)  # the exposure ratio survives decoding
    brighter = np.median(long[inner] ** GAMMA)
    assert brighter < 0.9  # no auto-brightening to full scale


def test_a_dng_bracket_carries_its_exposure_times(tmp_path):
    for i, (gain, exposure) in enumerate([(1.0, (1, 100)), (2.0, (1, 50)), (4.0, (1, 25))]):
        _write_dng(tmp_path / f"{i}.dng", gain * _scene(), exposure)
    burst = load_burst([tmp_path], K=None)
    assert burst.n_frames == 3 and burst.bit_depth == 16 and burst.files == ("0.dng", "1.dng", "2.dng")
    assert burst.exposure_times_s == pytest.approx((0.01, 0.02, 0.04))


def test_a_corrupt_raw_file_fails_in_one_line(tmp_path, capsys):
    for i in range(3):
        _write_dng(tmp_path / f"{i}.dng", _scene(), (1, 100))
    (tmp_path / "1.dng").write_bytes(b"II*\x00 this is not a raw file")
    with pytest.raises(BurstInputError, match="1.dng as a camera RAW file"):
        load_burst([tmp_path], K=None)
    assert main(["run", str(tmp_path), "--out", str(tmp_path / "out")]) == 1
    error = capsys.readouterr().err.strip().splitlines()
    assert "camera RAW file" in error[-1] and "Traceback" not in "".join(error)


def test_a_raw_bracket_runs_end_to_end_with_its_exif_exposures(tmp_path, bracketed_burst, capsys):
    folder = tmp_path / "raw"
    folder.mkdir()
    linear = (bracketed_burst.frames.astype(np.float64) / 255.0) ** GAMMA
    for i, (frame, gain) in enumerate(zip(linear, bracketed_burst.exposure_gain)):
        _write_dng(folder / f"{i:03d}.dng", np.clip(frame, 0.0, 1.0), (int(round(1000 * gain)), 100000))
    intrinsics = tmp_path / "K.json"
    K = bracketed_burst.K
    intrinsics.write_text(f'{{"fx": {K[0, 0]}, "fy": {K[1, 1]}, "cx": {K[0, 2]}, "cy": {K[1, 2]}}}')
    out = tmp_path / "out"
    assert main(["run", str(folder), "--intrinsics", str(intrinsics), "--out", str(out), "--method", "propagation"]) == 0
    assert "exif" in capsys.readouterr().err  # the gains came from the DNGs' exposure times
    assert (out / "radiance.hdr").is_file()
    from burstdepth.evaluation import depth_errors

    # 31 % measured (the same burst's PNGs: 20 %): a Bayer mosaic of 320x240 keeps less detail after demosaicing
    assert depth_errors(np.load(out / "depth.npy"), bracketed_burst.depth).bad_pixel_rate < 0.4
