"""The command line, end to end, on generated bursts and on bad input."""

import base64
import json
import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from burstdepth.cli import EXIT_ERROR, _parser, _pipeline_config, main
from burstdepth.depth.refine import RefineConfig
from burstdepth.evaluation import depth_errors, psnr_db
from burstdepth.geometry.rotation import rotation_angle
from burstdepth.outputs import read_depth_png


@pytest.fixture(scope="module")
def burst_dir(tmp_path_factory, bracketed_burst):
    folder = tmp_path_factory.mktemp("burst")
    bracketed_burst.save(folder)
    return folder


def _copy_frames(burst_dir, tmp_path, count=None):
    frames = tmp_path / "frames"
    frames.mkdir()
    for path in sorted((burst_dir / "frames").iterdir())[:count]:
        shutil.copy(path, frames / path.name)
    return frames


def _run_as_the_command(*arguments: str) -> subprocess.CompletedProcess:
    """`burstdepth *arguments` in a fresh process, which prints last whether it imported torch."""
    runner = ("import sys; from burstdepth.__main__ import main; code = main(); "
              "print('torch imported' if 'torch' in sys.modules else 'torch not imported'); sys.exit(code)")
    return subprocess.run([sys.executable, "-c", runner, *arguments], capture_output=True, text=True, timeout=300)


def test_run_writes_cameras_matching_the_ground_truth(burst_dir, bracketed_burst, tmp_path):
    out = tmp_path / "out"
    # a depth without the network has no need of torch
    completed = _run_as_the_command("run", str(burst_dir / "frames"), "--intrinsics",
                                    str(burst_dir / "intrinsics.json"), "--out", str(out), "--reference", "0",
                                    "--method", "propagation", "--depth-only")
    assert completed.returncode == 0, completed.stderr
    assert "exif" not in completed.stderr.lower()  # no library chatter about PNGs without EXIF
    assert completed.stdout.splitlines()[-1] == "torch not imported"
    cameras = json.loads((out / "cameras.json").read_text())
    assert (cameras["width"], cameras["height"], cameras["reference"]) == (320, 240, 0)
    assert np.allclose(cameras["K"], bracketed_burst.K)
    assert [frame["file"] for frame in cameras["frames"]] == [f"{i:03d}.png" for i in range(12)]
    R = np.array([frame["R"] for frame in cameras["frames"]])
    t = np.array([frame["t"] for frame in cameras["frames"]])
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.degrees(rotation_angle(np.einsum("fji,fjk->fik", bracketed_burst.cam_from_world_R, R))).max() < 0.05
    cosine = np.sum(t[1:] * bracketed_burst.cam_from_world_t[1:], axis=1) / (
        np.linalg.norm(t[1:], axis=1) * np.linalg.norm(bracketed_burst.cam_from_world_t[1:], axis=1))
    assert np.median(np.degrees(np.arccos(np.clip(cosine, -1, 1)))) < 5.0
    assert cameras["sparse"]["points"] > 100 and cameras["sparse"]["reprojection_rms_px"] < 0.3
    timings = json.loads((out / "timings.json").read_text())
    assert set(timings["seconds"]) == {"track", "bundle_adjust", "sample_depths", "propagate", "median_filter"}
    assert timings["method"] == "propagation"

    depth = np.load(out / "depth.npy")
    assert depth.dtype == np.float32 and depth.shape == (240, 320)
    errors = depth_errors(depth, bracketed_burst.depth)
    assert errors.bad_pixel_rate < 0.25
    median_sparse_depth = np.median(1.0 / np.load(out / "reconstruction.npz")["inverse_depth"])
    assert median_sparse_depth == pytest.approx(1.0, abs=1e-6)  # the gauge of cameras.json
    np.testing.assert_allclose(read_depth_png(out), depth, atol=json.loads((out / "depth.json").read_text())["scale"])
    preview = cv2.imread(str(out / "depth_preview.png"))
    assert preview.shape == (240, 320, 3) and preview.std() > 10
    assert not (out / "aligned").exists() and not (out / "denoised.png").exists()  # --depth-only


def test_a_whole_default_run_loads_no_torch(burst_dir, tmp_path):
    """The default depth runs no network, and the photographs are merged and refocused without torch."""
    out = tmp_path / "out"
    completed = _run_as_the_command("run", str(burst_dir / "frames"), "--intrinsics",
                                    str(burst_dir / "intrinsics.json"), "--out", str(out), "--quiet")
    assert completed.returncode == 0, completed.stderr
    assert completed.stdout.splitlines()[-1] == "torch not imported"
    assert all((out / name).is_file() for name in ("denoised.png", "fused.png", "refocus.png"))


