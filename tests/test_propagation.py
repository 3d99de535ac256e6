"""Colour-guided propagation: known answers on flat scenes, colour edges and the full linear system."""

import numpy as np
import pytest

from burstdepth.depth.propagation import PropagationConfig, _system, propagate, splat
from burstdepth.errors import ReconstructionError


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
    count, mean = splat(xy, values, (96, 128), scale=1.0)
    A, b = _system(image, count, mean, config)
    w = propagate(image, xy, values, config).astype(np.float64).ravel()
    np.testing.assert_allclose(A @ w, b, atol=1e-4 * np.abs(b).max())


def test_no_points_is_an_error():
    with pytest.raises(ReconstructionError, match="no sparse points"):
        propagate(np.zeros((8, 8, 3), np.float32), np.zeros((0, 2)), np.zeros(0))


def test_the_configuration_is_validated():
    with pytest.raises(ValueError, match="must be positive"):
        PropagationConfig(colour_sigma=0.0)
    with pytest.raises(ValueError, match="at least 1"):
        PropagationConfig(max_iterations=0)
