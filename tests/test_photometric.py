"""Dense photometric depth (burstdepth.depth.photometric) against synthetic ground truth."""

from dataclasses import replace

import numpy as np
import pytest

from burstdepth.depth.photometric import (
    PhotometricConfig,
    fused_depth,
    photometric_confidence,
    photometric_depth,
    pixel_cost,
    sample_frame,
    semi_global,
    with_noise_levels,
    working_frames,
)
from burstdepth.evaluation import depth_errors
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth
from burstdepth.synth import generate_burst


@pytest.fixture(scope="module")
def true_geometry():
    """A small bracketed burst with its true cameras and inverse depth (metres)."""
    synthetic = generate_burst(seed=2, n_frames=8, width=128, height=96, sigma=0.01)
    burst = synthetic.to_burst().as_float()
    return burst, synthetic.true_reconstruction(), (1.0 / synthetic.depth).astype(np.float32)


@pytest.fixture(scope="module")
def far_wall_run():
    """A weakly textured wall behind near objects (where the propagation fails) through the pipeline, the depth
    the cost volume reads (the plane where the tracks miss the wall: tests/test_plane_fill.py)."""
    synthetic = generate_burst(seed=106, n_frames=16, width=320, height=240, sigma=0.02, scene_kind="far_wall")
    config = replace(PipelineConfig(), photometric=PhotometricConfig(plane_fill_radius=0.0))
    return synthetic, estimate_depth(synthetic.to_burst(), config=config, method="photometric")


def _bad_pixels(inverse_depth, truth) -> float:
    return depth_errors(depth_from_inverse_depth(inverse_depth), truth).bad_pixel_rate


def test_a_plane_is_sampled_by_its_homography_as_by_the_per_pixel_warp(true_geometry):
    burst, cameras, _ = true_geometry
    frames = working_frames(burst, cameras, 1.0)
    plane = np.full(frames.encoded.shape[1:], 0.4, np.float32)
    by_homography, usable = sample_frame(frames, 3, 0.4)
    by_remap, usable_remap = sample_frame(frames, 3, plane)
    both = (usable > 0) & (usable_remap > 0)
    assert both.mean() > 0.8 and np.abs(usable - usable_remap).mean() < 0.01
    assert np.abs(by_homography - by_remap)[both].max() < 1e-3


def test_the_photometric_cost_is_least_at_the_true_depth(true_geometry):
    burst, cameras, inverse_depth = true_geometry
    frames = with_noise_levels(working_frames(burst, cameras, 1.0), inverse_depth)
    cost = {scale: float(pixel_cost(frames, inverse_depth * np.float32(scale)).mean())
            for scale in (0.5, 0.8, 1.0, 1.25, 2.0)}
    assert cost[1.0] < min(cost[0.8], cost[1.25]) and cost[1.0] < 0.75 * min(cost[0.5], cost[2.0])
    # a float64 depth (as NumPy's promotion can give) is costed as its float32 copy
    assert np.allclose(pixel_cost(frames, inverse_depth.astype(np.float64)), pixel_cost(frames, inverse_depth))


def test_semi_global_aggregation_carries_evidence_across_a_flat_region():
    """One column knows its label; along the rows the paths carry it over the flat rest (one colour)."""
    volume = np.zeros((4, 9, 5), np.float32)
    volume[:, 0, :] = 1.0
    volume[:, 0, 3] = 0.0
    guide = np.full((4, 9, 3), 0.5, np.float32)
    config = PhotometricConfig(small_step=0.1, large_step=0.5)
    aggregated = semi_global(volume, guide, config)
    assert np.all(np.argmin(aggregated, axis=-1) == 3)
    # a colour edge lowers the penalty of a label step there: the evidence crosses it less
    edged = guide.copy()
    edged[:, 5:] = 0.0
    crossing = semi_global(volume, edged, config)
    margin = np.diff(np.sort(aggregated, axis=-1)[..., :2], axis=-1)[..., 0]
    crossing_margin = np.diff(np.sort(crossing, axis=-1)[..., :2], axis=-1)[..., 0]
    assert np.all(crossing_margin[:, 6:] < margin[:, 6:])


def test_fused_depth_blends_the_points_in_and_follows_the_frames_elsewhere():
    """Left half: points at w = 1 every 4 px over a dense term of 0.8; the right half (another colour) has no
    point and a dense term of 0.5."""
    reference = np.full((40, 60, 3), 0.2, np.float32)
    reference[:, 30:] = 0.8
    rows, cols = np.mgrid[2:40:4, 2:28:4]
    points_xy = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(float)
    dense = np.where(np.arange(30)[None, :] < 15, 0.8, 0.5).repeat(20, axis=0).astype(np.float32)  # half size
    fused = fused_depth(reference, points_xy, np.ones(len(points_xy)), dense, dense_weight=1.0)
    assert 0.81 < fused[:, :28].mean() < 1.0  # the points pull the dense term towards them
    assert np.allclose(fused[:, 33:], 0.5, atol=0.02)  # the dense term decides where there is no point


