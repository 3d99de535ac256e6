"""The plane fitted where the tracks miss the scene (burstdepth.depth.plane_fill) against synthetic ground truth."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from burstdepth.depth.photometric import PhotometricConfig, with_noise_levels, working_frames
from burstdepth.depth.plane_fill import fit_plane, plane_inverse_depth
from burstdepth.evaluation import bad_pixel_mask
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth, untracked_mask, untracked_pixels
from burstdepth.synth import generate_burst

WALL_DEPTH_M = 2.5  # the far_wall scenes' near objects end at 2 m, the wall starts beyond 3 m


@pytest.fixture(scope="module")
def far_wall():
    """A weakly textured wall behind near objects: the burst and the wall's pixels."""
    synthetic = generate_burst(seed=106, n_frames=16, width=320, height=240, sigma=0.02, scene_kind="far_wall")
    return synthetic, synthetic.depth > WALL_DEPTH_M


def test_the_frames_show_the_walls_plane_from_a_start_far_off(far_wall):
    synthetic, wall = far_wall
    frames = working_frames(synthetic.to_burst().as_float(), synthetic.true_reconstruction(), 0.5)
    truth = cv2.resize((1.0 / synthetic.depth).astype(np.float32), frames.size, interpolation=cv2.INTER_AREA)
    frames = with_noise_levels(frames, truth)
    region = cv2.erode(cv2.resize(wall.astype(np.uint8), frames.size, interpolation=cv2.INTER_NEAREST),
                       np.ones((5, 5), np.uint8)) > 0
    wall_inverse_depth = float(np.median(truth[region]))
    for start in (0.6, 1.6):  # the near objects' depth is about 1.7 times the wall's inverse depth
        plane = fit_plane(frames, region, start * wall_inverse_depth)
        fitted = plane_inverse_depth(plane, region.shape)
        assert np.median(np.abs(fitted[region] - truth[region]) / truth[region]) < 0.03


def test_no_plane_from_a_featureless_region_or_too_few_pixels(far_wall):
    synthetic, wall = far_wall
    burst = synthetic.to_burst().as_float()
    flat = replace(burst, images=np.full_like(burst.images, 0.5))
    frames = with_noise_levels(working_frames(flat, synthetic.true_reconstruction(), 0.5),
                               np.full((120, 160), 0.3, np.float32))
    assert fit_plane(frames, np.ones((120, 160), bool), 0.3) is None
    few = np.zeros((120, 160), bool)
    few[:10, :10] = True
    assert fit_plane(frames, few, 0.3) is None


def test_where_the_tracks_miss_the_wall_the_pipeline_takes_it_as_one_plane(far_wall):
    synthetic, wall = far_wall
    burst = synthetic.to_burst()
    unfilled_config = replace(PipelineConfig(), photometric=PhotometricConfig(plane_fill_radius=0.0))
    unfilled = estimate_depth(burst, config=unfilled_config, method="photometric")
    filled = estimate_depth(burst, method="photometric")
    assert untracked_pixels(filled).mean() > 0.25 and any("taken as one plane" in warning for warning in filled.warnings)
    assert not any("taken as one plane" in warning for warning in unfilled.warnings)
    region = untracked_mask(filled.initial.points.xy, wall.shape, PhotometricConfig().plane_fill_radius)
    assert np.array_equal(filled.inverse_depth[~region], unfilled.inverse_depth[~region])
    bad = {name: bad_pixel_mask(depth_from_inverse_depth(result.inverse_depth), synthetic.depth)
           for name, result in (("unfilled", unfilled), ("filled", filled))}
    assert bad["filled"].mean() < 0.75 * bad["unfilled"].mean()
    assert bad["filled"][region & wall].mean() < 0.5 * bad["unfilled"][region & wall].mean()
    # still flagged: the plane is a guess the tracks do not confirm
    assert not filled.reliable and filled.confidence[region].max() <= 0.1
