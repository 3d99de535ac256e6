import dataclasses

import numpy as np
import pytest

from burstdepth.errors import ReconstructionError
from burstdepth.evaluation import motion_errors
from burstdepth.stages import bundle_adjust as ba
from burstdepth.stages.bundle_adjust import BundleAdjustConfig, bundle_adjust
from burstdepth.synth import project_reference_points, reference_point_visibility
from burstdepth.types import Tracks


@pytest.fixture(scope="module")
def true_tracks(bracketed_burst):
    """Exact correspondences of 400 random reference pixels seen in every frame, and their depths."""
    rng = np.random.default_rng(0)
    width, height = bracketed_burst.size
    xy_ref = np.stack([rng.uniform(10, width - 10, 1500), rng.uniform(10, height - 10, 1500)], axis=1)
    points, xy = project_reference_points(bracketed_burst, xy_ref)
    seen = reference_point_visibility(bracketed_burst, points).all(axis=0)
    keep = np.flatnonzero(seen)[:400]
    tracks = Tracks(xy=xy[:, keep], visible=np.ones((xy.shape[0], len(keep)), bool), reference=0)
    return tracks, 1.0 / points[keep, 2]


def _errors(reconstruction, burst, true_inverse_depth):
    return motion_errors(
        reconstruction, burst.cam_from_world_R, burst.cam_from_world_t,
        true_inverse_depth[reconstruction.track_indices],
    )


def test_exact_tracks_give_the_exact_reconstruction(true_tracks, bracketed_burst):
    tracks, true_w = true_tracks
    reconstruction = bundle_adjust(tracks, bracketed_burst.K)
    errors = _errors(reconstruction, bracketed_burst, true_w)
    assert reconstruction.reprojection_rms_px < 1e-6
    assert reconstruction.n_points == tracks.n_points
    assert errors.rotation_deg.max() < 1e-6
    assert errors.translation_direction_deg.max() < 1e-4
    assert errors.inverse_depth_relative.max() < 1e-6


def test_gauge_reference_identity_and_median_depth_one(true_tracks, bracketed_burst):
    reconstruction = bundle_adjust(true_tracks[0], bracketed_burst.K)
    assert np.array_equal(reconstruction.cam_from_world_R[0], np.eye(3))
    assert np.array_equal(reconstruction.cam_from_world_t[0], np.zeros(3))
    assert np.median(1.0 / reconstruction.inverse_depth) == pytest.approx(1.0, abs=1e-12)


def test_noisy_tracks_with_outliers(true_tracks, bracketed_burst):
    """0.1 px noise and 5 % gross outliers: every outlier is rejected and the
    result is as good as on the outlier-free tracks."""
    tracks, true_w = true_tracks
    rng = np.random.default_rng(1)
    noisy = tracks.xy + rng.normal(0.0, 0.1, tracks.xy.shape)
    noisy[0] = tracks.xy[0]
    corrupted = rng.random(noisy.shape[:2]) < 0.05
    corrupted[0] = False
    with_outliers = noisy.copy()
    with_outliers[corrupted] += rng.choice([-1.0, 1.0], (corrupted.sum(), 2)) * rng.uniform(3.0, 8.0, (corrupted.sum(), 2))

    clean_fit = bundle_adjust(dataclasses.replace(tracks, xy=noisy), bracketed_burst.K)
    robust_fit = bundle_adjust(dataclasses.replace(tracks, xy=with_outliers), bracketed_burst.K)
    clean, robust = (_errors(fit, bracketed_burst, true_w).summary() for fit in (clean_fit, robust_fit))

    assert not (robust_fit.inliers & corrupted[:, robust_fit.track_indices]).any()
    assert robust_fit.reprojection_rms_px < 0.15
    assert robust["rotation_median_deg"] < 0.01
    assert robust["translation_direction_median_deg"] < 2.5
    assert robust["inverse_depth_median_rel_pct"] < 8.0  # 320x240: half the parallax of VGA
    assert robust["inverse_depth_median_rel_pct"] < 1.2 * clean["inverse_depth_median_rel_pct"]


