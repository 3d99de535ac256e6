"""Grid samples triangulated with the true or the estimated cameras, against the generator's exact depth."""

import dataclasses

import numpy as np
import pytest

from burstdepth.depth.derotate import derotation_homography
from burstdepth.depth.samples import (
    KLT_WINDOW_PX,
    MAX_PYRAMID_LEVELS,
    SampleConfig,
    _apply_homography,
    _fit_samples,
    _klt_start,
    _structure_metric,
    triangulate_samples,
)
from burstdepth.geometry.flow_depth import derotated_translation, flow_basis
from burstdepth.synth import project_reference_points


def test_grid_samples_triangulate_with_the_true_poses(bracketed_burst):
    truth = bracketed_burst.true_reconstruction(0.05)
    samples = triangulate_samples(bracketed_burst.to_burst(), truth)
    points, _ = project_reference_points(bracketed_burst, samples.xy)
    relative_error = np.abs(samples.inverse_depth * points[:, 2] - 1.0)
    assert len(samples.xy) > 300
    assert np.median(relative_error) < 0.08
    assert np.all(samples.rms_px <= 2.0 * 0.05)


def test_klt_starts_within_its_reach_of_the_true_match(bracketed_burst, bracketed_motion):
    """From the estimated cameras and tracks: the start is where the grid pixel is at the tracks' median depth,
    and on all but a few pixels the true match lies within the reach of the levels chosen, which are fewer than
    the full pyramid's."""
    burst, reconstruction = bracketed_motion
    width, height = burst.size
    ys, xs = np.mgrid[3:height:6, 3:width:6]
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
    _, true_xy = project_reference_points(bracketed_burst, grid.astype(np.float64))
    tracks = reconstruction.inverse_depth[reconstruction.inverse_depth > 0]
    for frame in range(1, burst.n_frames):
        R, t = reconstruction.cam_from_world_R[frame], reconstruction.cam_from_world_t[frame]
        translation = derotated_translation(R, t)
        basis = flow_basis(burst.K, translation, (height, width))[ys.ravel(), xs.ravel()]
        from_derotated = derotation_homography(burst.K, R)
        start, levels = _klt_start(grid, basis, translation[2], from_derotated, tracks)
        miss_px = np.linalg.norm(start - true_xy[frame], axis=1)
        rotation_only_miss_px = np.linalg.norm(_apply_homography(from_derotated, grid) - true_xy[frame], axis=1)
        assert np.median(miss_px) < 0.25 * np.median(rotation_only_miss_px)  # the translation is accounted for
        assert levels < MAX_PYRAMID_LEVELS
        assert np.mean(miss_px <= KLT_WINDOW_PX / 4 * 2**levels) > 0.95
    # without tracks in front of the camera: the rotation alone and every level
    _, levels = _klt_start(grid, basis, translation[2], from_derotated, tracks[:0])
    assert levels == MAX_PYRAMID_LEVELS


def test_the_offset_fit_recovers_the_inverse_depth_and_the_reference_shift():
    """Flows w g_i + d of 12 frames with varied baselines: the fit with offset is exact, the plain fit is not."""
    rng = np.random.default_rng(3)
    g = rng.normal(0.0, 1.5, (12, 50, 2))
    w, d = rng.uniform(0.3, 1.0, 50), rng.normal(0.0, 0.2, (50, 2))
    flow = w[None, :, None] * g + d[None]
    used = np.ones((12, 50), bool)
    used[rng.uniform(size=used.shape) < 0.2] = False  # some observations lost
    fitted_w, fitted_d, denominator = _fit_samples(g, flow, used, with_offset=True)
    np.testing.assert_allclose(fitted_w, w, rtol=1e-9)
    np.testing.assert_allclose(fitted_d, d, atol=1e-9)
    assert np.all(denominator > 0)
    plain_w, plain_d, _ = _fit_samples(g, flow, used, with_offset=False)
    assert np.median(np.abs(plain_w / w - 1)) > 0.01 and not plain_d.any()


def test_the_structure_metric_of_an_edge_a_corner_and_a_flat_patch():
    grey = np.zeros((60, 90), np.uint8)
    grey[:, 30:] = 200  # a vertical edge at x = 30
    grey[40:, 60:] = 0  # a corner at (60, 40)
    grid = np.array([[30, 15], [60, 40], [10, 15]], np.float32)  # on the edge, on the corner, on flat ground
    edge, corner, flat = _structure_metric(grey, grid, 15)
    np.testing.assert_allclose(edge, [[1, 0], [0, 0]], atol=1e-6)  # gradient along x only
    assert np.linalg.eigvalsh(corner)[0] > 0.3 and np.isclose(np.linalg.eigvalsh(corner)[1], 1.0)
    np.testing.assert_array_equal(flat, np.eye(2))


