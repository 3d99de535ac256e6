"""The plane-sweep baseline (Ha et al. 2016): geometry, the sweep on known planes, the pipeline and the CLI."""

import json

import cv2
import numpy as np
import pytest

from burstdepth.cli import main
from burstdepth.depth.baselines.plane_sweep import (
    PlaneSweepConfig,
    SweptDepth,
    plane_homography,
    refine_sweep,
    sweep,
    sweep_labels,
)
from burstdepth.depth.derotate import DerotatedBurst
from burstdepth.errors import ReconstructionError
from burstdepth.evaluation import depth_errors
from burstdepth.geometry.camera import intrinsics_matrix
from burstdepth.geometry.flow_depth import flow_from_inverse_depth
from burstdepth.motion.track import equalized_frames
from burstdepth.pipeline import PipelineConfig, estimate_depth

K = intrinsics_matrix(300.0, 300.0, 79.5, 59.5)


def test_the_plane_homography_moves_pixels_as_the_flow_depth_transform():
    translation = np.array([0.02, -0.01, 0.015])
    w = 1.7
    flow = flow_from_inverse_depth(np.full((120, 160), w), K, translation)
    H = plane_homography(K, translation, w)
    for x, y in [(0, 0), (37, 81), (159, 119)]:
        mapped = H @ np.array([x, y, 1.0])
        np.testing.assert_allclose(mapped[:2] / mapped[2] - [x, y], flow[y, x], atol=1e-5)


def test_labels_span_the_tracks_with_a_margin():
    tracks = np.concatenate([np.linspace(0.5, 2.0, 200), [-1.0]])  # one track behind the camera
    labels = sweep_labels(tracks, PlaneSweepConfig(labels=32, range_percentile=0.0, range_margin=0.1))
    assert len(labels) == 32 and np.all(np.diff(labels) > 0)
    assert labels[0] == pytest.approx(0.5 / 1.1) and labels[-1] == pytest.approx(2.0 * 1.1)
    with pytest.raises(ReconstructionError, match="in front"):
        sweep_labels(np.array([-1.0, -2.0]))


@pytest.mark.parametrize("labels, scale", [(1, 0.5), (16, 0.0), (16, 1.5)])
def test_bad_settings_are_refused(labels, scale):
    with pytest.raises(ValueError):
        PlaneSweepConfig(labels=labels, scale=scale)


def _two_plane_burst(near_w: float, far_w: float) -> tuple[DerotatedBurst, np.ndarray]:
    """8 de-rotated frames of a textured scene: a near plane over the left half, a far plane elsewhere."""
    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.random((120, 160, 3)).astype(np.float32), (0, 0), 1.0)
    texture = (texture - texture.min()) / (texture.max() - texture.min())
    inverse_depth = np.full((120, 160), far_w, np.float32)
    inverse_depth[:, :80] = near_w
    translations = np.vstack([np.zeros(3), rng.normal(0.0, 0.01, (7, 3)) * [1.0, 1.0, 0.3]])
    xs, ys = np.meshgrid(np.arange(160, dtype=np.float32), np.arange(120, dtype=np.float32))
    images = []
    for t in translations:  # frame i sees the reference texture moved by the exact flow (backward, first order)
        flow = flow_from_inverse_depth(inverse_depth, K, t)
        images.append(cv2.remap(texture, xs - flow[..., 0], ys - flow[..., 1], cv2.INTER_CUBIC,
                                borderMode=cv2.BORDER_REFLECT))
    burst = DerotatedBurst(np.stack(images), np.ones((8, 120, 160), bool), translations, reference=0)
    return burst, inverse_depth


def test_the_sweep_finds_both_planes_and_the_refinement_keeps_them():
    burst, truth = _two_plane_burst(near_w=2.0, far_w=0.8)
    config = PlaneSweepConfig(labels=41, scale=1.0)
    labels = np.linspace(0.5, 2.5, 41)  # step 0.05
    swept = sweep(burst, K, labels, config)
    interior = np.zeros(truth.shape, bool)
    interior[8:-8, 8:72] = interior[8:-8, 88:-8] = True  # away from the border and the depth edge
    assert np.mean(np.abs(swept.winner - truth)[interior] <= 0.05 + 1e-6) > 0.95
    assert swept.kept.mean() == pytest.approx(0.9, abs=0.01)  # the least confident 10 % are discarded
    assert np.median(swept.confidence) > np.median(swept.confidence[~swept.kept])

    inverse_depth, confidence = refine_sweep(burst.images[0], swept)
    assert inverse_depth.shape == confidence.shape == truth.shape
    assert 0.0 <= confidence.min() and confidence.max() <= 1.0
    assert np.median(np.abs(inverse_depth - truth)[interior]) < 0.05


