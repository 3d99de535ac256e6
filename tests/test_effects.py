"""Synthetic refocus and depth-range stylisation on a two-plane scene."""

import json

import numpy as np
import pytest

from burstdepth.cli import main
from burstdepth.photo.effects import RefocusConfig, refocus, stylize


@pytest.fixture(scope="module")
def two_planes():
    """A textured image whose left half is far (w = 0.5) and right half near (w = 1.0)."""
    rng = np.random.default_rng(0)
    image = rng.uniform(0.2, 0.8, (60, 80, 3)).astype(np.float32)
    inverse_depth = np.full((60, 80), 0.5, np.float32)
    inverse_depth[:, 40:] = 1.0
    return image, inverse_depth


def _detail(image: np.ndarray) -> float:
    return float(np.abs(np.diff(image, axis=1)).mean())


def test_the_plane_in_focus_stays_sharp_and_the_other_blurs(two_planes):
    image, inverse_depth = two_planes
    result = refocus(image, inverse_depth, focus_inverse_depth=1.0, config=RefocusConfig(aperture_px=8.0))
    near, far = (slice(None), slice(41, None)), (slice(None), slice(None, 36))
    np.testing.assert_allclose(result[near], image[near], atol=1e-5)  # in focus, and no halo from the blurred far side
    assert _detail(result[far]) < 0.3 * _detail(image[far])


def test_a_blurred_near_object_spreads_over_the_background(two_planes):
    image, inverse_depth = two_planes
    result = refocus(image, inverse_depth, focus_inverse_depth=0.5, config=RefocusConfig(aperture_px=8.0))
    assert _detail(result[:, 45:]) < 0.3 * _detail(image[:, 45:])  # the near half is out of focus
    np.testing.assert_allclose(result[:, :30], image[:, :30], atol=1e-5)  # far from the edge: the sharp background
    assert np.abs(result[:, 36:40] - image[:, 36:40]).mean() > 0.02  # the near blur reaches over the edge


def test_stylize_changes_only_the_selected_depths(two_planes):
    image, inverse_depth = two_planes
    depth = 1.0 / inverse_depth
    result = stylize(image, depth, near=0.9, far=1.1, effect="grayscale", feather_px=0)
    assert np.allclose(result[:, 40:, 0], result[:, 40:, 1], atol=1e-6)  # depth 1: grey
    np.testing.assert_array_equal(result[:, :40], image[:, :40])  # depth 2: untouched
    outside = stylize(image, depth, near=0.9, far=1.1, effect="darken", outside=True, feather_px=0)
    np.testing.assert_array_equal(outside[:, 40:], image[:, 40:])
    assert outside[:, :40].mean() < 0.5 * image[:, :40].mean()
    with pytest.raises(ValueError, match="near < far"):
        stylize(image, depth, near=2.0, far=1.0)


def test_refocus_and_stylize_commands(tmp_path, capsys):
    import cv2

    from burstdepth.output_folder import staged_output

    rng = np.random.default_rng(1)
    depth = np.full((60, 80), 2.0, np.float32)
    depth[:, 40:] = 1.0
    tmp_path = tmp_path / "out"
    with staged_output(tmp_path, "run") as folder:  # a result as `burstdepth run` leaves it
        cv2.imwrite(str(folder / "denoised.png"), rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))
        np.save(folder / "depth.npy", depth)
    assert main(["refocus", str(tmp_path), "--focus", "60,30", "--quiet"]) == 0
    refocused = cv2.imread(str(tmp_path / "refocus.png"))
    original = cv2.imread(str(tmp_path / "denoised.png"))
    assert np.array_equal(refocused[:, 45:], original[:, 45:]) and not np.array_equal(refocused[:, :35], original[:, :35])
    assert main(["stylize", str(tmp_path), "--near", "0.5", "--far", "1.5", "--quiet"]) == 0
    assert cv2.imread(str(tmp_path / "stylized.png")).shape == (60, 80, 3)
    assert main(["refocus", str(tmp_path), "--focus", "500,30"]) == 1
    assert "outside the 80x60 image" in capsys.readouterr().err
    assert main(["refocus", str(tmp_path / "missing")]) == 1
    assert "not a complete burstdepth result" in capsys.readouterr().err
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert {"denoised.png", "depth.npy", "refocus.png", "stylized.png"} <= set(manifest["files"])
    for aperture in ("nan", "-5"):
        with pytest.raises(SystemExit) as exit_info:
            main(["refocus", str(tmp_path), "--aperture", aperture])
        error = capsys.readouterr().err
        assert exit_info.value.code == 2 and "--aperture" in error and len(error.strip().splitlines()) == 1


