"""Alignment with depth and pose, exposure normalisation, denoising and fusion, against the generator's truth."""

import dataclasses

import cv2
import numpy as np
import pytest

from burstdepth.evaluation import psnr_db
from burstdepth.photo import merge as merge_module
from burstdepth.photo.align import AlignConfig, AlignedBurst, align
from burstdepth.photo.merge import (
    _TILE,
    NoiseModel,
    _level_image,
    _overlap_added,
    _tile_window,
    _tiles,
    exposure_levels,
    merge,
    mertens_fusion,
)
from burstdepth.synth import generate_burst


@pytest.fixture(scope="module")
def truly_aligned(bracketed_burst):
    """The bracketed burst aligned with its true depth and poses."""
    truth = bracketed_burst.true_reconstruction()
    return align(bracketed_burst.to_burst(), truth, bracketed_burst.depth)


def test_aligned_frames_show_the_reference_view_at_their_own_exposure(bracketed_burst, truly_aligned):
    for i in range(1, bracketed_burst.n_frames):
        truth = bracketed_burst.reference_at_exposure[i]
        frame_itself = psnr_db(bracketed_burst.clean[i], truth)  # unaligned, noise-free: parallax only
        aligned = psnr_db(truly_aligned.image(i), truth, truly_aligned.valid[i])
        assert aligned > 36.0 and aligned > frame_itself + 3.0  # noise-limited (sigma 0.02), parallax gone
        assert truly_aligned.valid[i].mean() > 0.9


def test_unknown_depth_is_invalid_in_every_other_frame(bracketed_burst):
    truth = bracketed_burst.true_reconstruction()
    depth = bracketed_burst.depth.copy()
    depth[:, :100] = 0.0
    aligned = align(bracketed_burst.to_burst(), truth, depth)
    assert not aligned.valid[1:, :, :100].any() and aligned.valid[0].all()


def test_frames_aligned_over_themselves_are_the_frames_aligned_apart(bracketed_burst):
    truth = bracketed_burst.true_reconstruction()
    burst = dataclasses.replace(bracketed_burst.to_burst(), images=bracketed_burst.frames.copy())  # 8-bit codes
    apart = align(burst, truth, bracketed_burst.depth)
    over = align(burst, truth, bracketed_burst.depth, overwrite_frames=True)
    assert over.codes is burst.images
    np.testing.assert_array_equal(over.codes, apart.codes)
    np.testing.assert_array_equal(over.packed_seen, apart.packed_seen)
    np.testing.assert_array_equal(burst.images[burst.reference], bracketed_burst.frames[burst.reference])
    assert not np.array_equal(burst.images[1], bracketed_burst.frames[1])


def test_gains_denoising_and_fusion(bracketed_burst, truly_aligned):
    merged = merge(truly_aligned)
    np.testing.assert_allclose(np.log2(merged.gains), bracketed_burst.ev, atol=0.02)
    assert len(merged.levels_ev) == len(set(bracketed_burst.ev.tolist()))
    clean = bracketed_burst.reference_at_exposure[0]
    reference = bracketed_burst.frames[0].astype(np.float32) / 255.0
    assert psnr_db(merged.denoised, clean) > psnr_db(reference, clean) + 4.0  # 12 frames, half of them darker
    assert merged.fused.shape == clean.shape and 0.0 <= merged.fused.min() and merged.fused.max() <= 1.0
    # a fusion of the 7 exposure levels, tone-mapped by Mertens' weights: close to the scene, not to any one frame
    assert psnr_db(merged.fused, clean) > 25.0
    assert not np.allclose(merged.fused, merged.denoised, atol=0.01)