def test_the_working_scale_returns_full_resolution_depth():
    burst, truth = _two_plane_burst(near_w=2.0, far_w=0.8)
    config = PlaneSweepConfig(labels=41, scale=0.5)
    swept = sweep(burst, K, np.linspace(0.5, 2.5, 41), config)
    assert swept.winner.shape == (60, 80)
    inverse_depth, _ = refine_sweep(burst.images[0], swept)
    assert inverse_depth.shape == (120, 160)
    assert np.median(np.abs(inverse_depth[10:-10, 10:70] - 2.0)) < 0.1
    assert np.median(np.abs(inverse_depth[10:-10, 90:-10] - 0.8)) < 0.1


def test_a_sweep_that_kept_nothing_fails_clearly():
    swept = SweptDepth(np.array([1.0, 2.0]), np.ones((4, 4), np.float32), np.zeros((4, 4), np.float32),
                       np.zeros((4, 4), bool))
    with pytest.raises(ReconstructionError, match="kept no pixel"):
        refine_sweep(np.zeros((4, 4, 3), np.float32), swept)


def test_equalised_frames_of_different_exposures_agree():
    rng = np.random.default_rng(0)
    scene = cv2.GaussianBlur(rng.random((60, 80, 3)).astype(np.float32), (0, 0), 2.0)
    scene = (scene - scene.min()) / (scene.max() - scene.min())
    dark, bright = 0.4 * scene, np.clip(1.6 * scene, 0.0, 1.0) ** 0.8  # a gain, and a gain and a tone curve
    equalized = equalized_frames(np.stack([dark, bright]))
    assert np.mean(np.abs(dark - bright)) > 0.2
    assert np.mean(np.abs(equalized[0] - equalized[1])) < 0.03  # clipping in the bright frame leaves a little


def test_the_pipeline_runs_the_plane_sweep(bracketed_burst):
    config = PipelineConfig(plane_sweep=PlaneSweepConfig(labels=32, scale=0.5), equalize_input=True)
    result = estimate_depth(bracketed_burst.to_burst(), config, "planesweep")
    assert result.method == "planesweep" and result.initial is None
    assert list(result.timings_s) == ["equalize", "track", "bundle_adjust", "derotate", "plane_sweep", "sweep_refine"]
    assert result.inverse_depth.shape == (240, 320) and np.all(result.inverse_depth > 0)
    errors = depth_errors(1.0 / result.inverse_depth, bracketed_burst.depth)
    assert errors.bad_pixel_rate < 0.75  # a weak baseline on these bursts (docs/paper.md), but not noise
    shuffled = np.random.default_rng(0).permutation(result.inverse_depth.ravel()).reshape(240, 320)
    assert errors.rmse < depth_errors(1.0 / shuffled, bracketed_burst.depth).rmse


def test_run_with_the_plane_sweep_writes_depth_and_photographs(tmp_path, tiny_burst, capsys):
    tiny_burst.save(tmp_path / "burst")
    out = tmp_path / "out"
    assert main(["run", str(tmp_path / "burst" / "frames"), "--intrinsics", str(tmp_path / "burst" / "intrinsics.json"),
                 "--out", str(out), "--method", "planesweep", "--labels", "16", "--scale", "1"]) == 0
    assert "sweeping" not in capsys.readouterr().err  # the stages show on a terminal only (progress.Progress)
    timings = json.loads((out / "timings.json").read_text())
    assert timings["method"] == "planesweep" and {"plane_sweep", "align", "merge"} <= set(timings["seconds"])
    assert np.load(out / "depth.npy").shape == np.load(out / "confidence.npy").shape == (120, 160)
    assert (out / "denoised.png").is_file() and (out / "points.ply").is_file()


@pytest.mark.parametrize("flag, value", [("--labels", "1"), ("--labels", "many"), ("--scale", "0"), ("--scale", "2")])
def test_bad_plane_sweep_options_are_refused(tmp_path, capsys, flag, value):
    with pytest.raises(SystemExit) as exit_info:
        main(["run", str(tmp_path), "--out", str(tmp_path / "out"), "--method", "planesweep", flag, value])
    assert exit_info.value.code == 2 and flag in capsys.readouterr().err
