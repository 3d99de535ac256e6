"""Shared fixtures: small generated bursts with exact ground truth (burstdepth.synth)."""

import pytest

from burstdepth.synth import generate_burst


@pytest.fixture(scope="session")
def bracketed_burst():
    """12 frames of 320x240, bracketed, noise sigma 0.02."""
    return generate_burst(seed=11, n_frames=12, width=320, height=240, sigma=0.02, bracketed=True)


@pytest.fixture(scope="session")
def tiny_burst():
    """6 frames of 160x120, constant exposure, noise-free: for quick end-to-end runs."""
    return generate_burst(seed=4, n_frames=6, width=160, height=120, sigma=0.0, bracketed=False)
