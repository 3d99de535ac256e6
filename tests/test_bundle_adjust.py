import dataclasses

import numpy as np
import pytest

from burstdepth.errors import ReconstructionError
from burstdepth.evaluation import motion_errors
from burstdepth.geometry.camera import pixel_rays, project
from burstdepth.geometry.rotation import so3_exp
from burstdepth.motion import bundle_adjust as ba
from burstdepth.motion.bundle_adjust import BundleAdjustConfig, bundle_adjust
from burstdepth.synth import project_reference_points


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
    noisy = tracks.xy + rng.normal(0.0, 0.1, tracks.xy.shape)  # the reference positions are noisy too
    corrupted = rng.random(noisy.shape[:2]) < 0.05
    corrupted[0] = False
    with_outliers = noisy.copy()
    with_outliers[corrupted] += rng.choice([-1.0, 1.0], (corrupted.sum(), 2)) * rng.uniform(3.0, 8.0, (corrupted.sum(), 2))

    clean_fit = bundle_adjust(dataclasses.replace(tracks, xy=noisy), bracketed_burst.K)
    robust_fit = bundle_adjust(dataclasses.replace(tracks, xy=with_outliers), bracketed_burst.K)
    clean, robust = (_errors(fit, bracketed_burst, true_w).summary() for fit in (clean_fit, robust_fit))

    assert not (robust_fit.inliers & corrupted[:, robust_fit.track_indices]).any()
    assert robust_fit.reprojection_rms_px < 0.15
    # 320x240 and 12 frames: a quarter of the parallax samples of a VGA burst of 28
    assert robust["rotation_median_deg"] < 0.03
    assert robust["translation_direction_median_deg"] < 6.0
    assert robust["inverse_depth_median_rel_pct"] < 10.0
    assert robust["inverse_depth_median_rel_pct"] < 1.2 * clean["inverse_depth_median_rel_pct"]


def test_refining_the_reference_pixels_absorbs_reference_noise(true_tracks, bracketed_burst):
    tracks, _ = true_tracks
    noisy = tracks.xy + np.random.default_rng(5).normal(0.0, 0.1, tracks.xy.shape)

    def inverse_depth_error_pct(refine):
        fit = bundle_adjust(dataclasses.replace(tracks, xy=noisy), bracketed_burst.K,
                            BundleAdjustConfig(refine_reference=refine))
        points, _ = project_reference_points(bracketed_burst, fit.reference_xy)
        errors = motion_errors(fit, bracketed_burst.cam_from_world_R, bracketed_burst.cam_from_world_t, 1.0 / points[:, 2])
        return errors.summary()["inverse_depth_median_rel_pct"]

    assert inverse_depth_error_pct(True) < 0.7 * inverse_depth_error_pct(False)


def test_first_order_model_leaves_a_model_error(true_tracks, bracketed_burst):
    config = BundleAdjustConfig(rotation_model="first_order")
    reconstruction = bundle_adjust(true_tracks[0], bracketed_burst.K, config)
    assert 1e-5 < reconstruction.reprojection_rms_px < 0.1
    errors = _errors(reconstruction, bracketed_burst, true_tracks[1])
    assert errors.rotation_deg.max() < 0.01