def test_the_pixel_merge_in_bands_of_rows_is_the_merge_of_the_whole_image(bracketed_burst, truly_aligned,
                                                                           monkeypatch):
    n_frames, height, width = truly_aligned.codes.shape[:3]
    monkeypatch.setattr(merge_module, "_BAND_VALUES", n_frames * 3 * width * height)  # one band
    whole = merge(truly_aligned)
    monkeypatch.setattr(merge_module, "_BAND_VALUES", n_frames * 3 * width * 3)  # bands of 3 rows
    banded = merge(truly_aligned)
    np.testing.assert_array_equal(banded.denoised, whole.denoised)


def test_the_packed_masks_read_back_as_they_were_given():
    rng = np.random.default_rng(3)
    seen = rng.random((3, 7, 13)) > 0.3  # a width that is not a whole number of bytes
    trusted = rng.random((7, 13)) > 0.5
    aligned = AlignedBurst.of(np.zeros((3, 7, 13, 3), np.uint8), seen, 1, trusted)
    assert aligned.packed_seen.shape == (3, 7, 2)
    assert np.array_equal(aligned.seen, seen)
    assert np.array_equal(aligned.seen_rows(np.array([6, 0, 0])), seen[:, [6, 0, 0]])
    assert np.array_equal(aligned.frame_seen(2), seen[2])
    assert np.array_equal(aligned.frame_valid(0), seen[0] & trusted)
    assert np.array_equal(aligned.frame_valid(1), seen[1])  # the reference: every pixel it saw
    with pytest.raises(ValueError, match="AlignedBurst.of packs"):
        AlignedBurst(aligned.codes, seen, 1)  # unpacked masks


@pytest.mark.parametrize("size", [(160, 120), (97, 64), (64, 64)])
def test_the_exposure_fusion_is_opencvs_mertens(bracketed_burst, size):
    encoded = cv2.resize(bracketed_burst.clean[0], size, interpolation=cv2.INTER_AREA) * np.float32(0.9)
    scales = [2.0 ** (level / 2.2) for level in (-1.5, -0.5, 0.0, 1.0, 2.0)]
    opencv = cv2.createMergeMertens(1.0, 1.0, 1.0).process([_level_image(encoded, s) for s in scales])
    fused = mertens_fusion(encoded, scales)
    assert fused.shape == encoded.shape and fused.dtype == np.float32
    assert np.abs(fused - np.clip(opencv, 0.0, 1.0)).max() < 1e-5


def test_occluding_garbage_in_one_frame_is_rejected(bracketed_burst, truly_aligned):
    codes = truly_aligned.codes.copy()
    codes[3, 50:100, 50:100] = 255 - codes[3, 50:100, 50:100]  # a wrong patch in frame 3
    spoiled = type(truly_aligned).of(codes, truly_aligned.valid, truly_aligned.reference)
    clean = bracketed_burst.reference_at_exposure[0]
    patch = np.zeros(clean.shape[:2], bool)
    patch[50:100, 50:100] = True
    assert psnr_db(merge(spoiled).denoised, clean, patch) > psnr_db(merge(truly_aligned).denoised, clean, patch) - 1.0


def test_an_object_in_most_frames_but_not_the_reference_leaves_no_ghost(bracketed_burst, truly_aligned):
    # what a person walking through the burst shows: the reference sees the background, the other frames
    # something else there; a majority vote would paint it in, the merge keeps the reference
    codes = truly_aligned.codes.copy()
    codes[1:, 60:120, 80:160] = codes[1:, 60:120, 80:160] // 3
    moved = type(truly_aligned).of(codes, truly_aligned.seen, truly_aligned.reference)
    clean = bracketed_burst.reference_at_exposure[0]
    patch = np.zeros(clean.shape[:2], bool)
    patch[60:120, 80:160] = True
    reference = bracketed_burst.frames[0].astype(np.float32) / 255.0
    denoised = merge(moved).denoised
    assert psnr_db(denoised, clean, patch) > psnr_db(reference, clean, patch) - 0.05  # all there is to trust there
    assert np.abs(denoised - reference)[patch].mean() < 0.01  # the reference: no trace of the darker object
    elsewhere = ~patch
    elsewhere[50:130, 70:170] = False
    assert psnr_db(merge(moved).denoised, clean, elsewhere) > psnr_db(reference, clean, elsewhere) + 4.0