def test_dmvs_writes_depth_confidence_and_a_point_cloud(burst_dir, bracketed_burst, tmp_path):
    out = tmp_path / "out"
    assert main(["run", str(burst_dir / "frames"), "--intrinsics", str(burst_dir / "intrinsics.json"),
                 "--method", "dmvs", "--out", str(out), "--quiet"]) == 0
    timings = json.loads((out / "timings.json").read_text())
    assert timings["method"] == "dmvs" and {"derotate", "refine"} <= set(timings["seconds"])
    depth, confidence = np.load(out / "depth.npy"), np.load(out / "confidence.npy")
    assert depth.shape == confidence.shape == (240, 320) and confidence.dtype == np.float32
    assert 0.0 <= confidence.min() and confidence.max() <= 1.0 and np.mean(confidence >= 0.3) > 0.3
    assert depth_errors(depth, bracketed_burst.depth).bad_pixel_rate < 0.3
    confident = confidence >= 0.5
    assert depth_errors(depth, bracketed_burst.depth, confident).bad_pixel_rate < depth_errors(
        depth, bracketed_burst.depth, ~confident).bad_pixel_rate  # confidence is informative

    data = (out / "points.ply").read_bytes()
    header, body = data.split(b"end_header\n", 1)
    count = int(re.search(rb"element vertex (\d+)", header).group(1))
    vertices = np.frombuffer(body, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    assert len(vertices) == count == np.sum((confidence >= 0.3) & (depth > 0))
    assert np.all(vertices["xyz"][:, 2] > 0)
    K = np.array(json.loads((out / "cameras.json").read_text())["K"])
    pixels = vertices["xyz"] @ K.T
    pixels = pixels[:, :2] / pixels[:, 2:]  # every point lies on the ray of a confident pixel of known depth
    np.testing.assert_allclose(pixels, np.round(pixels), atol=1e-3)
    xs, ys = np.round(pixels).astype(int).T
    assert ((confidence >= 0.3) & (depth > 0))[ys, xs].all()
    np.testing.assert_allclose(vertices["xyz"][:, 2], depth[ys, xs], rtol=1e-6)

    aligned = [cv2.imread(str(out / "aligned" / f"{i:03d}.png"), cv2.IMREAD_UNCHANGED) for i in range(12)]
    assert all(a.shape == (240, 320, 4) and a.dtype == np.uint8 for a in aligned)
    assert (aligned[0][..., 3] == 255).all() and 0.5 < (aligned[5][..., 3] == 255).mean() < 1.0  # alpha = validity
    clean = bracketed_burst.reference_at_exposure[0]
    denoised = cv2.cvtColor(cv2.imread(str(out / "denoised.png")), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    assert psnr_db(denoised, clean) > psnr_db(bracketed_burst.frames[0].astype(np.float32) / 255, clean) + 3.0
    assert cv2.imread(str(out / "fused.png")).shape == (240, 320, 3)
    assert {"align", "merge", "refocus"} <= set(json.loads((out / "timings.json").read_text())["seconds"])
    assert cv2.imread(str(out / "refocus.png")).shape == (240, 320, 3)
    report = (out / "report.html").read_text()
    assert report.count('src="data:image/png;base64,') == 8
    # the raw frames' average, though the aligned frames are written over the frames in the run
    source = re.search(r'<img alt="average of the raw frames" src="data:image/png;base64,([^"]+)"', report).group(1)
    raw_mean = cv2.cvtColor(cv2.imdecode(np.frombuffer(base64.b64decode(source), np.uint8), cv2.IMREAD_COLOR),
                            cv2.COLOR_BGR2RGB)
    expected = np.round(bracketed_burst.frames.astype(np.float32).mean(axis=0))
    assert np.abs(raw_mean - expected).max() <= 1


def test_refine_frames_reaches_the_refinement():
    parsed = _parser().parse_args(["run", "frames", "--out", "out", "--refine-frames", "3"])
    assert _pipeline_config(parsed).refine.max_frames == 3
    every = _parser().parse_args(["run", "frames", "--out", "out", "--refine-frames", "0"])
    assert _pipeline_config(every).refine.max_frames is None  # 0: every frame
    assert _pipeline_config(_parser().parse_args(["run", "frames", "--out", "out"])).refine == RefineConfig()


def test_no_residual_flow_reaches_the_alignment():
    assert _pipeline_config(_parser().parse_args(["run", "frames", "--out", "out"])).align.residual_flow
    parsed = _parser().parse_args(["run", "frames", "--out", "out", "--no-residual-flow"])
    assert not _pipeline_config(parsed).align.residual_flow


def test_no_camera_refinement_reaches_the_pipeline():
    default = _pipeline_config(_parser().parse_args(["run", "frames", "--out", "out"]))
    assert default.photometric_cameras is not None
    parsed = _parser().parse_args(["run", "frames", "--out", "out", "--no-camera-refinement"])
    assert _pipeline_config(parsed).photometric_cameras is None


@pytest.mark.parametrize("weights, message", [("missing.pt", "missing"), ("corrupt.pt", "corrupt")])
def test_unusable_network_weights_fail_in_one_line(burst_dir, tmp_path, capsys, weights, message):
    path = tmp_path / weights
    if weights == "corrupt.pt":
        path.write_bytes(b"\x80\x04 not a weights file")
    code = main(["run", str(burst_dir / "frames"), "--intrinsics", str(burst_dir / "intrinsics.json"),
                 "--out", str(tmp_path / "out"), "--method", "dmvs", "--weights", str(path), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1].startswith("burstdepth: error:") and message in err[-1]


def test_without_intrinsics_a_stated_field_of_view_is_assumed(burst_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(burst_dir / "frames"), "--out", str(out), "--method", "propagation", "--depth-only",
                 "--calibrate", "none", "--quiet"]) == 0
    note = capsys.readouterr().err
    assert "60 degree horizontal field of view" in note
    cameras = json.loads((out / "cameras.json").read_text())
    assert cameras["K"][0][0] == pytest.approx(160.0 / np.tan(np.radians(30.0)))
    assert cameras["K"][0][2] == pytest.approx(159.5) and "60 degree" in cameras["intrinsics_source"]


def test_without_intrinsics_the_focal_length_is_self_calibrated(burst_dir, bracketed_burst, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(burst_dir / "frames"), "--out", str(out), "--method", "propagation", "--depth-only",
                 "--quiet"]) == 0
    assert "self-calibrated focal length" in capsys.readouterr().err
    cameras = json.loads((out / "cameras.json").read_text())
    true_focal = bracketed_burst.K[0, 0]  # 262 px; the 60 degree guess is 277 px
    assert cameras["K"][0][0] == pytest.approx(true_focal, rel=0.03)
    assert "self-calibrated" in cameras["intrinsics_source"]


def test_another_reference_frame(burst_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(burst_dir / "frames"), "--intrinsics", str(burst_dir / "intrinsics.json"),
                 "--out", str(out), "--reference", "4", "--quiet"]) == 0
    assert capsys.readouterr().err == ""
    cameras = json.loads((out / "cameras.json").read_text())
    assert cameras["reference"] == 4
    assert np.array_equal(cameras["frames"][4]["R"], np.eye(3))
    assert not np.allclose(cameras["frames"][0]["R"], np.eye(3))