def test_the_focus_is_taken_from_the_nearest_known_depth():
    from burstdepth.photo.effects import focus_at

    inverse_depth = np.zeros((5, 6))
    inverse_depth[4, 5] = 0.5
    inverse_depth[0, 0] = 2.0
    assert focus_at(inverse_depth, 4, 3) == (0.5, (5, 4))
    with pytest.raises(ValueError, match="unknown everywhere"):
        focus_at(np.zeros((5, 6)), 2, 2)


def test_wide_blurs_rendered_coarser_match_the_full_resolution_render(monkeypatch):
    from burstdepth.photo import effects

    ys, xs = np.mgrid[0:240, 0:320]
    pattern = 0.5 + 0.3 * np.sin(2 * np.pi * xs / 60) * np.cos(2 * np.pi * ys / 50)
    image = np.repeat(pattern[..., None], 3, axis=-1).astype(np.float32)
    inverse_depth = np.full((240, 320), 0.5, np.float32)
    inverse_depth[:, 160:] = 1.0
    config = RefocusConfig(aperture_px=24.0)  # the far half blurs by a disc of radius 16 px: a 4x coarser render
    coarse = refocus(image, inverse_depth, focus_inverse_depth=1.0, config=config)
    monkeypatch.setattr(effects, "_COARSE_BLUR_RADIUS_PX", np.inf)
    full = refocus(image, inverse_depth, focus_inverse_depth=1.0, config=config)
    np.testing.assert_allclose(coarse[:, 161:], image[:, 161:], atol=1e-5)  # the sharp half stays exact
    far = (slice(20, -20), slice(20, 130))
    assert np.abs(full[far] - image[far]).mean() > 0.05  # the blur is strong ...
    assert np.abs(coarse[far] - full[far]).mean() < 0.01  # ... and the coarse render is close to the full one


def test_the_coarse_fill_matches_the_full_resolution_normalised_convolution():
    import cv2

    from burstdepth.photo.effects import _fill

    ys, xs = np.mgrid[0:240, 0:320]
    colour = np.stack([0.5 + 0.3 * np.sin(xs / 20), 0.5 + 0.3 * np.cos(ys / 15), 0.4 + 0 * xs], -1).astype(np.float32)
    mask = (xs - 160) ** 2 + (ys - 120) ** 2 > 60**2  # a hole of radius 60 px to fill
    sigma = 6.0  # computed 6x coarser
    weight = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma)
    full = cv2.GaussianBlur(colour * mask[..., None], (0, 0), sigma) / np.maximum(weight, 1e-6)[..., None]
    filled = np.empty_like(colour)
    _fill(colour, mask, sigma, out=filled)
    np.testing.assert_array_equal(filled[mask], colour[mask])  # the masked pixels keep their colour
    rim = ~mask & ((xs - 160) ** 2 + (ys - 120) ** 2 > 45**2)  # where the fill has a weight to speak of
    assert np.abs(filled[rim] - full[rim]).mean() < 0.01
    assert np.abs(filled[rim] - colour[rim]).mean() > 0.02  # (what it fills in is not the hidden colour itself)


def test_runs_of_sharp_layers_are_composited_exactly(monkeypatch):
    from burstdepth.photo import effects

    rng = np.random.default_rng(2)
    image = rng.uniform(0.1, 0.9, (90, 120, 3)).astype(np.float32)
    ys, xs = np.mgrid[0:90, 0:120]
    inverse_depth = (1.0 + 0.01 * xs / 120 + 0.5 * (ys > 60)).astype(np.float32)  # a sharp slope, a blurred strip
    config = RefocusConfig(aperture_px=8.0, layers=12)
    shortcut = refocus(image, inverse_depth, focus_inverse_depth=1.0, config=config)
    monkeypatch.setattr(effects, "_SHARP_RADIUS_PX", 0.0)  # every layer filled, blurred and composited
    composited = refocus(image, inverse_depth, focus_inverse_depth=1.0, config=config)
    np.testing.assert_allclose(shortcut, composited, atol=1e-6)
    assert _detail(shortcut[70:]) < 0.5 * _detail(image[70:])  # the near strip is blurred