def test_the_weighted_fit_ignores_the_slide_along_an_edge():
    """Flows w g_i + d plus a 1 px slide along each sample's edge: exact in the edge's metric, not in plain terms."""
    rng = np.random.default_rng(5)
    g = rng.normal(0.0, 1.5, (12, 40, 2))
    w, d = rng.uniform(0.3, 1.0, 40), rng.normal(0.0, 0.2, (40, 2))
    angle = rng.uniform(0, np.pi, 40)
    normal = np.stack([np.cos(angle), np.sin(angle)], axis=-1)  # (40, 2) across each edge
    along = np.stack([-normal[:, 1], normal[:, 0]], axis=-1)
    flow = w[None, :, None] * g + d[None] + rng.normal(0.0, 1.0, (12, 40, 1)) * along[None]
    used = np.ones((12, 40), bool)
    metric = np.einsum("pi,pj->pij", normal, normal)
    fitted_w, fitted_d, _ = _fit_samples(g, flow, used, True, metric)
    np.testing.assert_allclose(fitted_w, w, rtol=1e-9)
    np.testing.assert_allclose(np.sum(fitted_d * normal, axis=-1), np.sum(d * normal, axis=-1), atol=1e-9)
    plain_w, _, _ = _fit_samples(g, flow, used, True)
    assert np.median(np.abs(plain_w / w - 1)) > 0.05


def test_structure_weighting_keeps_more_samples_and_more_accurate_ones(bracketed_burst):
    """With the true poses and the centred windows alone (the fit on the same observations): the weighted fit keeps
    edge samples that the plain one throws out, and errs less."""
    truth = bracketed_burst.true_reconstruction(0.05)
    errors = {}
    for weighting in (False, True):
        config = SampleConfig(structure_weighting=weighting, shifted_windows=False)
        samples = triangulate_samples(bracketed_burst.to_burst(), truth, config)
        points, _ = project_reference_points(bracketed_burst, samples.xy)
        errors[weighting] = np.abs(samples.inverse_depth * points[:, 2] - 1.0)
    assert len(errors[True]) > 1.2 * len(errors[False])
    assert np.median(errors[True]) < np.median(errors[False])
    assert np.percentile(errors[True], 90) < np.percentile(errors[False], 90)


def test_fitting_the_reference_offset_makes_the_samples_more_accurate(bracketed_burst):
    """With the true poses and every sample kept: the reference's noise shifts a sample in all frames alike."""
    truth = bracketed_burst.true_reconstruction(0.05)
    median_error = {}
    for offset in (False, True):
        config = SampleConfig(reference_offset=offset, max_rms_factor=np.inf)
        samples = triangulate_samples(bracketed_burst.to_burst(), truth, config)
        points, _ = project_reference_points(bracketed_burst, samples.xy)
        median_error[offset] = np.median(np.abs(samples.inverse_depth * points[:, 2] - 1.0))
    assert median_error[True] < 0.85 * median_error[False]


def test_shifted_windows_make_the_samples_beside_depth_steps_more_accurate(bracketed_burst, bracketed_motion):
    """With the estimated cameras and no edge drop: windows shifted off a depth edge cut the samples' large
    errors (those of windows that straddle it) and leave the number of samples as it was."""
    burst, reconstruction = bracketed_motion
    errors = {}
    for shifted in (False, True):
        samples = triangulate_samples(burst, reconstruction, SampleConfig(shifted_windows=shifted, edge_radius_px=0))
        points, _ = project_reference_points(bracketed_burst, samples.xy)
        ratio = samples.inverse_depth * points[:, 2]
        errors[shifted] = np.abs(ratio / np.median(ratio) - 1.0)  # the estimated cameras' gauge
    assert len(errors[True]) == len(errors[False])
    assert np.percentile(errors[True], 90) < 0.75 * np.percentile(errors[False], 90)
    assert np.mean(errors[True] > 0.1) < np.mean(errors[False] > 0.1)


def test_a_flat_frame_gives_no_samples(bracketed_motion):
    burst, reconstruction = bracketed_motion
    flat = dataclasses.replace(burst, images=np.full_like(burst.images, 0.5))
    assert len(triangulate_samples(flat, reconstruction).xy) == 0


def test_the_configuration_is_validated():
    with pytest.raises(ValueError, match="max_rms_factor"):
        SampleConfig(max_rms_factor=0.0)
    with pytest.raises(ValueError, match="edge_radius_px"):
        SampleConfig(edge_radius_px=-1.0)
