"""The initial depth's points (tracks, samples, filters) and its propagation, against the generator's exact depth."""

import numpy as np

from burstdepth.depth.initial import InitialDepthConfig, sparse_points
from burstdepth.depth.median_filter import weighted_median
from burstdepth.depth.propagation import propagate
from burstdepth.depth.samples import SampleConfig
from burstdepth.evaluation import depth_errors
from burstdepth.outputs import depth_from_inverse_depth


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


def test_dropping_the_samples_beside_depth_edges_makes_the_propagated_depth_better(bracketed_burst, bracketed_motion):
    burst, reconstruction = bracketed_motion
    bad_pixel_rate = {}
    for radius in (0.0, SampleConfig().edge_radius_px):
        config = InitialDepthConfig(samples=SampleConfig(edge_radius_px=radius))
        points, _ = sparse_points(burst, reconstruction, config)
        dense = propagate(burst.images[0], points.xy, points.inverse_depth, config.propagation)
        bad_pixel_rate[radius] = depth_errors(depth_from_inverse_depth(dense), bracketed_burst.depth).bad_pixel_rate
    assert bad_pixel_rate[SampleConfig().edge_radius_px] < bad_pixel_rate[0.0] - 0.01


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