def _bad_flat(frames):
    for path in frames.iterdir():
        cv2.imwrite(str(path), np.full((240, 320, 3), 128, np.uint8))


def _bad_size(frames):
    cv2.imwrite(str(frames / "003.png"), np.zeros((100, 100, 3), np.uint8))


def _bad_file(frames):
    (frames / "005.png").write_text("not an image")


def _bad_saturated(frames):
    cv2.imwrite(str(frames / "006.png"), np.full((240, 320, 3), 255, np.uint8))


@pytest.mark.parametrize(
    "spoil, count, message",
    [
        (None, 2, "at least 3 frames"),
        (_bad_size, None, "differ in size"),
        (_bad_file, None, "cannot read .*005.png"),
        (_bad_flat, None, "too little texture"),
    ],
)
def test_bad_bursts_fail_in_one_line_and_write_nothing(burst_dir, tmp_path, capsys, spoil, count, message):
    frames = _copy_frames(burst_dir, tmp_path, count)
    if spoil:
        spoil(frames)
    out = tmp_path / "out"
    code = main(["run", str(frames), "--intrinsics", str(burst_dir / "intrinsics.json"), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert err[-1].startswith("burstdepth: error:") and "Traceback" not in "\n".join(err)
    assert re.search(message, err[-1]), err[-1]
    assert not out.exists()


def test_a_saturated_frame_is_left_out_with_a_note(burst_dir, tmp_path, capsys):
    frames = _copy_frames(burst_dir, tmp_path, None)
    _bad_saturated(frames)
    out = tmp_path / "out"
    assert main(["run", str(frames), "--intrinsics", str(burst_dir / "intrinsics.json"), "--out", str(out),
                 "--depth-only", "--method", "propagation", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert re.search(r"note: frame .*006.png: only \d+ of the features .* it is left out", err), err
    cameras = json.loads((out / "cameras.json").read_text())
    assert len(cameras["frames"]) == len(list(frames.iterdir())) - 1
    assert "006.png" not in json.dumps(cameras["frames"])
    depth_json = json.loads((out / "depth.json").read_text())
    assert depth_json["reliable"] and "006.png" in depth_json["notes"][0]


@pytest.mark.parametrize(
    "intrinsics, message",
    [
        ("missing.json", "not found"),
        ('{"fx": 300, "fy": 300}', "lacks cx, cy"),
    ],
)
def test_bad_intrinsics_fail_in_one_line(burst_dir, tmp_path, capsys, intrinsics, message):
    args = ["run", str(burst_dir / "frames"), "--out", str(tmp_path / "out")]
    if intrinsics == "missing.json":
        args += ["--intrinsics", str(tmp_path / "missing.json")]
    elif intrinsics is not None:
        (tmp_path / "K.json").write_text(intrinsics)
        args += ["--intrinsics", str(tmp_path / "K.json")]
    assert main(args) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("burstdepth: error:") and message in err and "\n" not in err
    assert not (tmp_path / "out").exists()


def test_synth_writes_a_burst_with_ground_truth(tmp_path):
    out = tmp_path / "synthetic"
    assert main(["synth", str(out), "--seed", "2", "--frames", "4", "--width", "96", "--height", "64",
                 "--sigma", "0.05", "--constant-exposure", "--quiet"]) == 0
    assert sorted(p.name for p in (out / "frames").iterdir()) == ["000.png", "001.png", "002.png", "003.png"]
    intrinsics = json.loads((out / "intrinsics.json").read_text())
    assert intrinsics["width"] == 96 and {"fx", "fy", "cx", "cy"} <= set(intrinsics)
    truth = json.loads((out / "ground_truth.json").read_text())
    assert truth["sigma"] == 0.05 and not truth["bracketed"]
    with np.load(out / "ground_truth.npz") as data:
        assert data["depth"].shape == (64, 96) and data["cam_from_world_R"].shape == (4, 3, 3)


def test_demo_runs_and_reports_errors_against_the_truth(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 0
    captured = capsys.readouterr()
    assert "against the ground truth: rotation error" in captured.out
    assert re.search(r"depth \(\w+\): [\d.]+ % bad pixels", captured.out)
    assert re.search(r"denoised reference: PSNR [\d.]+ dB", captured.out)
    for name in ("depth.npy", "depth.png", "depth.json", "depth_preview.png", "timings.json", "denoised.png",
                 "fused.png", "aligned/027.png"):
        assert (tmp_path / "demo" / name).exists()
    cameras = json.loads((tmp_path / "demo" / "cameras.json").read_text())
    assert len(cameras["frames"]) == 28 and cameras["sparse"]["points"] >= 500


def test_a_short_video_is_used_with_a_note(bracketed_burst, tmp_path, capsys):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
    for frame in bracketed_burst.frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    assert main(["run", str(video), "--frames", "40", "--out", str(tmp_path / "out"), "--method", "propagation",
                 "--depth-only", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "gives only 12 frames" in err and "field of view" in err
    assert np.load(tmp_path / "out" / "depth.npy").shape == (240, 320)


@pytest.mark.parametrize("options, message", [
    (["--finetune-steps", "0"], "must be positive"),
    (["--pretrain-steps", "0"], "give init_weights"),
])
def test_bad_training_settings_fail_in_one_line(tmp_path, capsys, options, message):
    assert main(["train", "--out", str(tmp_path / "train"), "--quiet", *options]) == EXIT_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("burstdepth: error: train:") and message in err[0]
    assert not (tmp_path / "train").exists()
