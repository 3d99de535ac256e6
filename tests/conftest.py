"""Shared fixtures: small generated bursts with exact ground truth (burstdepth.synth)."""

import numpy as np
import pytest
import torch

from burstdepth.nets import ResidualFlowNet
from burstdepth.pipeline import structure_from_small_motion
from burstdepth.synth import generate_burst, project_reference_points, reference_point_visibility
from burstdepth.types import Tracks


@pytest.fixture(scope="session")
def bracketed_burst():
    """12 frames of 320x240, bracketed, noise sigma 0.02."""
    return generate_burst(seed=11, n_frames=12, width=320, height=240, sigma=0.02, bracketed=True)


@pytest.fixture(scope="session")
def tiny_burst():
    """6 frames of 160x120, constant exposure, noise-free: for quick end-to-end runs."""
    return generate_burst(seed=4, n_frames=6, width=160, height=120, sigma=0.0, bracketed=False)


@pytest.fixture(scope="session")
def true_tracks(bracketed_burst):
    """Exact correspondences of 400 random reference pixels seen in every frame, and their depths."""
    rng = np.random.default_rng(0)
    width, height = bracketed_burst.size
    xy_ref = np.stack([rng.uniform(10, width - 10, 1500), rng.uniform(10, height - 10, 1500)], axis=1)
    points, xy = project_reference_points(bracketed_burst, xy_ref)
    seen = reference_point_visibility(bracketed_burst, points).all(axis=0)
    keep = np.flatnonzero(seen)[:400]
    tracks = Tracks(xy=xy[:, keep], visible=np.ones((xy.shape[0], len(keep)), bool), reference=0)
    return tracks, 1.0 / points[keep, 2]


@pytest.fixture(scope="session")
def bracketed_motion(bracketed_burst):
    """The bracketed burst as the pipeline reads it and its structure from small motion (the estimated cameras)."""
    burst = bracketed_burst.to_burst()
    return burst, structure_from_small_motion(burst).reconstruction


@pytest.fixture(scope="session")
def random_net():
    """Residual-flow networks with every layer random, by seed (an untrained network's last layer is zero)."""

    def make(seed: int) -> ResidualFlowNet:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = ResidualFlowNet()
            torch.nn.init.normal_(net.deconv0.weight, std=0.02)
        return net.eval()

    return make
