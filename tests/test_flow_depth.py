"""The flow-depth transform and de-rotation against the generator's exact correspondences."""

import cv2
import numpy as np
import pytest

from burstdepth.depth.derotate import derotate
from burstdepth.geometry.camera import pixel_rays, project
from burstdepth.geometry.flow_depth import (
    derotated_translation,
    flow_basis,
    flow_basis_at,
    flow_from_inverse_depth,
    inverse_depth_from_flow,
)
from burstdepth.synth import project_reference_points


def _true_derotated_flow(burst, frame):
    """Flow (H, W, 2) of every reference pixel into the de-rotated frame, from exact correspondences."""
    height, width = burst.depth.shape
    grid = np.stack(np.meshgrid(np.arange(width), np.arange(height)), axis=-1).reshape(-1, 2).astype(float)
    _, xy = project_reference_points(burst, grid)
    R = burst.cam_from_world_R[frame]
    derotated = project(burst.K, pixel_rays(burst.K, xy[frame]) @ R)  # rows of R^T ray
    return (derotated - grid).reshape(height, width, 2)


def _flow_error_px(burst, transform):
    errors = []
    for frame in range(1, burst.n_frames):
        R, t = burst.cam_from_world_R[frame], burst.cam_from_world_t[frame]
        predicted = flow_from_inverse_depth(1.0 / burst.depth, burst.K, derotated_translation(R, t, transform), transform)
        errors.append(np.abs(predicted - _true_derotated_flow(burst, frame)).max())
    return max(errors)


def test_exact_transform_predicts_the_true_flow(tiny_burst):
    assert _flow_error_px(tiny_burst, "exact") <= 0.01


def test_paper_transform_is_its_small_motion_limit(tiny_burst):
    error_px = _flow_error_px(tiny_burst, "paper")
    assert 0.01 < error_px < 1.0


@pytest.mark.parametrize("transform", ["exact", "paper"])
def test_flow_to_inverse_depth_round_trip(transform):
    K = np.array([[500.0, 0, 79.5], [0, 500.0, 59.5], [0, 0, 1]])
    translation = np.array([0.01, -0.004, 0.003])
    w = np.random.default_rng(0).uniform(0.25, 1.0, (120, 160))
    flow = flow_from_inverse_depth(w, K, translation, transform)
    np.testing.assert_allclose(inverse_depth_from_flow(flow, K, translation, transform), w, rtol=1e-5)


@pytest.mark.parametrize("transform", ["exact", "paper"])
def test_the_basis_at_pixels_is_the_basis_map_there(transform):
    K = np.array([[520.0, 0, 31.5], [0, 510.0, 23.5], [0, 0, 1]])
    translation = np.array([0.02, -0.01, 0.03])
    rng = np.random.default_rng(1)
    columns, rows = rng.integers(0, 64, 50), rng.integers(0, 48, 50)
    whole = flow_basis(K, translation, (48, 64), transform)
    np.testing.assert_array_equal(flow_basis_at(K, translation, columns, rows, transform), whole[rows, columns])


def test_orthogonal_flow_carries_no_depth():
    K = np.array([[500.0, 0, 79.5], [0, 500.0, 59.5], [0, 0, 1]])
    flow = np.zeros((2, 2, 2), np.float32)
    flow[..., 1] = 3.0  # perpendicular to a purely horizontal translation
    assert np.allclose(inverse_depth_from_flow(flow, K, np.array([0.01, 0.0, 0.0]), "paper"), 0.0)


def test_derotated_frames_match_the_reference_after_the_true_flow(tiny_burst):
    """De-rotate with the true rotations; sampling at reference pixel + true flow gives the reference colour."""
    burst = tiny_burst.to_burst()
    n = tiny_burst.n_frames
    truth = tiny_burst.true_reconstruction()
    derotated = derotate(burst, truth)
    assert np.array_equal(derotated.images[0], burst.images[0])
    height, width = tiny_burst.depth.shape
    ys, xs = np.mgrid[20 : height - 20, 20 : width - 20]
    for frame in range(1, n):
        flow = _true_derotated_flow(tiny_burst, frame)[ys, xs]
        map_x, map_y = (xs + flow[..., 0]).astype(np.float32), (ys + flow[..., 1]).astype(np.float32)
        sampled = cv2.remap(derotated.images[frame], map_x, map_y, cv2.INTER_LINEAR)
        assert np.median(np.abs(sampled - tiny_burst.clean[0][ys, xs])) < 0.02
        assert derotated.valid[frame].mean() > 0.9