def test_photometric_depth_reads_the_far_wall_the_propagation_misses(far_wall_run):
    synthetic, result = far_wall_run
    propagated = _bad_pixels(result.initial.inverse_depth, synthetic.depth)
    photometric = _bad_pixels(result.inverse_depth, synthetic.depth)
    assert result.method == "photometric" and "photometric" in result.timings_s
    assert photometric < 0.75 * propagated
    assert result.confidence is not None and result.confidence.shape == synthetic.depth.shape
    # the confident pixels are the better ones: far fewer of them are bad
    depth = depth_from_inverse_depth(result.inverse_depth)
    bad = np.abs(depth * depth_errors(depth, synthetic.depth).scale - synthetic.depth) > 0.1 * synthetic.depth.max()
    confident = result.confidence >= 0.5
    assert 0.005 < confident.mean() < 1.0
    assert bad[confident].mean() < 0.25 * bad[~confident].mean()


def test_a_result_that_fits_the_frames_worse_than_the_start_is_not_returned(true_geometry):
    """The true depth as the start and sparse points that pull it to a wrong plane (the frames' term barely
    weighed): the propagated depth stays."""
    burst, cameras, inverse_depth = true_geometry
    rows, cols = np.mgrid[4:96:4, 4:128:4]
    points_xy = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(float)
    wrong = np.full(len(points_xy), 2.0 * float(np.median(inverse_depth)))
    result = photometric_depth(burst, cameras, points_xy, wrong, inverse_depth, PhotometricConfig(labels=16, dense_weight=1e-3))
    assert result.confidence is None and "propagated depth is kept" in result.note
    assert result.inverse_depth is inverse_depth


def test_photometric_settings_are_checked():
    for bad in ({"scale": 0.0}, {"scale": 1.5}, {"labels": 2}, {"small_step": 1.0, "large_step": 0.5},
                {"edge_contrast": 0.0}, {"dense_weight": -1.0}, {"cost_cap": 0.0}, {"plane_fill_radius": -0.1},
                {"plane_fill_radius": 1.0}):
        with pytest.raises(ValueError, match="photometric"):
            replace(PhotometricConfig(), **bad)


def test_the_confidence_needs_a_distinct_winner_agreement_and_frames_that_fit():
    """Four pixels of a 16-label volume: a clear winner; no winner (a textureless patch: every label costs the
    same); a clear winner the fused depth lies 3 labels from; a clear winner where the frames disagree beyond
    their noise (a moving object: the mean sample cost near its cap)."""
    volume = np.ones((1, 4, 16), np.float32)
    volume[0, [0, 2, 3], 5] = 0.0  # the runner-up a whole unit above the winner
    winner = np.array([[5.0, 5.0, 5.0, 5.0]], np.float32)
    fused = winner + np.array([[0.0, 0.0, 3.0, 0.0]], np.float32)
    sample_cost = np.array([[0.2, 0.2, 0.2, 1.0]], np.float32)

    def blocks(pixels: np.ndarray) -> np.ndarray:  # each pixel a 3x3 block: constant over the 3x3 pooling
        return np.repeat(np.repeat(pixels, 3, axis=0), 3, axis=1)

    confidence = photometric_confidence(blocks(volume), blocks(winner), blocks(fused), blocks(sample_cost),
                                        label_step=1.0)[1, 1::3]
    assert confidence[0] > 0.95
    assert confidence[1] == 0.0
    assert confidence[2] < 0.05 and confidence[3] < 0.05


def test_a_moving_object_gets_low_confidence():
    """The photometric model cannot hold where an object moves: no depth of it fits every frame."""
    synthetic = generate_burst(seed=0, n_frames=12, width=320, height=240, sigma=0.02, bracketed=False)
    rng = np.random.default_rng(5)
    patch = (rng.uniform(0, 255, (12, 12, 3)).repeat(4, 0).repeat(4, 1)).astype(np.uint8)  # 48 px, blocky texture
    frames = synthetic.frames.copy()
    region = np.zeros(frames.shape[1:3], bool)
    for i in range(len(frames)):
        x, y = 120 + 3 * i, 96 + 2 * i  # 3.6 px per frame from the reference, frame 0
        frames[i, y:y + 48, x:x + 48] = patch
        region[y:y + 48, x:x + 48] = True
    burst = replace(synthetic, frames=frames).to_burst()
    confidence = estimate_depth(burst, method="photometric").confidence
    assert confidence[region].mean() < 0.5 * confidence[~region].mean()
    assert np.mean(confidence[region] >= 0.5) < 0.1
