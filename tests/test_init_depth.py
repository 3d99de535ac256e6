import dataclasses

import numpy as np
import pytest

from burstdepth.errors import ReconstructionError
from burstdepth.evaluation import depth_errors
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.geometry.flow_depth import derotated_translation, flow_basis
from burstdepth.pipeline import structure_from_small_motion
from burstdepth.depth.derotate import derotation_homography
from burstdepth.depth.initial import (
    InitialDepthConfig,
    PropagationConfig,
    SampleConfig,
    SparseDepth,
    _apply_homography,
    _beside_steps,
    _fit_samples,
    _klt_start,
    _splat,
    _structure_metric,
    _system,
    agree_with_neighbours,
    beside_depth_edges,
    propagate,
    sparse_points,
    triangulate_samples,
)
from burstdepth.depth.median_filter import weighted_median
from burstdepth.synth import project_reference_points


def _random_points(rng, n, width, height):
    return np.stack([rng.uniform(0, width - 1, n), rng.uniform(0, height - 1, n)], axis=1)


def test_a_fronto_parallel_plane_propagates_to_a_constant():
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 1, (120, 160, 3)).astype(np.float32)
    xy = _random_points(rng, 60, 160, 120)
    w = propagate(image, xy, np.full(60, 0.4))
    np.testing.assert_allclose(w, 0.4, rtol=1e-3)


def test_colour_edges_stop_the_propagation():
    """Two flat-coloured halves at two depths: each half takes its own points' value."""
    image = np.zeros((96, 128, 3), np.float32)
    image[:, 64:] = 0.8
    rng = np.random.default_rng(1)
    xy = _random_points(rng, 40, 128, 96)
    w = propagate(image, xy, np.where(xy[:, 0] < 63.5, 1.0, 0.25), PropagationConfig(data_weight=100.0, smoothness_weight=1.0))
    assert np.abs(w[:, :60] - 1.0).max() < 0.02
    assert np.abs(w[:, 68:] - 0.25).max() < 0.02


def test_the_coarse_to_fine_solution_solves_the_full_system():
    rng = np.random.default_rng(2)
    image = rng.uniform(0, 1, (96, 128, 3)).astype(np.float32)
    xy = _random_points(rng, 60, 128, 96)
    values = rng.uniform(0.3, 1.0, 60)
    config = PropagationConfig(coarsest_pixels=300, relative_tolerance=1e-10, max_iterations=5000)  # 3 levels
    count, mean = _splat(xy, values, (96, 128), scale=1.0)
    A, b = _system(image, count, mean, config)
    w = propagate(image, xy, values, config).astype(np.float64).ravel()
    np.testing.assert_allclose(A @ w, b, atol=1e-4 * np.abs(b).max())


def test_no_points_is_an_error():
    with pytest.raises(ReconstructionError, match="no sparse points"):
        propagate(np.zeros((8, 8, 3), np.float32), np.zeros((0, 2)), np.zeros(0))


@pytest.fixture(scope="module")
def bracketed_motion(bracketed_burst):
    burst = bracketed_burst.to_burst()
    return burst, structure_from_small_motion(burst).reconstruction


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
    config = SampleConfig()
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
        start, levels = _klt_start(grid, basis, translation[2], from_derotated, tracks, config)
        miss_px = np.linalg.norm(start - true_xy[frame], axis=1)
        rotation_only_miss_px = np.linalg.norm(_apply_homography(from_derotated, grid) - true_xy[frame], axis=1)
        assert np.median(miss_px) < 0.25 * np.median(rotation_only_miss_px)  # the translation is accounted for
        assert levels < config.pyramid_levels
        assert np.mean(miss_px <= config.window_px / 4 * 2**levels) > 0.95
    # without tracks in front of the camera: the rotation alone and every level
    _, levels = _klt_start(grid, basis, translation[2], from_derotated, tracks[:0], config)
    assert levels == config.pyramid_levels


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


def test_grid_samples_make_the_propagated_depth_better(bracketed_burst, bracketed_motion):
    burst, reconstruction = bracketed_motion
    bad_pixel_rate = {}
    for use_samples in (False, True):
        config = InitialDepthConfig(use_samples=use_samples, max_disagreement=0.0)  # every track kept
        points, n_tracks = sparse_points(burst, reconstruction, config)
        assert n_tracks == np.sum(reconstruction.inverse_depth > 0)
        dense = propagate(burst.images[0], points.xy, points.inverse_depth, config.propagation)
        bad_pixel_rate[use_samples] = depth_errors(depth_from_inverse_depth(dense), bracketed_burst.depth).bad_pixel_rate
    assert bad_pixel_rate[True] < bad_pixel_rate[False] - 0.02
    assert bad_pixel_rate[True] < 0.25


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


def test_depth_steps_are_found_between_samples_that_differ_and_near_enough():
    xy = np.array([[0.0, 0.0], [5.0, 0.0], [40.0, 0.0], [45.0, 0.0], [100.0, 0.0]])
    inverse_depth = np.array([1.0, 1.2, 1.0, 1.05, 0.5])
    assert _beside_steps(xy, inverse_depth, 12.0, 0.08).tolist() == [True, True, False, False, False]


