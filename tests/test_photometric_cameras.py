"""Photometric refinement of the cameras (burstdepth.depth.photometric_cameras) against synthetic ground truth."""

from dataclasses import replace

import numpy as np
import pytest

from burstdepth.depth.photometric import with_noise_levels, working_frames
from burstdepth.depth.photometric_cameras import CameraRefineConfig, refine_cameras
from burstdepth.evaluation import pose_errors
from burstdepth.geometry.rotation import so3_exp
from burstdepth.io import cameras_json
from burstdepth.pipeline import PipelineConfig, estimate_depth
from burstdepth.synth import generate_burst
from burstdepth.types import Reconstruction

SCALE = 0.5


@pytest.fixture(scope="module")
def true_scene():
    """A burst, its true inverse depth, and a reconstruction of its true cameras with exact tracks of 300 points."""
    synthetic = generate_burst(seed=3, n_frames=8, width=320, height=240, sigma=0.01, baseline_scale=3.0)
    truth = (1.0 / synthetic.depth).astype(np.float32)
    rng = np.random.default_rng(0)
    xy = rng.uniform([8, 8], [311, 231], (300, 2))
    w = truth[np.round(xy[:, 1]).astype(int), np.round(xy[:, 0]).astype(int)].astype(np.float64)
    rays = np.linalg.inv(synthetic.K) @ np.vstack([xy.T, np.ones(len(xy))])
    tracks = np.empty((synthetic.n_frames, len(xy), 2))
    for i, (R, t) in enumerate(zip(synthetic.cam_from_world_R, synthetic.cam_from_world_t)):
        projected = synthetic.K @ (R @ rays + w[None] * t[:, None])
        tracks[i] = (projected[:2] / projected[2]).T
    reconstruction = Reconstruction(synthetic.cam_from_world_R.copy(), synthetic.cam_from_world_t.copy(),
                                    np.arange(len(xy)), xy, w, np.ones((synthetic.n_frames, len(xy)), bool), 0.05, 0)
    return synthetic.to_burst().as_float(), truth, reconstruction, tracks, synthetic


def _refined(burst, truth, reconstruction, tracks):
    frames = working_frames(burst, reconstruction, SCALE)
    small = np.asarray(truth[::2, ::2])
    frames = with_noise_levels(frames, small)
    return refine_cameras(frames, reconstruction, tracks, SCALE, small, np.ones_like(small), CameraRefineConfig())


def _perturbed(reconstruction: Reconstruction, seed: int) -> Reconstruction:
    """Each frame but the reference turned by about 0.05 degrees and its translation by about 20 % of its length."""
    rng = np.random.default_rng(seed)
    rotations, translations = reconstruction.cam_from_world_R.copy(), reconstruction.cam_from_world_t.copy()
    for i in range(1, len(rotations)):
        turn = so3_exp(rng.normal(0.0, np.radians(0.05) / np.sqrt(3), 3))
        rotations[i] = turn @ rotations[i]
        length = np.linalg.norm(translations[i])
        translations[i] += rng.normal(0.0, 0.2 * length / np.sqrt(3), 3)
    return replace(reconstruction, cam_from_world_R=rotations, cam_from_world_t=translations)


@pytest.mark.parametrize("with_tracks", [False, True])
def test_perturbed_cameras_are_brought_back_towards_the_truth(true_scene, with_tracks):
    burst, truth, cameras, tracks, synthetic = true_scene
    perturbed = _perturbed(cameras, seed=1)
    # without tracks (all lost) the pixels alone bring them back
    result = _refined(burst, truth, perturbed, tracks if with_tracks else np.full_like(tracks, np.nan))
    assert result.refined[1:].all() and not result.refined[0]
    rotation_before, direction_before = pose_errors(perturbed, synthetic.cam_from_world_R, synthetic.cam_from_world_t)
    rotation_after, direction_after = pose_errors(result.reconstruction, synthetic.cam_from_world_R,
                                                  synthetic.cam_from_world_t)
    assert np.median(direction_before) > 4.0 and np.median(direction_after) < 0.4 * np.median(direction_before)
    assert np.median(rotation_after) < 0.8 * np.median(rotation_before)
    assert np.all(result.cost_after[1:] < result.cost_before[1:])


def test_true_cameras_stay_where_they_are(true_scene):
    burst, truth, cameras, tracks, synthetic = true_scene
    result = _refined(burst, truth, cameras, tracks)
    rotation, direction = pose_errors(result.reconstruction, synthetic.cam_from_world_R, synthetic.cam_from_world_t)
    assert rotation.max() < 0.03 and np.median(direction) < 2.0  # the fit's floor on 160x120 px: about 1.3 degrees


def test_a_frame_with_no_evidence_keeps_its_cameras(true_scene):
    burst, truth, cameras, tracks, _ = true_scene
    frames = with_noise_levels(working_frames(burst, cameras, SCALE), truth[::2, ::2])
    result = refine_cameras(frames, cameras, tracks, SCALE, truth[::2, ::2], np.zeros_like(truth[::2, ::2]))
    assert not result.refined.any()
    np.testing.assert_array_equal(result.reconstruction.cam_from_world_t, cameras.cam_from_world_t)


def test_the_photometric_method_refines_the_cameras_and_cameras_json_says_so():
    synthetic = generate_burst(seed=0, n_frames=12, width=320, height=240, sigma=0.02)
    burst = synthetic.to_burst()
    refined = estimate_depth(burst, method="photometric")
    kept = estimate_depth(burst, PipelineConfig(photometric_cameras=None), method="photometric")
    assert refined.motion.cameras_refined > 0 and kept.motion.cameras_refined == 0
    assert "photometric_cameras" in refined.timings_s
    assert not np.allclose(refined.motion.reconstruction.cam_from_world_t, kept.motion.reconstruction.cam_from_world_t)
    assert "refined" in cameras_json(burst, refined.motion.reconstruction,
                                     cameras_refined=refined.motion.cameras_refined)["poses"]
    assert "refined" not in cameras_json(burst, kept.motion.reconstruction)["poses"]


def test_camera_refinement_settings_are_checked():
    with pytest.raises(ValueError, match="camera refinement"):
        CameraRefineConfig(iterations=0)
    with pytest.raises(ValueError, match="camera refinement"):
        CameraRefineConfig(min_confidence=1.0)
