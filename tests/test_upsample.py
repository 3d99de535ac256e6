"""Working resolution: downscaling, guided upsampling of the depth, results in the input's pixels."""

import numpy as np
import pytest

from burstdepth.depth.initial import InitialDepthConfig
from burstdepth.depth.samples import SampleConfig
from burstdepth.depth.upsample import downscaled_burst, guided_upsample, working_size
from burstdepth.evaluation import depth_errors
from burstdepth.pipeline import PipelineConfig, estimate_depth, make_photographs


def test_working_size_keeps_the_aspect_and_leaves_small_frames_alone():
    assert working_size((4000, 3000), 1024) == (1024, 768)
    assert working_size((3000, 4000), 1024) == (768, 1024)
    assert working_size((640, 480), 1024) == (640, 480)
    assert working_size((4000, 3000), None) == (4000, 3000)


def _step_scene(edge_x: int):
    """A 240x320 reference with a bright left part up to column edge_x, and inverse depth 2 there, 1 elsewhere."""
    rng = np.random.default_rng(0)
    image = np.full((240, 320, 3), 0.25, np.float32) + rng.normal(0.0, 0.01, (240, 320, 3)).astype(np.float32)
    image[:, :edge_x] += 0.5
    inverse_depth = np.ones((240, 320), np.float32)
    inverse_depth[:, :edge_x] = 2.0
    return np.clip(image, 0, 1), inverse_depth


def test_guided_upsampling_puts_depth_edges_on_image_edges():
    import cv2

    image, truth = _step_scene(edge_x=101)  # not on the 4x coarser grid
    small = cv2.resize(truth, (80, 60), interpolation=cv2.INTER_AREA)
    guided = guided_upsample(small, image)
    bilinear = cv2.resize(small, (320, 240), interpolation=cv2.INTER_LINEAR)
    band = slice(90, 112)
    assert np.abs(guided - truth)[:, band].mean() < 0.5 * np.abs(bilinear - truth)[:, band].mean()
    assert np.abs(guided - truth)[:, 130:].max() < 0.02 and np.abs(guided - truth)[:, :70].max() < 0.02
    assert guided.min() >= 1.0 and guided.max() <= 2.0  # within the input's range


def test_unknown_depth_stays_unknown():
    image, truth = _step_scene(edge_x=160)
    small = np.ones((60, 80), np.float32)
    small[:, :10] = 0.0
    upsampled = guided_upsample(small, image)
    assert np.all(upsampled[:, :36] == 0.0) and np.all(upsampled[:, 44:] > 0.0)
    assert np.all(guided_upsample(np.zeros((60, 80), np.float32), image) == 0.0)


def test_a_downscaled_burst_has_matching_intrinsics(bracketed_burst):
    burst = bracketed_burst.to_burst()
    small, scale = downscaled_burst(burst, (160, 120))
    assert small.images.shape == (12, 120, 160, 3) and scale == (0.5, 0.5)
    assert small.K[0, 0] == pytest.approx(burst.K[0, 0] / 2)
    assert small.K[0, 2] == pytest.approx((burst.K[0, 2] + 0.5) / 2 - 0.5)


def test_depth_at_a_working_size_comes_back_at_the_input_resolution(bracketed_burst):
    burst = bracketed_burst.to_burst()
    # the resampling alone: the samples beside depth edges are dropped within a radius in working pixels,
    # which covers a larger share of a 256-pixel-wide image
    keep_edge_samples = InitialDepthConfig(samples=SampleConfig(edge_radius_px=0.0))
    full = estimate_depth(burst, PipelineConfig(initial_depth=keep_edge_samples), "propagation")
    at_working_size = PipelineConfig(initial_depth=keep_edge_samples, working_long_side=256)
    result = estimate_depth(burst, at_working_size, "propagation")
    assert result.working_size == (256, 192) and full.working_size == (320, 240)
    assert {"downscale", "upsample"} <= set(result.timings_s)
    assert result.inverse_depth.shape == (240, 320)
    np.testing.assert_allclose(result.motion.K, burst.K, atol=1e-9)  # not calibrated: the input's intrinsics
    xy = result.motion.reconstruction.reference_xy
    assert xy[:, 0].max() > 256 and xy[:, 1].max() > 192  # track positions in the input's pixels
    bad = depth_errors(1.0 / result.inverse_depth, bracketed_burst.depth).bad_pixel_rate
    assert bad < depth_errors(1.0 / full.inverse_depth, bracketed_burst.depth).bad_pixel_rate + 0.05

    photographs = make_photographs(burst, result)  # alignment at the input resolution with the upsampled depth
    assert photographs.aligned.codes.shape == (12, 240, 320, 3)
    assert photographs.aligned.valid[1:].mean() > 0.8