def test_first_order_model_leaves_a_model_error(true_tracks, bracketed_burst):
    config = BundleAdjustConfig(rotation_model="first_order")
    reconstruction = bundle_adjust(true_tracks[0], bracketed_burst.K, config)
    assert 1e-5 < reconstruction.reprojection_rms_px < 0.1
    errors = _errors(reconstruction, bracketed_burst, true_tracks[1])
    assert errors.rotation_deg.max() < 0.01


def test_schur_step_solves_the_full_damped_system(true_tracks, bracketed_burst):
    tracks, _ = true_tracks
    rng = np.random.default_rng(2)
    problem = ba._Problem(bracketed_burst.K, ba.pixel_rays(bracketed_burst.K, tracks.xy[0]), tracks.xy[1:], "exact")
    n_frames, n_points = tracks.xy.shape[0] - 1, tracks.n_points
    state = ba._State(rng.normal(0, 1e-3, (n_frames, 3)), rng.normal(0, 1e-2, (n_frames, 3)),
                      rng.uniform(0.3, 1.0, n_points))
    residuals = ba._residuals(problem, state)
    H_cc, H_cp, H_pp, g_c, g_p = blocks = ba._normal_equations(problem, state, residuals, np.ones((n_frames, n_points)))
    damping = 1e-3
    camera_step, point_step = ba._damped_step(blocks, damping)

    n_camera = 6 * n_frames
    H = np.zeros((n_camera + n_points, n_camera + n_points))
    for f in range(n_frames):
        H[6 * f : 6 * f + 6, 6 * f : 6 * f + 6] = H_cc[f]
    H[:n_camera, n_camera:] = H_cp.reshape(n_camera, n_points)
    H[n_camera:, :n_camera] = H[:n_camera, n_camera:].T
    H[n_camera:, n_camera:] = np.diag(H_pp)
    diagonal = np.diag(H).copy()
    camera_floor = 1e-9 + 1e-6 * diagonal[:n_camera].mean()
    point_floor = 1e-9 + 1e-6 * H_pp.mean()
    damped = H + damping * np.diag(np.r_[diagonal[:n_camera] + camera_floor, diagonal[n_camera:] + point_floor])
    full_step = np.linalg.solve(damped, np.r_[g_c.ravel(), g_p])
    np.testing.assert_allclose(np.r_[camera_step.ravel(), point_step], full_step, rtol=1e-6, atol=1e-12)


def test_a_burst_without_motion_is_refused(true_tracks, bracketed_burst):
    tracks, _ = true_tracks
    still = np.broadcast_to(tracks.xy[0], tracks.xy.shape).copy()
    still += np.random.default_rng(3).normal(0.0, 0.05, still.shape)
    with pytest.raises(ReconstructionError, match="barely moved"):
        bundle_adjust(dataclasses.replace(tracks, xy=still), bracketed_burst.K)


def test_a_pure_rotation_is_refused(true_tracks, bracketed_burst):
    tracks, _ = true_tracks
    K = bracketed_burst.K
    rays = ba.pixel_rays(K, tracks.xy[0])
    R = ba.so3_exp(np.linspace(0, 1, tracks.xy.shape[0])[:, None] * np.array([0.004, -0.006, 0.002]))
    rotated = ba._project(K, np.einsum("fij,pj->fpi", R, rays))
    with pytest.raises(ReconstructionError, match="barely moved"):
        bundle_adjust(dataclasses.replace(tracks, xy=rotated), K)


def test_random_tracks_are_refused(true_tracks, bracketed_burst):
    tracks, _ = true_tracks
    xy = tracks.xy + np.random.default_rng(4).normal(0.0, 5.0, tracks.xy.shape)
    xy[0] = tracks.xy[0]
    with pytest.raises(ReconstructionError):
        bundle_adjust(dataclasses.replace(tracks, xy=xy), bracketed_burst.K)
