"""The point filters: depth steps between neighbouring points, and the cross-check against the propagation."""

import numpy as np

from burstdepth.depth.point_filters import agree_with_neighbours, depth_steps
from burstdepth.types import SparseDepth


def test_depth_steps_are_found_between_points_that_differ_and_near_enough():
    """Pairs 12 px apart at most: 1.0 beside 1.2 is a step (nearer: the 1.2), 1.0 beside 1.05 is not; 0.5 is far."""
    xy = np.array([[0.0, 0.0], [5.0, 0.0], [40.0, 0.0], [45.0, 0.0], [100.0, 0.0]])
    inverse_depth = np.array([1.0, 1.2, 1.0, 1.05, 0.5])
    nearer, farther = depth_steps(xy, inverse_depth, 12.0, 0.08)
    assert nearer.tolist() == [False, True, False, False, False]
    assert farther.tolist() == [True, False, False, False, False]


def test_samples_beside_a_depth_edge_are_dropped_on_its_nearer_side():
    """A near surface left of x = 100, a far one right of it, and far-side samples that took the near depth."""
    ys, xs = np.mgrid[0:200:6, 0:200:6]
    xy = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float)
    inverse_depth = np.where(xy[:, 0] < 100, 1.0, 0.5)
    fattened = (xy[:, 0] >= 100) & (xy[:, 0] < 108)
    inverse_depth[fattened] = 0.98
    dropped, _ = depth_steps(xy, inverse_depth, 24.0, 0.15)
    assert dropped[fattened].all()
    assert not dropped[xy[:, 0] >= 100 + 8].any()  # the far surface keeps all its own samples
    assert dropped[xy[:, 0] < 100].mean() < 0.25 and not dropped[xy[:, 0] < 60].any()  # a band of the near one
    assert not any(side.any() for side in depth_steps(xy, np.full(len(xy), 0.7), 24.0, 0.15))  # no edge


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
