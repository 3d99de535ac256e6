"""Tests that sparse points pass before they are propagated: depth steps between neighbours, and agreement
with what the other points propagate to.

**Beyond** the paper. A KLT window that straddles a depth edge follows a blend of both surfaces' motions (or
the nearer outline), and the fit's residuals do not reveal it: such a point takes the depth of the surface
across the edge, and the propagation's data weight paints that depth over the surface it lies on. Both tests
find such points (docs/init_depth.md, variants "edge samples kept" and "all points kept"; docs/findings.md).
"""

import cv2
import numpy as np
from scipy.spatial import cKDTree

from ..types import SparseDepth
from .propagation import PropagationConfig, nearest_pixels, propagate

_CROSS_CHECK_DOWNSCALE = 2  # the cross-validating propagations run on the reference reduced this many times


def depth_steps(xy: np.ndarray, inverse_depth: np.ndarray, radius_px: float, step: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """The points on either side of a depth step: (nearer, farther), (P,) bool each.

    Two points at most ``radius_px`` apart straddle a step where the smaller inverse depth is below
    ``1 - step`` times the larger, ``w_near (1 - step) > w_far``; the point of the larger is on its nearer
    side, the other on its farther side (a point can be both, beside two steps).

    Args:
        xy: (P, 2) reference pixel positions.
        inverse_depth: (P,) positive inverse depths.
        radius_px: how far to look, pixels.
        step: relative step in [0, 1).

    >>> nearer, farther = depth_steps(np.array([[0.0, 0], [5, 0], [50, 0]]), np.array([1.0, 0.5, 1.0]), 10.0, 0.15)
    >>> nearer.tolist(), farther.tolist()
    ([True, False, False], [False, True, False])
    """
    pairs = cKDTree(xy).query_pairs(radius_px, output_type="ndarray")
    first, second = pairs[:, 0], pairs[:, 1]
    first_nearer = inverse_depth[first] * (1.0 - step) > inverse_depth[second]
    second_nearer = inverse_depth[second] * (1.0 - step) > inverse_depth[first]
    nearer, farther = np.zeros(len(xy), bool), np.zeros(len(xy), bool)
    nearer[first[first_nearer]] = True
    nearer[second[second_nearer]] = True
    farther[second[first_nearer]] = True
    farther[first[second_nearer]] = True
    return nearer, farther


def agree_with_neighbours(reference: np.ndarray, points: SparseDepth, spacing_px: int, max_disagreement: float,
                          config: PropagationConfig = PropagationConfig()) -> np.ndarray:
    """(P,) bool: the points whose inverse depth the propagation of the other points reproduces (cross-validation).

    The points are split into four folds by the parity of the ``spacing_px`` cell they lie in (so a point's
    nearest neighbours on the sampling grid are in other folds); each fold is left out in turn, the others are
    propagated (on the reference reduced _CROSS_CHECK_DOWNSCALE times), and a left-out point agrees when its
    inverse depth w and the propagated one w' at its pixel satisfy ``|w' / w - 1| <= max_disagreement``. A fold
    that holds every point is not tested. The colour-guided propagation of a point's neighbours fills its pixel
    from its own side of a colour edge, so it disagrees with a point that took the depth across the edge.

    Args:
        reference: (H, W, 3) float32 RGB in [0, 1], the reference frame.
        points: the sparse points, positive inverse depths.
        spacing_px: side of the cells that assign the folds, px (the grid samples' spacing).
        max_disagreement: largest relative difference of a point from its cross-validated value.
        config: the propagation's settings.
    """
    height, width = reference.shape[:2]
    fold = (points.xy[:, 0] // spacing_px).astype(int) % 2 + 2 * ((points.xy[:, 1] // spacing_px).astype(int) % 2)
    downscale = _CROSS_CHECK_DOWNSCALE
    height, width = height // downscale, width // downscale
    reference = cv2.resize(reference, (width, height), interpolation=cv2.INTER_AREA)
    xy = (points.xy + 0.5) / downscale - 0.5  # on the reduced reference
    rows, columns = nearest_pixels(points.xy, (height, width), downscale)
    agree = np.ones(len(points.xy), bool)
    for left_out in range(4):
        held = fold == left_out
        if held.all() or not held.any():
            continue  # every point in one fold (a tiny set): nothing to validate it against
        dense = propagate(reference, xy[~held], points.inverse_depth[~held], config)
        cross_validated = dense[rows[held], columns[held]]
        agree[held] = np.abs(cross_validated / points.inverse_depth[held] - 1.0) <= max_disagreement
    return agree
