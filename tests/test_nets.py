"""The residual-flow network, its generated training data, its training loop and its weights files."""

import csv
import dataclasses
import shutil

import numpy as np
import pytest
import torch

from burstdepth.errors import BurstDepthError
from burstdepth.nets import (
    FINETUNE,
    PAPER_PARAMETER_COUNT,
    PRETRAIN,
    DataConfig,
    PairGenerator,
    ResidualFlowNet,
    ResidualFlowPredictor,
    TrainConfig,
    WeightsError,
    input_from_numpy,
    load_default,
    load_weights,
    normalise_input,
    read_weights,
    save_weights,
    stack_input,
    train,
    validation_set,
    warp_bilinear,
)
from burstdepth.nets.model import _has_fused_convolution, bfloat16_is_fast
from burstdepth.nets.train import _validate, end_point_error
from burstdepth.types import INPUT_NORMALISATIONS

SMALL_POOL = {"crop": 48, "n_textures": 6, "texture_size": 96}  # a small texture pool: fast to build
SMALL_DATA = DataConfig(**SMALL_POOL)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """These tensors are tiny: one thread is fastest, and immune to other processes on the cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def generator():
    return PairGenerator(SMALL_DATA, np.random.default_rng(0))


@pytest.fixture(scope="module")
def pairs(generator):
    return generator.batch(np.random.default_rng(1), 12, PRETRAIN)


def _images(batch, name):
    return torch.from_numpy(getattr(batch, name)).permute(0, 3, 1, 2).contiguous()


def test_parameter_count_is_the_papers():
    # conv1 8*32*49+32, conv2 32*64*49+64, deconv2 64*32*49+32, deconv1 32*16*49+16, deconv0 16*2*49+2
    assert PAPER_PARAMETER_COUNT == 12_576 + 100_416 + 100_384 + 25_104 + 1_570 == 240_050
    assert sum(p.numel() for p in ResidualFlowNet().parameters()) == PAPER_PARAMETER_COUNT


def test_untrained_net_keeps_the_initial_flow_and_shapes_are_kept():
    out = ResidualFlowNet()(torch.rand(2, 8, 20, 30))
    assert out.shape == (2, 2, 20, 30) and out.dtype == torch.float32
    assert torch.count_nonzero(out) == 0


@pytest.mark.parametrize("bfloat16", [False, True])
def test_predictor_returns_float32_residual(bfloat16, random_net):
    predictor = ResidualFlowPredictor(random_net(0), bfloat16=bfloat16)
    out = predictor(torch.rand(1, 8, 24, 40))
    assert out.shape == (1, 2, 24, 40) and out.dtype == torch.float32 and out.is_contiguous()
    assert not out.requires_grad


@pytest.mark.skipif(not bfloat16_is_fast(torch.device("cpu")), reason="no AMX: the bfloat16 path is not used here")
def test_bfloat16_path_is_close_to_float32(pairs, random_net):
    net = random_net(1)
    x = stack_input(_images(pairs, "reference"), _images(pairs, "target"), _images(pairs, "initial_flow"))
    with torch.no_grad():
        exact = net(x)
    fast = ResidualFlowPredictor(net, bfloat16=True)(x)
    assert exact.abs().mean() > 0.1  # a residual of a few tenths of a pixel, as a trained net gives
    assert torch.linalg.vector_norm(fast - exact, dim=1).mean() < 0.01  # pixels
    assert (fast - exact).abs().max() < 0.1


@pytest.mark.skipif(not _has_fused_convolution(), reason="no fused oneDNN bfloat16 convolution here")
def test_fused_relu_gives_the_unfused_result_exactly(random_net):
    predictor = ResidualFlowPredictor(random_net(3), bfloat16=True)
    x = torch.rand(1, 8, 24, 40)
    fused = predictor(x)
    predictor.fused_relu = False
    assert torch.equal(fused, predictor(x))


def test_per_image_normalisation_removes_exposure_and_colour_gains():
    rng = torch.Generator().manual_seed(0)
    x = torch.rand(2, 8, 20, 30, generator=rng)
    changed = x.clone()
    changed[:, 3:6] = 0.3 * x[:, 3:6] + torch.tensor([0.05, 0.1, 0.0]).view(1, 3, 1, 1)  # target: darker, offset
    assert torch.allclose(normalise_input(changed), normalise_input(x), atol=1e-5)
    assert not torch.allclose(normalise_input(changed, "imagenet"), normalise_input(x, "imagenet"), atol=1e-2)
    assert torch.equal(normalise_input(x)[:, 6:], x[:, 6:] / 10.0)  # the flow only scaled, in either mode
    flat = torch.full((1, 8, 5, 5), 0.5)
    assert torch.isfinite(normalise_input(flat)).all()  # a featureless image does not divide by zero
    with pytest.raises(ValueError, match="normalisation"):
        normalise_input(x, "unknown")


def test_weights_files_keep_their_input_normalisation(tmp_path):
    for mode in INPUT_NORMALISATIONS:
        save_weights(ResidualFlowNet(mode), tmp_path / f"{mode}.pt", {"stage": "test"})
        assert read_weights(tmp_path / f"{mode}.pt")[0].input_normalisation == mode
    blob = torch.load(tmp_path / "per_image.pt", weights_only=True)
    del blob["metadata"]["input_normalisation"]  # a file from before the choice existed
    torch.save(blob, tmp_path / "older.pt")
    assert read_weights(tmp_path / "older.pt")[0].input_normalisation == "imagenet"
    blob["metadata"]["input_normalisation"] = "something else"
    torch.save(blob, tmp_path / "newer.pt")
    with pytest.raises(WeightsError, match="input normalisation"):
        read_weights(tmp_path / "newer.pt")


def test_warp_by_integer_flow_is_an_exact_shift():
    image = torch.rand(1, 3, 10, 12, dtype=torch.float64)
    flow = torch.zeros(1, 2, 10, 12, dtype=torch.float64)
    flow[:, 0], flow[:, 1] = 2.0, -1.0  # out(x, y) = image(x + 2, y - 1)
    out = warp_bilinear(image, flow)
    assert torch.equal(out[..., 1:, :-2], image[..., :-1, 2:])


def test_warp_gradcheck():
    generator = torch.Generator().manual_seed(0)
    image = torch.rand(1, 2, 5, 6, dtype=torch.float64, generator=generator, requires_grad=True)
    flow = (torch.rand(1, 2, 5, 6, dtype=torch.float64, generator=generator) * 2.6 - 1.3).requires_grad_()
    assert torch.autograd.gradcheck(warp_bilinear, (image, flow))


def test_input_from_numpy_stacks_reference_warped_target_and_flow():
    rng = np.random.default_rng(0)
    reference, target = rng.random((2, 6, 8, 3), dtype=np.float32)
    flow = np.zeros((6, 8, 2), np.float32)
    flow[..., 0] = 1.0
    x = input_from_numpy(reference, target, flow)
    assert x.shape == (1, 8, 6, 8) and x.dtype == torch.float32
    np.testing.assert_array_equal(x[0, :3].permute(1, 2, 0).numpy(), reference)
    # float32 grid_sample normalises coordinates and back, off by ~1e-7 px
    np.testing.assert_allclose(x[0, 3:6, :, :-1].permute(1, 2, 0).numpy(), target[:, 1:], atol=1e-6)
    np.testing.assert_array_equal(x[0, 6:].permute(1, 2, 0).numpy(), flow)


def test_training_pairs_have_exact_flow(generator):
    """Warping the target back by the flow reproduces the reference wherever it is visible."""
    for mode in (PRETRAIN, FINETUNE):
        pairs = generator.batch(np.random.default_rng(2), 8, mode)
        assert pairs.visible.mean() > 0.5
    # Compare before photometric jitter and noise: the albedo images of the same geometry.
    rendered = [generator._geometry(np.random.default_rng(seed)) for seed in range(8)]
    reference, target, flow, _, visible = (np.stack(parts) for parts in zip(*rendered))

    def error(flow_used):  # (B, H, W) largest channel difference between reference and warped target
        back = warp_bilinear(torch.from_numpy(target).permute(0, 3, 1, 2),
                             torch.from_numpy(flow_used).permute(0, 3, 1, 2))
        return np.abs(back.permute(0, 2, 3, 1).numpy() - reference).max(axis=-1)

    exact = error(flow)
    assert exact[visible].mean() < 0.006  # bilinear resampling of the target is all that remains
    assert np.percentile(exact[visible], 99) < 0.05
    assert exact[~visible].mean() > 5 * exact[visible].mean()  # occlusions do differ
    assert error(flow + np.float32(0.5))[visible].mean() > 3 * exact[visible].mean()  # 0.5 px off is visible


def test_training_flow_is_hand_held_sized_and_initial_flow_is_degraded(pairs):
    magnitude = np.linalg.norm(pairs.flow, axis=-1)
    assert np.mean(magnitude < 10.0) > 0.9
    assert np.median(magnitude) > 1.0
    assert 0.2 < pairs.initial_epe < 2.0
    assert pairs.reference.dtype == pairs.target.dtype == pairs.flow.dtype == pairs.initial_flow.dtype == np.float32
    assert pairs.reference.min() >= 0.0 and pairs.reference.max() <= 1.0


def test_pairs_are_deterministic_per_seed_and_modes_share_geometry(generator, pairs):
    again = generator.batch(np.random.default_rng(1), 12, PRETRAIN)
    np.testing.assert_array_equal(again.reference, pairs.reference)
    np.testing.assert_array_equal(again.initial_flow, pairs.initial_flow)
    other = generator.batch(np.random.default_rng(2), 12, PRETRAIN)
    assert np.abs(other.flow - pairs.flow).mean() > 0.5
    bracketed = generator.batch(np.random.default_rng(1), 12, FINETUNE)
    np.testing.assert_array_equal(bracketed.flow, pairs.flow)
    assert np.abs(bracketed.reference - pairs.reference).mean() > 0.02


def test_finetune_pairs_differ_in_exposure(generator):
    same = generator.batch(np.random.default_rng(3), 16, PRETRAIN)
    bracketed = generator.batch(np.random.default_rng(3), 16, FINETUNE)

    def brightness_gap(batch):
        return np.abs(batch.reference.mean(axis=(1, 2, 3)) - batch.target.mean(axis=(1, 2, 3))).mean()

    assert brightness_gap(bracketed) > 5 * brightness_gap(same)


def test_network_overfits_one_pair():
    pair = PairGenerator(DataConfig(crop=32, n_textures=2, texture_size=64), np.random.default_rng(4)).batch(
        np.random.default_rng(5), 1, PRETRAIN)
    initial = _images(pair, "initial_flow")
    x = stack_input(_images(pair, "reference"), _images(pair, "target"), initial)
    residual = _images(pair, "flow") - initial
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = ResidualFlowNet()
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)
    with torch.no_grad():
        before = float(end_point_error(net(x), residual))
    for _ in range(400):
        loss = end_point_error(net(x), residual)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        after = float(end_point_error(net(x), residual))
    assert after < 0.2 * before


def _final_weights(path):
    net, metadata = read_weights(path)
    return net.state_dict(), metadata


def test_training_checkpoints_and_resumes_exactly(tmp_path):
    config = TrainConfig.smoke()
    whole = train(config, tmp_path / "whole", progress=False)
    assert whole == tmp_path / "whole" / "residual_flow.pt"
    for name in ("residual_flow.pt", "residual_flow_pretrained.pt", "log.csv"):
        assert (tmp_path / "whole" / name).is_file()
    with (tmp_path / "whole" / "log.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert [int(row["step"]) for row in rows] == list(range(1, config.total_steps + 1))
    assert {row["stage"] for row in rows} == {PRETRAIN, FINETUNE}
    assert all(float(row["train_epe"]) > 0 for row in rows)
    assert float(rows[-1]["val_epe"]) > 0 and float(rows[-1]["val_epe_bracketed"]) > 0

    # Interrupt after step 4 (the older of the two checkpoints kept): keep that checkpoint and the log, then run
    # the same command again
    shutil.copytree(tmp_path / "whole", tmp_path / "resumed")
    for path in (tmp_path / "resumed").iterdir():
        if path.name not in ("checkpoint-0000004.pt", "log.csv"):
            path.unlink()
    resumed = train(config, tmp_path / "resumed", progress=False)
    state, metadata = _final_weights(resumed)
    state_whole, metadata_whole = _final_weights(whole)
    assert all(torch.equal(state[name], state_whole[name]) for name in state)
    assert metadata["steps"] == config.total_steps and metadata["stage"] == FINETUNE
    with (tmp_path / "resumed" / "log.csv").open() as file:
        resumed_rows = list(csv.DictReader(file))
    assert [int(row["step"]) for row in resumed_rows] == list(range(1, config.total_steps + 1))
    assert resumed_rows[:4] == rows[:4]  # the steps before the checkpoint were not run again (same seconds)
    assert train(config, tmp_path / "resumed", progress=False) == resumed  # finished: nothing left to do

    with pytest.raises(WeightsError, match="another configuration"):
        train(dataclasses.replace(config, seed=1), tmp_path / "resumed", progress=False)

    # a checkpoint of an earlier version, whose configuration still had one-level pyramid training, resumes too
    shutil.copytree(tmp_path / "whole", tmp_path / "earlier")
    for path in (tmp_path / "earlier").iterdir():
        if path.name not in ("checkpoint-0000004.pt", "log.csv"):
            path.unlink()
    checkpoint = torch.load(tmp_path / "earlier" / "checkpoint-0000004.pt", weights_only=True)
    checkpoint["config"]["pyramid_levels"] = 1
    torch.save(checkpoint, tmp_path / "earlier" / "checkpoint-0000004.pt")
    state_earlier, _ = _final_weights(train(config, tmp_path / "earlier", progress=False))
    assert all(torch.equal(state_earlier[name], state_whole[name]) for name in state)


def test_fine_tuning_starts_from_given_weights(tmp_path):
    config = TrainConfig.smoke()
    start = train(config, tmp_path / "start", progress=False)
    further = dataclasses.replace(config, pretrain_steps=0, finetune_steps=2, init_weights=str(start))
    state_start, _ = _final_weights(start)
    state, metadata = _final_weights(train(further, tmp_path / "further", progress=False))
    assert metadata["steps"] == 2 and metadata["stage"] == FINETUNE
    assert not (tmp_path / "further" / "residual_flow_pretrained.pt").exists()
    changes = [float((state[name] - state_start[name]).abs().max()) for name in state]
    assert 0 < max(changes) < 1e-2  # a few small steps away from the starting weights, not from a random net
    with pytest.raises(ValueError, match="init_weights"):
        dataclasses.replace(config, pretrain_steps=0)


def test_small_motion_pairs_have_small_flows_and_small_initial_errors():
    def pairs(data):
        return PairGenerator(dataclasses.replace(data, **SMALL_POOL), np.random.default_rng(3)).batch(
            np.random.default_rng(0), 8, FINETUNE)

    small, hand_held = pairs(DataConfig.small_motion()), pairs(DataConfig())
    assert np.median(np.linalg.norm(small.flow, axis=-1)) < 0.5 * np.median(np.linalg.norm(hand_held.flow, axis=-1))
    assert small.initial_epe < 0.5 * hand_held.initial_epe


def test_weights_round_trip_and_bad_files(tmp_path, random_net):
    net = random_net(2)
    path = tmp_path / "weights.pt"
    save_weights(net, path, {"stage": "test"})
    assert 0.9e6 < path.stat().st_size < 1.1e6
    predictor = load_weights(path)
    x = torch.rand(1, 8, 12, 16)
    with torch.no_grad():
        expected = net(x)
    assert torch.allclose(ResidualFlowPredictor(predictor.net, bfloat16=False)(x), expected, rtol=1e-5, atol=1e-5)
    assert not predictor.training

    with pytest.raises(WeightsError, match="missing"):
        load_weights(tmp_path / "absent.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(WeightsError, match="corrupt"):
        load_weights(corrupt)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"these are not weights" * 50)
    with pytest.raises(WeightsError, match="corrupt"):
        load_weights(garbage)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}, "metadata": {"format": "something else"}}, other)
    with pytest.raises(WeightsError, match="not a burstdepth"):
        load_weights(other)
    assert issubclass(WeightsError, BurstDepthError) and issubclass(WeightsError, RuntimeError)


def test_shipped_weights_are_trained_and_help_on_bracketed_pairs():
    predictor = load_default()
    assert not predictor.training
    batch = validation_set(DataConfig(), seed=4242, size=8, mode=FINETUNE)
    images = [torch.from_numpy(a).permute(0, 3, 1, 2).contiguous()
              for a in (batch.reference, batch.target, batch.initial_flow)]
    residual = predictor(stack_input(*images)).permute(0, 2, 3, 1).numpy()
    assert residual.dtype == np.float32 and residual.shape == batch.initial_flow.shape

    def epe(flow):
        return np.linalg.norm(flow - batch.flow, axis=-1).mean()

    assert epe(batch.initial_flow + residual) < 0.85 * epe(batch.initial_flow)


def test_training_validation_measures_the_networks_one_pass(pairs, random_net):
    net = random_net(5)
    tensors = tuple(_images(pairs, name) for name in ("reference", "target", "initial_flow", "flow"))
    with torch.no_grad():
        refined = tensors[2] + net(stack_input(*tensors[:3]))
    one_pass = float(torch.linalg.vector_norm(refined - tensors[3], dim=1).mean())
    initial = float(torch.linalg.vector_norm(tensors[2] - tensors[3], dim=1).mean())
    assert _validate(net, {"set": tensors}, 5, False, torch.device("cpu"))["set"] == pytest.approx(one_pass, rel=1e-5)
    assert abs(one_pass - initial) > 1e-3  # the random network moves the flow
