"""The deep multi-view-stereo refinement against the generator's exact depth and true poses."""

import cv2
import numpy as np
import pytest
import torch

from burstdepth.depth.derotate import DerotatedBurst, derotate
from burstdepth.depth.refine import BORDER_PX, RefineConfig, frame_baselines, refine
from burstdepth.errors import ReconstructionError
from burstdepth.geometry.flow_depth import flow_basis
from burstdepth.nets import load_default


@pytest.fixture(scope="module")
def scene(bracketed_burst):
    """The bracketed burst (12 frames of 320x240) de-rotated with its true poses, K and the true inverse depth."""
    truth = bracketed_burst.true_reconstruction()
    derotated = derotate(bracketed_burst.to_burst(), truth)
    return derotated, bracketed_burst.K, (1.0 / bracketed_burst.depth).astype(np.float32)


@pytest.fixture(scope="module")
def network():
    return load_default()


def zero_residual(x: torch.Tensor) -> torch.Tensor:
    """A perfect network for a perfect initial flow: no residual, (B, 2, H, W)."""
    return torch.zeros_like(x[:, :2])


def inner_mask(shape: tuple[int, int], margin: int = BORDER_PX) -> np.ndarray:
    """(H, W) bool, True farther than ``margin`` px from the image border."""
    mask = np.zeros(shape, bool)
    mask[margin:-margin, margin:-margin] = True
    return mask


