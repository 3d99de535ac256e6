"""Radial distortion: the model, the frames' resampling and its calibration in the bundle adjustment."""

import dataclasses
import json

import numpy as np
import pytest

from burstdepth.cli import main
from burstdepth.evaluation import psnr_db
from burstdepth.geometry.distortion import distort_frames, distort_pixels, undistort_frames, undistort_pixels
from burstdepth.motion.bundle_adjust import bundle_adjust, bundle_adjust_lens
from burstdepth.types import Tracks

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("distortion", [(0.1, 0.0), (-0.1, 0.02), (0.05, -0.01)])
def test_distortion_round_trip(distortion):
    xy = np.random.default_rng(0).uniform([0, 0], [640, 480], (500, 2))
    np.testing.assert_allclose(undistort_pixels(K, distortion, distort_pixels(K, distortion, xy)), xy, atol=1e-9)
    shift = np.linalg.norm(undistort_pixels(K, distortion, xy) - xy, axis=-1)
    assert shift.max() > 1.0  # the lens moves the corners by pixels: the round trip is not trivially exact


def test_undistorting_the_frames_of_a_lens_gives_the_pinhole_frames_back(bracketed_burst):
    K_small = bracketed_burst.K
    pinhole = bracketed_burst.clean[:2]
    taken = distort_frames(pinhole, K_small, (-0.1, 0.02))
    restored = undistort_frames(taken, K_small, (-0.1, 0.02))
    inner = np.zeros(pinhole.shape[1:3], bool)
    inner[20:-20, 20:-20] = True
    assert psnr_db(restored[0], pinhole[0], inner) > psnr_db(taken[0], pinhole[0], inner) + 10.0
    assert psnr_db(restored[0], pinhole[0], inner) > 32.0


@pytest.fixture(scope="module")
def lens_tracks(true_tracks, bracketed_burst):
    """The exact correspondences (conftest.true_tracks) as a lens with distortion (0.1, 0) would see them."""
    tracks, _ = true_tracks
    return Tracks(distort_pixels(bracketed_burst.K, (0.1, 0.0), tracks.xy), tracks.visible, tracks.reference)


def test_exact_tracks_through_a_lens_recover_it(lens_tracks, bracketed_burst):
    start = bracketed_burst.K.copy()
    start[:2, :2] *= 1.03
    reconstruction, K_found, (k1, k2) = bundle_adjust_lens(lens_tracks, start)
    # the lens prior pulls weakly towards the start and no distortion; exact tracks outweigh it
    assert K_found[0, 0] == pytest.approx(bracketed_burst.K[0, 0], rel=0.025)
    assert k1 == pytest.approx(0.1, abs=0.03) and abs(k2) < 0.03
    assert reconstruction.reprojection_rms_px < 0.01
    assert bundle_adjust(lens_tracks, start).reprojection_rms_px > 5 * reconstruction.reprojection_rms_px  # a pinhole


def test_run_with_distortion_calibration_writes_the_lens(tmp_path, bracketed_burst):
    lens = dataclasses.replace(bracketed_burst, frames=np.round(255 * distort_frames(
        bracketed_burst.frames / 255.0, bracketed_burst.K, (-0.1, 0.02))).astype(np.uint8))
    lens.save(tmp_path / "burst")
    code = main(["run", str(tmp_path / "burst" / "frames"), "--intrinsics", str(tmp_path / "burst" / "intrinsics.json"),
                 "--out", str(tmp_path / "out"), "--method", "propagation", "--calibrate", "focal+distortion",
                 "--depth-only", "--quiet"])
    assert code == 0
    cameras = json.loads((tmp_path / "out" / "cameras.json").read_text())
    lens_found = cameras["radial_distortion"]
    assert {"k1", "k2", "model", "meaning"} <= set(lens_found)
    assert "radial distortion" in cameras["intrinsics_source"]
    depth = np.load(tmp_path / "out" / "depth.npy")
    assert depth.shape == bracketed_burst.depth.shape and (depth > 0).mean() > 0.9
