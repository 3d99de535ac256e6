"""The benchmarks' experiments (benchmarks/experiments): the flow pyramid, the rotation-averaged network and
the dense photometric designs."""

import numpy as np
import pytest
import torch

from benchmarks.experiments.flow_pyramid import pyramid_levels, refine_flow_pyramid
from benchmarks.experiments.photometric import (
    candidate_depth,
    gauss_newton_depth,
    linearised,
    semi_global_depth,
    swept_depth,
)
from benchmarks.experiments.rotation_average import RotationAveraged
from burstdepth.depth.photometric import PhotometricConfig, with_noise_levels, working_frames
from burstdepth.nets import DataConfig, load_default, stack_input, validation_set
from burstdepth.nets.data import FINETUNE
from burstdepth.synth import generate_burst


def _images(batch, name):
    return torch.from_numpy(getattr(batch, name)).permute(0, 3, 1, 2).contiguous()


@pytest.fixture(scope="module")
def hand_held_pairs():
    """Hand-held errors (0.5-1 px, bled across edges) on 192 px bracketed pairs."""
    return validation_set(DataConfig(crop=192), seed=4243, size=4, mode=FINETUNE)


def test_pyramid_of_one_level_is_one_pass(hand_held_pairs, random_net):
    net = random_net(3)
    reference, target, flow = (_images(hand_held_pairs, name) for name in ("reference", "target", "initial_flow"))
    with torch.no_grad():
        one_pass = flow + net(stack_input(reference, target, flow))
        assert torch.equal(refine_flow_pyramid(net, reference, target, flow, levels=1), one_pass)


def test_pyramid_brings_each_levels_correction_to_full_size_pixels():
    """A 'network' that always answers (1, -0.5) px: level k's answer is 2^k full-size pixels."""

    def constant(x):
        residual = torch.zeros(x.shape[0], 2, *x.shape[2:])
        residual[:, 0], residual[:, 1] = 1.0, -0.5
        return residual

    reference = torch.rand(2, 3, 64, 96)
    flow = torch.full((2, 2, 64, 96), 0.25)
    refined = refine_flow_pyramid(constant, reference, reference, flow, levels=3)
    expected = 0.25 + (1 + 2 + 4) * torch.tensor([1.0, -0.5]).view(1, 2, 1, 1)
    assert torch.allclose(refined, expected.expand_as(refined), atol=1e-5)


def test_pyramid_levels_must_fit_the_image(random_net):
    reference, flow = torch.rand(1, 3, 6, 6), torch.zeros(1, 2, 6, 6)
    with pytest.raises(ValueError, match="at least 1 level"):
        refine_flow_pyramid(random_net(0), reference, reference, flow, levels=0)
    with pytest.raises(ValueError, match="use fewer"):
        refine_flow_pyramid(random_net(0), reference, reference, flow, levels=4)  # 6 -> 3 -> 2 -> 1 px


def test_shipped_weights_as_a_pyramid_beat_one_pass_on_hand_held_bracketed_pairs(hand_held_pairs):
    predictor = load_default()
    reference, target, flow = (_images(hand_held_pairs, name) for name in ("reference", "target", "initial_flow"))
    levels = pyramid_levels(192, 192)

    def epe(refined):
        return np.linalg.norm(refined.permute(0, 2, 3, 1).numpy() - hand_held_pairs.flow, axis=-1).mean()

    one_pass = epe(flow + predictor(stack_input(reference, target, flow)))
    pyramid = epe(refine_flow_pyramid(predictor, reference, target, flow, levels))
    assert levels == 3 and pyramid < 0.9 * one_pass


def test_rotation_averaging_cancels_what_does_not_rotate_and_keeps_what_does():
    """A 'network' answering a constant bias plus the flow channels: the bias cancels, the flow stays."""

    def biased(x):
        return x[:, 6:8] + torch.tensor([0.05, -0.02]).view(1, 2, 1, 1)

    x = torch.rand(1, 8, 10, 14)
    np.testing.assert_allclose(RotationAveraged(biased)(x).numpy(), x[:, 6:8].numpy(), atol=1e-6)


@pytest.fixture(scope="module")
def true_geometry():
    """A small bracketed burst with its true cameras and inverse depth (metres)."""
    synthetic = generate_burst(seed=2, n_frames=8, width=128, height=96, sigma=0.01)
    burst = synthetic.to_burst().as_float()
    return burst, synthetic.true_reconstruction(), (1.0 / synthetic.depth).astype(np.float32)


def test_photometric_cost_is_least_near_the_true_depth(true_geometry):
    burst, cameras, inverse_depth = true_geometry
    frames = with_noise_levels(working_frames(burst, cameras, 1.0), inverse_depth)
    cost_at = {scale: linearised(frames, inverse_depth * np.float32(scale)).cost
               for scale in (0.7, 1.0, 1.4)}
    assert cost_at[1.0] < min(cost_at[0.7], cost_at[1.4])
    # the Gauss-Newton normal equations point towards the truth from a depth that is too near
    normal = linearised(frames, inverse_depth * np.float32(1.4))
    step = -normal.gradient / np.maximum(normal.hessian, 1e-9)
    textured = normal.hessian > np.percentile(normal.hessian, 75)
    assert np.median(step[textured]) < 0


def test_photometric_designs_give_positive_depths_at_their_scale(true_geometry):
    burst, cameras, inverse_depth = true_geometry
    start = np.full_like(inverse_depth, np.median(inverse_depth))
    refined, cost_before, cost_after = gauss_newton_depth(burst, cameras, start)
    assert refined.shape == inverse_depth.shape and cost_after <= cost_before
    swept = swept_depth(burst, cameras, start, inverse_depth.ravel(), n_labels=8)
    chosen = candidate_depth(burst, cameras, start)
    for depth in (refined, swept, chosen):
        assert np.all(np.isfinite(depth)) and depth.min() > 0
    assert swept.shape == chosen.shape == (48, 64)
    semi_global_result = semi_global_depth(burst, cameras, start, inverse_depth.ravel(), PhotometricConfig(labels=8))
    assert semi_global_result.shape == (48, 64) and np.all(np.isfinite(semi_global_result))
    assert semi_global_result.min() >= 0  # labels reach infinity (w = 0)