def median_relative_error(w: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    return float(np.median(np.abs(w[mask] - truth[mask]) / truth[mask]))


def near_surfaces(truth: np.ndarray) -> np.ndarray:
    """(H, W) bool, the nearest fifth of the reference pixels."""
    return truth > np.quantile(truth, 0.8)


def shrink(mask: np.ndarray, px: int) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


def test_frame_baselines_are_the_typical_flow_at_the_typical_depth(scene):
    """The sampled median of |a_i| times the median |w| matches the whole image's within 1 %; 0 for the reference."""
    derotated, K, truth = scene
    baselines = frame_baselines(derotated, K, truth)
    typical_w = np.median(truth)
    for i, translation in enumerate(derotated.translations):
        if i == derotated.reference:
            assert baselines[i] == 0
        else:
            whole = np.median(np.linalg.norm(flow_basis(K, translation, truth.shape), axis=-1)) * typical_w
            assert baselines[i] == pytest.approx(whole, rel=0.01)


@pytest.mark.parametrize("order", ["capture", "baseline"])
def test_refinement_brings_a_biased_depth_towards_the_truth(scene, network, order):
    """An initial depth 40 % too far with blurred edges: the network pulls it towards the true depth."""
    derotated, K, truth = scene
    initial = cv2.GaussianBlur(truth, (0, 0), 4.0) * np.float32(0.6)
    config = RefineConfig(order=order, prior_baseline_px=0.25)  # a weak prior: the initial depth is far off
    refined = refine(derotated, K, initial, network, config)
    inner = inner_mask(truth.shape)
    before = median_relative_error(initial, truth, inner)
    after = median_relative_error(refined.inverse_depth, truth, inner)
    assert before == pytest.approx(0.4, abs=0.01)
    assert after < 0.7 * before


@pytest.mark.parametrize("transform", ["exact", "paper"])
@pytest.mark.parametrize("order", ["capture", "baseline"])
def test_a_perfect_network_keeps_the_true_depth(scene, order, transform):
    """Zero residuals on the true depth: flow -> depth -> fusion reproduces the depth."""
    derotated, K, truth = scene
    config = RefineConfig(order=order, transform=transform, max_frames=None)
    refined = refine(derotated, K, truth, zero_residual, config)
    np.testing.assert_allclose(refined.inverse_depth, truth, rtol=1e-5)
    kept = [i for i in range(1, derotated.images.shape[0]) if refined.baseline_px[i] >= config.min_baseline_px]
    expected = kept if order == "capture" else sorted(kept, key=lambda i: refined.baseline_px[i])
    assert list(refined.frames_used) == expected
    assert 0 < len(kept) < derotated.images.shape[0] - 1  # some frames moved too little and were skipped


@pytest.mark.parametrize("order", ["capture", "baseline"])
def test_max_frames_keeps_the_largest_baselines(scene, order):
    derotated, K, truth = scene
    refined = refine(derotated, K, truth, zero_residual, RefineConfig(order=order, max_frames=3))
    largest = np.argsort(refined.baseline_px)[::-1][:3]
    assert sorted(refined.frames_used) == sorted(largest.tolist())
    if order == "baseline":
        assert list(refined.frames_used) == sorted(largest.tolist(), key=lambda i: refined.baseline_px[i])
    np.testing.assert_allclose(refined.inverse_depth, truth, rtol=1e-5)


def test_confidence_is_zero_where_the_reference_clips(scene):
    derotated, K, truth = scene
    images = derotated.images.copy()
    images[0, 100:140, 140:200] = 1.0
    clipped = DerotatedBurst(images, derotated.valid, derotated.translations, derotated.reference)
    refined = refine(clipped, K, truth, zero_residual)
    confidence = refined.confidence
    assert confidence.dtype == np.float32 and confidence.min() >= 0.0 and confidence.max() <= 1.0
    assert confidence[100:140, 140:200].max() == 0.0
    outside = inner_mask(truth.shape)
    outside[95:145, 135:205] = False
    assert np.median(confidence[outside]) > 0.7
    assert confidence[~inner_mask(truth.shape)].max() == 0.0  # no frame measures the border


def test_confidence_drops_where_the_other_frames_disagree_in_colour(scene):
    """Something in front of the scene in every frame but the reference: a large photometric residual."""
    derotated, K, truth = scene
    images = derotated.images.copy()
    images[1:, 100:140, 140:200] = 0.5
    occluded = DerotatedBurst(images, derotated.valid, derotated.translations, derotated.reference)
    confidence = refine(occluded, K, truth, zero_residual).confidence
    outside = inner_mask(truth.shape)
    outside[90:150, 130:210] = False
    assert np.median(confidence[105:135, 145:195]) < 0.1 * np.median(confidence[outside])


def test_confidence_drops_with_flow_across_the_epipolar_lines(scene):
    """A network that moves one region by 1 px across the epipolar lines: depth unchanged, confidence low."""
    derotated, K, truth = scene
    region = np.zeros(truth.shape, bool)
    region[100:140, 140:200] = True
    region_t = torch.from_numpy(region)

    def sideways(x: torch.Tensor) -> torch.Tensor:
        flow = x[:, 6:8]  # the initial flow, along the epipolar direction
        across = torch.stack([-flow[:, 1], flow[:, 0]], dim=1) / flow.norm(dim=1, keepdim=True)
        return across * region_t  # 1 px

    refined = refine(derotated, K, truth, sideways)
    np.testing.assert_allclose(refined.inverse_depth, truth, rtol=1e-5)
    outside = inner_mask(truth.shape)
    outside[90:150, 130:210] = False
    assert np.median(refined.confidence[region]) < 0.05
    assert np.median(refined.confidence[outside]) > 0.7


def test_confidence_flags_a_region_the_network_cannot_correct(scene, network):
    """The nearest surfaces start at 2.5 times their inverse depth, far beyond what the network corrects."""
    derotated, K, truth = scene
    wrong = near_surfaces(truth)
    initial = np.where(wrong, 2.5 * truth, truth).astype(np.float32)
    refined = refine(derotated, K, initial, network)
    inner = inner_mask(truth.shape)
    inside = shrink(wrong, 4) & inner
    rest = inner & shrink(~wrong, 4)
    assert median_relative_error(refined.inverse_depth, truth, inside) < 1.5  # moved towards the truth ...
    assert np.median(refined.confidence[inside]) < 0.3 * np.median(refined.confidence[rest])  # ... but not trusted


@pytest.mark.parametrize("damage, message", [
    (lambda d, w: (d, w[:-1]), "initial inverse depth"),
    (lambda d, w: (d, np.where(w > np.median(w), np.nan, w)), "non-finite"),
    (lambda d, w: (DerotatedBurst(d.images[:1], d.valid[:1], d.translations[:1], 0), w), "at least one other"),
    (lambda d, w: (DerotatedBurst(d.images, d.valid[:, :-1], d.translations, 0), w), "validity masks"),
    (lambda d, w: (DerotatedBurst(d.images, d.valid, np.zeros_like(d.translations), 0), w), "no frame moved"),
])
def test_bad_input_raises(scene, damage, message):
    derotated, K, truth = scene
    bad_derotated, bad_initial = damage(derotated, truth)
    with pytest.raises(ReconstructionError, match=message):
        refine(bad_derotated, K, bad_initial, zero_residual)


def test_too_small_a_motion_raises(scene):
    derotated, K, truth = scene
    with pytest.raises(ReconstructionError, match="no frame moved enough"):
        refine(derotated, K, truth, zero_residual, RefineConfig(min_baseline_px=100.0))


def test_unknown_order_is_refused():
    with pytest.raises(ValueError, match="order"):
        RefineConfig(order="random")


def test_max_frames_below_one_is_refused():
    with pytest.raises(ValueError, match="max_frames"):
        RefineConfig(max_frames=0)