@pytest.mark.parametrize("refine_reference, calibrate_lens", [(False, False), (True, False), (True, True)])
def test_schur_step_solves_the_full_damped_system(true_tracks, bracketed_burst, refine_reference, calibrate_lens):
    tracks, _ = true_tracks
    rng = np.random.default_rng(2)
    problem = ba._Problem(bracketed_burst.K, tracks.xy, 0, "exact", refine_reference, calibrate_lens)
    n_frames, n_points, n_params = tracks.xy.shape[0], tracks.n_points, problem.n_point_params
    rotations, translations = rng.normal(0, 1e-3, (n_frames, 3)), rng.normal(0, 1e-2, (n_frames, 3))
    rotations[0] = translations[0] = 0.0
    state = ba._State(rotations, translations, rng.uniform(0.3, 1.0, n_points), rng.normal(0, 0.1, (n_points, 2)),
                      np.array([0.01, 0.05, -0.02]))
    residuals = ba._residuals(problem, state)
    blocks = ba._normal_equations(problem, state, residuals, np.ones((n_frames, n_points)))
    H_cc, H_cp, H_pp, g_c, g_p, lens_blocks = blocks
    damping = 1e-3
    camera_step, point_step, lens_step = ba._damped_step(blocks, damping)

    n_camera, n_lens, n_point = 6 * (n_frames - 1), 3 if calibrate_lens else 0, n_params * n_points
    first_point = n_camera + n_lens
    H = np.zeros((first_point + n_point, first_point + n_point))
    for f in range(n_frames - 1):
        H[6 * f : 6 * f + 6, 6 * f : 6 * f + 6] = H_cc[f]
    for p in range(n_points):
        block = slice(first_point + n_params * p, first_point + n_params * p + n_params)
        H[block, block] = H_pp[p]
    H[:n_camera, first_point:] = H_cp.reshape(n_camera, n_point)
    gradient = [g_c.ravel()]
    if calibrate_lens:
        H_ll, H_lc, H_lp, g_l = lens_blocks
        H[n_camera:first_point, n_camera:first_point] = H_ll
        H[:n_camera, n_camera:first_point] = H_lc.transpose(1, 0, 2).reshape(3, n_camera).T
        H[n_camera:first_point, first_point:] = H_lp.reshape(3, n_point)
        gradient.append(g_l)
    else:
        assert lens_blocks is None and not lens_step.any()
    H = np.triu(H) + np.triu(H, 1).T  # the cross blocks, filled above the diagonal, mirrored below
    diagonal = np.diag(H).copy()
    camera_floor = 1e-9 + 1e-6 * diagonal[:n_camera].mean()
    lens_floor = 1e-9 + 1e-6 * diagonal[n_camera:first_point].mean() if calibrate_lens else 0.0
    point_floor = np.tile(1e-9 + 1e-6 * diagonal[first_point:].reshape(n_points, n_params).mean(axis=0), n_points)
    floors = np.r_[np.full(n_camera, camera_floor), np.full(n_lens, lens_floor), point_floor]
    damped = H + damping * np.diag(diagonal + floors)
    full_step = np.linalg.solve(damped, np.r_[np.concatenate(gradient), g_p.ravel()])
    np.testing.assert_allclose(np.r_[camera_step.ravel(), lens_step[:n_lens], point_step.ravel()], full_step,
                               rtol=1e-6, atol=1e-12)


def test_a_burst_without_motion_is_refused(true_tracks, bracketed_burst):
    tracks, _ = true_tracks
    still = np.broadcast_to(tracks.xy[0], tracks.xy.shape).copy()
    still += np.random.default_rng(3).normal(0.0, 0.05, still.shape)
    with pytest.raises(ReconstructionError, match="barely moved"):
        bundle_adjust(dataclasses.replace(tracks, xy=still), bracketed_burst.K)


def test_a_pure_rotation_is_refused(true_tracks, bracketed_burst):
    tracks, _ = true_tracks
    K = bracketed_burst.K
    rays = pixel_rays(K, tracks.xy[0])
    R = so3_exp(np.linspace(0, 1, tracks.xy.shape[0])[:, None] * np.array([0.004, -0.006, 0.002]))
    rotated = project(K, np.einsum("fij,pj->fpi", R, rays))
    with pytest.raises(ReconstructionError, match="barely moved"):
        bundle_adjust(dataclasses.replace(tracks, xy=rotated), K)


def test_random_tracks_are_refused(true_tracks, bracketed_burst):
    tracks, _ = true_tracks
    xy = tracks.xy + np.random.default_rng(4).normal(0.0, 5.0, tracks.xy.shape)
    xy[0] = tracks.xy[0]
    with pytest.raises(ReconstructionError):
        bundle_adjust(dataclasses.replace(tracks, xy=xy), bracketed_burst.K)


def test_the_gauge_folds_the_mirrored_solution_back(true_tracks, bracketed_burst):
    """(w, t) and (-w, -t) give the same residuals; the gauge keeps the one in front of the camera."""
    tracks, true_w = true_tracks
    problem = ba._Problem(bracketed_burst.K, tracks.xy, 0, "exact", True)
    n_points = tracks.n_points
    rotations = ba.so3_log(bracketed_burst.cam_from_world_R)
    mirrored = ba._State(rotations, -bracketed_burst.cam_from_world_t, -true_w, np.zeros((n_points, 2)))
    folded = ba._fix_scale(mirrored, np.ones(n_points, bool))
    assert np.median(folded.inverse_depths) == pytest.approx(1.0)
    np.testing.assert_allclose(ba._residuals(problem, folded), ba._residuals(problem, mirrored), atol=1e-9)
    assert np.abs(ba._residuals(problem, folded)).max() < 1e-6