def test_the_tile_merge_denoises_and_leaves_no_ghost(bracketed_burst, truly_aligned):
    clean = bracketed_burst.reference_at_exposure[0]
    reference = bracketed_burst.frames[0].astype(np.float32) / 255.0
    assert psnr_db(merge(truly_aligned, method="tiles").denoised, clean) > psnr_db(reference, clean) + 4.0
    codes = truly_aligned.codes.copy()
    codes[1:, 60:120, 80:160] = codes[1:, 60:120, 80:160] // 3
    moved = type(truly_aligned).of(codes, truly_aligned.seen, truly_aligned.reference)
    patch = np.zeros(clean.shape[:2], bool)
    patch[60:120, 80:160] = True
    assert psnr_db(merge(moved, method="tiles").denoised, clean, patch) > psnr_db(reference, clean, patch) - 0.05
    with pytest.raises(ValueError, match="unknown merge method"):
        merge(truly_aligned, method="median")


def test_windowed_tiles_overlap_added_give_the_image_back():
    """The tile merge's windowed tiles, added where they overlap, are the image wherever two tiles cover it in
    each direction (everywhere but the half tile at its border)."""
    image = np.random.default_rng(0).random((2, 64, 80), dtype=np.float32)
    tiles = _tiles(image) * _tile_window()
    added = _overlap_added(tiles)
    assert added.shape == image.shape
    inside = (slice(None), slice(_TILE // 2, -_TILE // 2), slice(_TILE // 2, -_TILE // 2))
    np.testing.assert_allclose(added[inside], image[inside], rtol=1e-5)


def test_the_noise_models_variance_plus_is_its_variance_plus():
    rng = np.random.default_rng(0)
    level, plus = rng.random((2, 3, 5, 7), dtype=np.float32)
    noise, gain = NoiseModel(shot=2e-3, floor=3e-5), 0.25
    out = np.empty_like(level)
    assert noise.variance_plus(level, gain, plus, out=out) is out
    np.testing.assert_allclose(out, noise.variance(level, gain) + plus, rtol=1e-6)


def test_the_noise_model_is_the_bursts_own():
    sigma = 0.04
    burst = generate_burst(seed=12, n_frames=6, width=160, height=120, sigma=sigma, bracketed=False)
    aligned = align(burst.to_burst(), burst.true_reconstruction(), burst.depth)
    noise = merge(aligned).noise
    # shot noise sigma^2 N; the bicubic warp smooths the aligned frames' noise somewhat
    assert 0.5 * sigma**2 < noise.shot < 1.2 * sigma**2


def test_frames_denoise_where_the_depth_is_not_trusted(bracketed_burst):
    truth = bracketed_burst.true_reconstruction()
    untrusting = align(bracketed_burst.to_burst(), truth, bracketed_burst.depth,
                       np.zeros(bracketed_burst.depth.shape, np.float32))
    assert untrusting.seen[1:].mean() > 0.9 and untrusting.frame_valid(1).mean() < 0.1  # valid: clipped only
    clean = bracketed_burst.reference_at_exposure[0]
    reference = bracketed_burst.frames[0].astype(np.float32) / 255.0
    assert psnr_db(merge(untrusting).denoised, clean) > psnr_db(reference, clean) + 4.0


def test_exposure_levels_cluster_nearby_gains():
    levels = exposure_levels(np.array([1.0, 1.02, 0.5, 0.49, 2.0]), 0.25)
    assert len(set(levels.round(6).tolist())) == 3


def test_exposure_times_give_the_gains_and_a_radiance_map(bracketed_burst, truly_aligned):
    times = tuple(0.01 * 2.0 ** bracketed_burst.ev)
    merged = merge(truly_aligned, exposure_times_s=times)
    assert merged.gain_source == "exif" and merge(truly_aligned).radiance is None
    np.testing.assert_allclose(merged.gains, 2.0 ** bracketed_burst.ev)
    truth = bracketed_burst.reference_radiance
    ratio = merged.radiance / np.maximum(truth, 1e-6)
    bright = truth > np.quantile(truth, 0.2)
    scale = np.median(ratio[bright])
    assert scale == pytest.approx(bracketed_burst.base_gain / 0.01, rel=0.02)  # linear value per second
    assert np.median(np.abs(ratio[bright] / scale - 1.0)) < 0.03


def test_occluded_pixels_are_invalid(bracketed_burst):
    n = bracketed_burst.n_frames
    truth = bracketed_burst.true_reconstruction()
    tested = align(bracketed_burst.to_burst(), truth, bracketed_burst.depth, config=AlignConfig(residual_flow=False))
    untested = align(bracketed_burst.to_burst(), truth, bracketed_burst.depth,
                     config=AlignConfig(occlusion_tolerance=np.inf, residual_flow=False))
    hidden = untested.valid & ~tested.valid  # what the occlusion test removed
    assert 0.0 < hidden[1:].mean() < 0.02  # thin bands at depth edges
    errors_hidden, errors_kept = [], []
    for i in range(1, n):
        error = np.abs(tested.image(i) - bracketed_burst.reference_at_exposure[i]).mean(axis=-1)
        errors_hidden.append(error[hidden[i]])
        errors_kept.append(error[tested.valid[i]])
    # the removed pixels show something else than the reference saw there (the occluder)
    assert np.median(np.concatenate(errors_hidden)) > 3 * np.median(np.concatenate(errors_kept))


def _median_aligned_db(burst, aligned) -> float:
    return float(np.median([psnr_db(aligned.image(i), burst.reference_at_exposure[i], aligned.valid[i])
                            for i in range(1, burst.n_frames)]))


def test_the_residual_flow_corrects_a_sub_pixel_error_of_the_geometry(bracketed_burst):
    truth = bracketed_burst.true_reconstruction()
    burst = bracketed_burst.to_burst()
    angle = 0.6 / burst.K[0, 0]  # every frame turned by 0.6 px about the vertical axis
    turn = np.array([[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]])
    rotations = truth.cam_from_world_R.copy()
    rotations[1:] = turn @ rotations[1:]
    wrong = dataclasses.replace(truth, cam_from_world_R=rotations)
    right_db = _median_aligned_db(bracketed_burst, align(burst, truth, bracketed_burst.depth,
                                                         config=AlignConfig(residual_flow=False)))
    off_db = _median_aligned_db(bracketed_burst, align(burst, wrong, bracketed_burst.depth,
                                                       config=AlignConfig(residual_flow=False)))
    refined = align(burst, wrong, bracketed_burst.depth)
    assert off_db < right_db - 3.0  # the error shows
    assert _median_aligned_db(bracketed_burst, refined) > right_db - 0.5
    assert refined.seen[1:].mean() > 0.95


def test_the_residual_flow_leaves_a_right_warp_and_a_textureless_scene_alone(bracketed_burst, truly_aligned):
    burst = bracketed_burst.to_burst()
    truth = bracketed_burst.true_reconstruction()
    plain = align(burst, truth, bracketed_burst.depth, config=AlignConfig(residual_flow=False))
    assert _median_aligned_db(bracketed_burst, truly_aligned) > _median_aligned_db(bracketed_burst, plain) - 0.1
    flat = dataclasses.replace(burst, images=np.full_like(burst.images, 128))
    np.testing.assert_array_equal(align(flat, truth, bracketed_burst.depth).codes,
                                  align(flat, truth, bracketed_burst.depth, config=AlignConfig(residual_flow=False)).codes)