def test_samples_beside_a_depth_edge_are_dropped_on_its_nearer_side():
    """A near surface left of x = 100, a far one right of it, and far-side samples that took the near depth."""
    ys, xs = np.mgrid[0:200:6, 0:200:6]
    xy = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    inverse_depth = np.where(xy[:, 0] < 100, 1.0, 0.5)
    fattened = (xy[:, 0] >= 100) & (xy[:, 0] < 108)
    inverse_depth[fattened] = 0.98
    dropped = beside_depth_edges(xy, inverse_depth, 24.0, 0.15)
    assert dropped[fattened].all()
    assert not dropped[xy[:, 0] >= 100 + 8].any()  # the far surface keeps all its own samples
    assert dropped[xy[:, 0] < 100].mean() < 0.25 and not dropped[xy[:, 0] < 60].any()  # a band of the near one
    assert not beside_depth_edges(xy, np.full(len(xy), 0.7), 24.0, 0.15).any()  # no edge, nothing dropped


def test_dropping_the_samples_beside_depth_edges_makes_the_propagated_depth_better(bracketed_burst, bracketed_motion):
    burst, reconstruction = bracketed_motion
    bad_pixel_rate = {}
    for radius in (0.0, SampleConfig().edge_radius_px):
        config = InitialDepthConfig(samples=SampleConfig(edge_radius_px=radius))
        points, _ = sparse_points(burst, reconstruction, config)
        dense = propagate(burst.images[0], points.xy, points.inverse_depth, config.propagation)
        bad_pixel_rate[radius] = depth_errors(depth_from_inverse_depth(dense), bracketed_burst.depth).bad_pixel_rate
    assert bad_pixel_rate[SampleConfig().edge_radius_px] < bad_pixel_rate[0.0] - 0.01


def test_a_flat_frame_gives_no_samples(bracketed_motion):
    burst, reconstruction = bracketed_motion
    flat = dataclasses.replace(burst, images=np.full_like(burst.images, 0.5))
    assert len(triangulate_samples(flat, reconstruction).xy) == 0


def test_points_that_took_the_depth_across_a_colour_edge_disagree_with_their_neighbours():
    """Two textured surfaces meeting at x = 100 (near left, far right); far-side points beside the edge that
    took the near depth are found, and no point away from the edge is lost."""
    rng = np.random.default_rng(3)
    image = np.empty((150, 200, 3), np.float32)
    image[:, :100] = rng.uniform(0.6, 0.7, (150, 100, 3))
    image[:, 100:] = rng.uniform(0.1, 0.2, (150, 100, 3))
    ys, xs = np.mgrid[3:150:6, 3:200:6]
    xy = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    inverse_depth = np.where(xy[:, 0] < 100, 1.0, 0.5)
    wrong = (xy[:, 0] > 100) & (xy[:, 0] < 108) & (xy[:, 1] % 24 == 9)  # every fourth one in the column beside it
    inverse_depth[wrong] = 1.0
    points = SparseDepth(xy, inverse_depth, np.zeros(len(xy)))
    agree = agree_with_neighbours(image, points, 6, 0.1)
    assert not agree[wrong].any()
    assert agree[np.abs(xy[:, 0] - 100) > 12].all()
    uniform = SparseDepth(xy, np.full(len(xy), 0.7), np.zeros(len(xy)))
    assert agree_with_neighbours(image, uniform, 6, 0.1).all()


def test_dropping_the_points_that_disagree_makes_the_propagated_depth_better(bracketed_burst, bracketed_motion):
    burst, reconstruction = bracketed_motion
    bad_pixel_rate, n_points = {}, {}
    for max_disagreement in (0.0, InitialDepthConfig().max_disagreement):
        config = InitialDepthConfig(max_disagreement=max_disagreement)
        points, n_tracks = sparse_points(burst, reconstruction, config)
        assert 0 < n_tracks <= np.sum(reconstruction.inverse_depth > 0)
        dense = propagate(burst.images[0], points.xy, points.inverse_depth, config.propagation)
        bad_pixel_rate[max_disagreement] = depth_errors(depth_from_inverse_depth(dense), bracketed_burst.depth).bad_pixel_rate
        n_points[max_disagreement] = len(points.xy)
    assert n_points[0.1] < n_points[0.0]
    assert bad_pixel_rate[0.1] < bad_pixel_rate[0.0]


def test_the_median_makes_the_propagated_depth_of_a_burst_better(bracketed_burst, bracketed_motion):
    burst, reconstruction = bracketed_motion
    config = InitialDepthConfig()
    points, _ = sparse_points(burst, reconstruction, config)
    dense = propagate(burst.images[0], points.xy, points.inverse_depth, config.propagation)
    filtered = weighted_median(dense, burst.images[0], config.median)

    def bad_pixel_rate(inverse_depth):
        return depth_errors(depth_from_inverse_depth(inverse_depth), bracketed_burst.depth).bad_pixel_rate

    assert bad_pixel_rate(filtered) < bad_pixel_rate(dense)
