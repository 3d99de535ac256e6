"""Bad input through the command line: one line of error, no traceback, and OUT as it was.

Every refused ``run`` is given an OUT that already holds an earlier, complete result: the refusal must leave
it byte for byte as it was, with no staging folder beside it. Degraded input that can still be used (a frame
that cannot be posed, hidden files, too little parallax) gives a complete result with a note or a flag.
"""

import dataclasses
import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from output_checks import assert_complete, staging_left, tree

from burstdepth.cli import EXIT_ERROR, main
from burstdepth.geometry.camera import pixel_rays, project
from burstdepth.io import load_burst, load_intrinsics
from burstdepth.output_folder import MANIFEST, staged_output
from burstdepth.pipeline import (
    MIN_DEPTH_PARALLAX_PX,
    MIN_DEPTH_SIGNAL_TO_NOISE,
    MotionResult,
    estimate_depth,
    structure_from_small_motion,
)
from burstdepth.synth import generate_burst

FAST = ["--method", "propagation", "--depth-only", "--quiet"]


@pytest.fixture(scope="module")
def small_burst(tmp_path_factory):
    """8 bracketed frames of 240x180 saved as a burst folder (frames/, intrinsics.json)."""
    folder = tmp_path_factory.mktemp("small")
    generate_burst(seed=5, n_frames=8, width=240, height=180, sigma=0.01).save(folder)
    return folder


@pytest.fixture(scope="module")
def earlier_result(small_burst, tmp_path_factory):
    """A complete result of ``burstdepth run`` to be overwritten (or not) by the cases."""
    out = tmp_path_factory.mktemp("earlier") / "out"
    assert main(["run", str(small_burst / "frames"), "--intrinsics", str(small_burst / "intrinsics.json"),
                 "--out", str(out), *FAST]) == 0
    return out


def refused(capsys, argv: list[str], message: str, status: int = EXIT_ERROR) -> str:
    """Run the command; check it fails with ``status`` and one error line matching ``message``, and return it."""
    if status == 2:  # argparse's usage errors
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        got = exit_info.value.code
    else:
        got = main(argv)
    captured = capsys.readouterr()
    lines = [line for line in captured.err.strip().splitlines() if not line.startswith("note: ")]
    assert got == status, captured.err
    assert "Traceback" not in captured.err + captured.out
    assert len(lines) == 1 and re.match(r"burstdepth( \w+)?: error: ", lines[0]), captured.err
    assert re.search(message, lines[0]), lines[0]
    return lines[0]


# ---- the frames -------------------------------------------------------------------------------------------


def _copy(small_burst: Path, tmp_path: Path, count: int | None = None) -> Path:
    frames = tmp_path / "frames"
    frames.mkdir()
    for path in sorted((small_burst / "frames").iterdir())[:count]:
        shutil.copy(path, frames / path.name)
    return frames


def _as_jpegs(frames: Path) -> None:
    for path in sorted(frames.iterdir()):
        cv2.imwrite(str(path.with_suffix(".jpg")), cv2.imread(str(path)), [cv2.IMWRITE_JPEG_QUALITY, 95])
        path.unlink()


def _write_all(frames: Path, image: np.ndarray) -> None:
    for path in frames.iterdir():
        cv2.imwrite(str(path), image)


def frames_missing(frames):
    shutil.rmtree(frames)


def frames_empty_folder(frames):
    for path in frames.iterdir():
        path.unlink()


def frames_two(frames):
    for path in sorted(frames.iterdir())[2:]:
        path.unlink()


def frames_other_size(frames):
    cv2.imwrite(str(frames / "003.png"), np.zeros((100, 100, 3), np.uint8))


def frames_turned(frames):
    cv2.imwrite(str(frames / "003.png"), cv2.rotate(cv2.imread(str(frames / "003.png")), cv2.ROTATE_90_CLOCKWISE))


def frames_text_as_png(frames):
    (frames / "003.png").write_text("not an image")


def frames_empty_file(frames):
    (frames / "003.png").write_bytes(b"")


def frames_truncated_png(frames):
    data = (frames / "003.png").read_bytes()
    (frames / "003.png").write_bytes(data[: len(data) // 2])


def frames_truncated_jpeg(frames):
    _as_jpegs(frames)
    data = (frames / "003.jpg").read_bytes()
    (frames / "003.jpg").write_bytes(data[: len(data) * 2 // 3])


def frames_corrupt_jpeg(frames):
    _as_jpegs(frames)
    data = bytearray((frames / "003.jpg").read_bytes())
    middle = len(data) // 2
    data[middle:middle + 400] = bytes(np.random.default_rng(0).integers(0, 255, 400, dtype=np.uint8))
    (frames / "003.jpg").write_bytes(bytes(data))


def frames_mixed_bit_depths(frames):
    image = cv2.imread(str(frames / "003.png"))
    cv2.imwrite(str(frames / "003.png"), image.astype(np.uint16) * 257)


def frames_float_tiff(frames):
    tifffile = pytest.importorskip("tifffile")
    for i, path in enumerate(sorted(frames.iterdir())):
        tifffile.imwrite(frames / f"{i:03d}.tif", cv2.imread(str(path)).astype(np.float32) / 255,
                         photometric="rgb")
        path.unlink()


def frames_flat(frames):
    _write_all(frames, np.full((180, 240, 3), 128, np.uint8))


def frames_saturated(frames):
    _write_all(frames, np.full((180, 240, 3), 255, np.uint8))


def frames_black(frames):
    _write_all(frames, np.zeros((180, 240, 3), np.uint8))


def frames_identical(frames):
    first = cv2.imread(str(frames / "000.png"))
    _write_all(frames, first)


def frames_half_another_scene(frames):
    other = generate_burst(seed=9, n_frames=8, width=240, height=180, sigma=0.01)
    for i in range(4, 8):
        cv2.imwrite(str(frames / f"{i:03d}.png"), cv2.cvtColor(other.frames[i], cv2.COLOR_RGB2BGR))


def frames_not_a_video(frames):
    shutil.rmtree(frames)
    frames.with_suffix(".mp4").write_text("not a video")


def frames_empty_video(frames):
    shutil.rmtree(frames)
    frames.with_suffix(".avi").write_bytes(b"RIFF\x00\x00\x00\x00AVI LIST")


FRAME_CASES = [
    (frames_missing, "not found"),
    (frames_empty_folder, "no images"),
    (frames_two, "at least 3 frames, got 2"),
    (frames_other_size, "frames differ in size: .* 003.png is 100x100"),
    (frames_turned, "003.png is 180x240 \\(turned by its EXIF orientation\\?\\)"),
    (frames_text_as_png, "cannot read .*003.png as an image"),
    (frames_empty_file, "cannot read .*003.png as an image"),
    (frames_truncated_png, "cannot read .*003.png as an image"),
    (frames_truncated_jpeg, "003.jpg is truncated"),
    (frames_corrupt_jpeg, "003.jpg is corrupt"),
    (frames_mixed_bit_depths, "mix 8-bit and 16-bit files"),
    (frames_float_tiff, "unsupported pixel type float32"),
    (frames_flat, "too little texture"),
    (frames_saturated, "100 % of it is saturated or black"),
    (frames_black, "100 % of it is saturated or black"),
    (frames_half_another_scene, "could be tracked through the burst .* frames of a different scene"),
    (frames_not_a_video, "cannot open .*frames.mp4 as a video"),
    (frames_empty_video, "frames.avi"),
]


def _frames_argument(frames: Path) -> str:
    for video in (frames.with_suffix(".mp4"), frames.with_suffix(".avi")):
        if video.exists():
            return str(video)
    return str(frames)


@pytest.mark.parametrize("spoil, message", FRAME_CASES, ids=[spoil.__name__ for spoil, _ in FRAME_CASES])
def test_bad_frames_are_refused_and_the_earlier_result_kept(small_burst, earlier_result, tmp_path, capsys,
                                                            spoil, message):
    frames = _copy(small_burst, tmp_path)
    spoil(frames)
    out = tmp_path / "out"
    shutil.copytree(earlier_result, out)
    before = tree(out)
    refused(capsys, ["run", _frames_argument(frames), "--intrinsics", str(small_burst / "intrinsics.json"),
                     "--out", str(out), *FAST], message)
    assert tree(out) == before and staging_left(tmp_path) == []


@pytest.mark.parametrize("files, message", [
    (lambda frames: [frames / "000.png", frames, frames / "002.png"], "is a folder"),
    (lambda frames: [frames / "000.png", frames / "001.png", frames / "missing.png"], "not found: .*missing.png"),
])
def test_bad_file_lists_are_refused(small_burst, tmp_path, capsys, files, message):
    frames = _copy(small_burst, tmp_path)
    refused(capsys, ["run", *map(str, files(frames)), "--out", str(tmp_path / "out"), *FAST], message)
    assert not (tmp_path / "out").exists()


def test_a_reference_out_of_range_is_refused(small_burst, tmp_path, capsys):
    refused(capsys, ["run", str(small_burst / "frames"), "--reference", "8", "--out", str(tmp_path / "out"), *FAST],
            "reference frame 8 is out of range: the burst has 8 frames")


# ---- the intrinsics ---------------------------------------------------------------------------------------

INTRINSICS_CASES = [
    (None, "intrinsics file not found"),
    ("{not json", "cannot read intrinsics file"),
    (b"\xff\xfe\x00garbage", "cannot read intrinsics file"),
    ("[" * 100_000 + "]" * 100_000, "cannot read intrinsics file .*nested too deeply"),
    (json.dumps([300, 300, 120, 90]), "must hold a JSON object"),
    (json.dumps({"fx": 300, "fy": 300, "cx": 120}), "lacks cy"),
    (json.dumps({"fx": "wide", "fy": 300, "cx": 120, "cy": 90}), "must be finite numbers"),
    (json.dumps({"fx": True, "fy": 300, "cx": 120, "cy": 90}), "must be finite numbers, got true"),
    ('{"fx": NaN, "fy": 300, "cx": 120, "cy": 90}', "must be finite numbers, got NaN"),
    ('{"fx": 1e400, "fy": 300, "cx": 120, "cy": 90}', "must be finite numbers, got Infinity"),
    ('{"fx": 1' + "0" * 400 + ', "fy": 300, "cx": 120, "cy": 90}', "must be finite numbers"),
    (json.dumps({"fx": -300, "fy": 300, "cx": 120, "cy": 90}), "must be positive"),
    (json.dumps({"fx": 2, "fy": 2, "cx": 120, "cy": 90}), "implausible focal length fx 2, fy 2 px .*expected 24 to 4800 px"),
    (json.dumps({"fx": 300, "fy": 300, "cx": 500, "cy": 90}), "principal point \\(500, 90\\) lies outside"),
    (json.dumps({"fx": 300, "fy": 300, "cx": 120, "cy": 90, "width": 640, "height": 480}),
     "intrinsics are for 640x480 images, the frames are 240x180"),
    (json.dumps({"fx": 300, "fy": 300, "cx": 120, "cy": 90, "width": 240.5, "height": 180}),
     "width and height must be positive whole numbers"),
]


@pytest.mark.parametrize("content, message", INTRINSICS_CASES, ids=[m.split()[0] + str(i)
                                                                   for i, (_, m) in enumerate(INTRINSICS_CASES)])
def test_bad_intrinsics_are_refused_and_the_earlier_result_kept(small_burst, earlier_result, tmp_path, capsys,
                                                                content, message):
    intrinsics = tmp_path / "K.json"
    if isinstance(content, bytes):
        intrinsics.write_bytes(content)
    elif content is not None:
        intrinsics.write_text(content)
    out = tmp_path / "out"
    shutil.copytree(earlier_result, out)
    before = tree(out)
    refused(capsys, ["run", str(small_burst / "frames"), "--intrinsics", str(intrinsics), "--out", str(out), *FAST],
            message)
    assert tree(out) == before and staging_left(tmp_path) == []


@pytest.mark.parametrize("weights, message", [
    (None, "--weights .*missing.pt: no such file"),
    (b"not a checkpoint", "corrupt.pt are corrupt or not a PyTorch weights file"),
    ({"state_dict": {}, "metadata": {"made by": Path("elsewhere")}}, "holds objects other than tensors"),
])
def test_bad_weights_are_refused_before_any_work(small_burst, tmp_path, capsys, weights, message):
    path = tmp_path / "missing.pt"
    if isinstance(weights, bytes):
        path = tmp_path / "corrupt.pt"
        path.write_bytes(weights)
    elif weights is not None:
        path = tmp_path / "pickled.pt"
        torch.save(weights, path)
    refused(capsys, ["run", str(small_burst / "frames"), "--method", "dmvs", "--weights", str(path),
                     "--out", str(tmp_path / "out"), "--depth-only", "--quiet"], message)
    assert not (tmp_path / "out").exists()



def test_weights_with_a_method_that_runs_no_network_are_refused(small_burst, tmp_path, capsys):
    weights = tmp_path / "weights.pt"
    weights.write_bytes(b"never read")
    refused(capsys, ["run", str(small_burst / "frames"), "--weights", str(weights), "--method", "photometric",
                     "--out", str(tmp_path / "out"), "--depth-only", "--quiet"], "only --method dmvs runs")
    assert not (tmp_path / "out").exists()


# ---- the output folder ------------------------------------------------------------------------------------


def out_is_a_file(tmp_path, frames):
    (tmp_path / "out").write_text("keep me")
    return tmp_path / "out"


def out_is_the_frames_folder(tmp_path, frames):
    return frames


def out_holds_the_frames(tmp_path, frames):
    return frames.parent


def out_holds_other_files(tmp_path, frames):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "thesis.tex").write_text("keep me")
    return tmp_path / "out"


def out_is_empty_text(tmp_path, frames):
    return Path("")


def out_under_a_file(tmp_path, frames):
    (tmp_path / "file").write_text("keep me")
    return tmp_path / "file" / "out"


OUT_CASES = [
    (out_is_a_file, "exists and is not a folder"),
    (out_is_the_frames_folder, "is the folder of the input frames"),
    (out_holds_the_frames, "holds the input"),
    (out_holds_other_files, "holds files that are not a burstdepth result"),
    (out_is_empty_text, "--out needs a folder name"),
    (out_under_a_file, "cannot write beside"),
]


@pytest.mark.parametrize("choose, message", OUT_CASES, ids=[choose.__name__ for choose, _ in OUT_CASES])
def test_unusable_output_folders_are_refused_and_left_alone(small_burst, tmp_path, capsys, choose, message):
    frames = _copy(small_burst, tmp_path)
    out = choose(tmp_path, frames)
    before = tree(tmp_path)
    refused(capsys, ["run", str(frames), "--intrinsics", str(small_burst / "intrinsics.json"), "--out", str(out),
                     *FAST], message)
    assert tree(tmp_path) == before


# ---- the options ------------------------------------------------------------------------------------------

OPTION_CASES = [
    (["run", "frames", "--method", "planesweep", "--labels", "1"], "--labels: expected a whole number from 2 to"),
    (["run", "frames", "--method", "planesweep", "--labels", "100000"], "--labels: expected a whole number from 2"),
    (["run", "clip.mp4", "--every", "0"], "--every: expected a whole number of at least 1, got '0'"),
    (["run", "clip.mp4", "--frames", "-3"], "--frames: expected a whole number of at least 1, got '-3'"),
    (["run", "frames", "--method", "magic"], "--method: invalid choice: 'magic'"),
    (["run", "frames", "--reference", "first"], "--reference: invalid int value: 'first'"),
    (["refocus", "out", "--aperture", "nan"], "--aperture: expected a finite number, got 'nan'"),
    (["refocus", "out", "--aperture", "-5"], "--aperture: expected a number of at least 0"),
    (["refocus", "out", "--focus-depth", "0"], "--focus-depth: expected a positive number"),
    (["refocus", "out", "--focus", "3"], "--focus"),
    (["stylize", "out", "--near", "1", "--far", "inf"], "--far: expected a finite number"),
    (["synth", "out", "--sigma", "-1"], "--sigma: expected a number of at least 0"),
    (["synth", "out", "--frames", "0"], "--frames: expected a whole number of at least 1"),
    (["train", "--finetune-lr", "0"], "--finetune-lr: expected a positive number"),
    (["run"], "required: frames"),
]


@pytest.mark.parametrize("argv, message", OPTION_CASES, ids=[" ".join(argv[:1] + argv[-2:]) for argv, _ in OPTION_CASES])
def test_bad_options_are_refused_in_one_line(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    refused(capsys, argv, message, status=2)
    assert list(tmp_path.iterdir()) == []


# ---- refocus and stylize on results -----------------------------------------------------------------------


def result_missing(out):
    shutil.rmtree(out)


def result_without_manifest(out):
    (out / MANIFEST).unlink()


def result_manifest_garbage(out):
    (out / MANIFEST).write_text("{half a manif")


def result_depth_changed(out):
    np.save(out / "depth.npy", np.ones((180, 240), np.float32))


def result_denoised_deleted(out):
    (out / "denoised.png").unlink()


RESULT_CASES = [
    (result_missing, "is not a complete burstdepth result \\(no manifest.json\\)"),
    (result_without_manifest, "is not a complete burstdepth result"),
    (result_manifest_garbage, "manifest.json is unreadable"),
    (result_depth_changed, "depth.npy is missing or was changed after the run"),
    (result_denoised_deleted, "denoised.png is missing or was changed"),
]


@pytest.fixture(scope="module")
def full_result(small_burst, tmp_path_factory):
    """A complete result with photographs (denoised.png)."""
    out = tmp_path_factory.mktemp("full") / "out"
    assert main(["run", str(small_burst / "frames"), "--intrinsics", str(small_burst / "intrinsics.json"),
                 "--out", str(out), "--method", "propagation", "--quiet"]) == 0
    return out


@pytest.mark.parametrize("command", [["refocus"], ["stylize", "--near", "0.5", "--far", "1.5"]])
@pytest.mark.parametrize("spoil, message", RESULT_CASES, ids=[spoil.__name__ for spoil, _ in RESULT_CASES])
def test_effects_refuse_incomplete_or_changed_results(full_result, tmp_path, capsys, command, spoil, message):
    out = tmp_path / "out"
    shutil.copytree(full_result, out)
    spoil(out)
    before = tree(out)
    refused(capsys, [command[0], str(out), *command[1:], "--quiet"], message)
    assert tree(out) == before


def test_effects_refuse_a_depth_only_result(earlier_result, capsys):
    refused(capsys, ["refocus", str(earlier_result), "--quiet"], "has no denoised.png \\(a --depth-only result\\)")


def test_effects_refuse_a_pickled_depth(tmp_path, capsys):
    out = tmp_path / "out"
    with staged_output(out, "run") as folder:  # a consistent manifest around a depth.npy that holds objects
        cv2.imwrite(str(folder / "denoised.png"), np.zeros((4, 5, 3), np.uint8))
        np.save(folder / "depth.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    refused(capsys, ["refocus", str(out), "--quiet"], "depth.npy is unreadable")


def test_effects_add_their_file_to_the_manifest(full_result, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(full_result, out)
    assert main(["refocus", str(out), "--aperture", "4", "--quiet"]) == 0
    assert main(["stylize", str(out), "--near", "0.5", "--far", "1.5", "--quiet"]) == 0
    manifest = assert_complete(out)
    assert {"refocus.png", "stylized.png"} <= set(manifest["files"])


# ---- degraded input that is still used --------------------------------------------------------------------


def test_a_rerun_replaces_the_earlier_result_completely(small_burst, earlier_result, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(earlier_result, out)
    (out / "aligned").mkdir()
    (out / "aligned" / "stale.png").write_bytes(b"from an older run")
    manifest = json.loads((out / MANIFEST).read_text())
    manifest["files"]["aligned/stale.png"] = {"bytes": 17, "sha256": "0"}
    (out / MANIFEST).write_text(json.dumps(manifest))
    assert main(["run", str(small_burst / "frames"), "--intrinsics", str(small_burst / "intrinsics.json"),
                 "--out", str(out), "--reference", "3", *FAST]) == 0
    manifest = assert_complete(out)
    assert "aligned/stale.png" not in manifest["files"] and manifest["options"]["reference"] == 3
    assert staging_left(tmp_path) == []


def test_hidden_files_are_skipped_with_a_note(small_burst, tmp_path, capsys):
    frames = _copy(small_burst, tmp_path)
    (frames / "._000.png").write_bytes(b"\x00\x05\x16\x07 AppleDouble")
    assert main(["run", str(frames), "--intrinsics", str(small_burst / "intrinsics.json"),
                 "--out", str(tmp_path / "out"), *FAST]) == 0
    assert "note: skipped 1 hidden file in" in capsys.readouterr().err
    assert len(json.loads((tmp_path / "out" / "cameras.json").read_text())["frames"]) == 8


def test_a_frame_of_another_scene_is_left_out(small_burst, tmp_path, capsys):
    frames = _copy(small_burst, tmp_path)
    other = generate_burst(seed=9, n_frames=8, width=240, height=180, sigma=0.01)
    cv2.imwrite(str(frames / "005.png"), cv2.cvtColor(other.frames[5], cv2.COLOR_RGB2BGR))
    out = tmp_path / "out"
    assert main(["run", str(frames), "--intrinsics", str(small_burst / "intrinsics.json"), "--out", str(out),
                 "--method", "propagation", "--quiet"]) == 0
    assert re.search(r"note: frame .*005.png: .* it is left out", capsys.readouterr().err)
    cameras = json.loads((out / "cameras.json").read_text())
    assert [Path(frame["file"]).name for frame in cameras["frames"]] == [f"{i:03d}.png" for i in range(8) if i != 5]
    assert "005.png" in cameras["notes"][0] and len(list((out / "aligned").iterdir())) == 7
    assert_complete(out)


def test_a_tripod_burst_gives_the_photographs_and_a_flagged_flat_depth(small_burst, tmp_path, capsys):
    frames = _copy(small_burst, tmp_path)
    frames_identical(frames)  # no camera motion at all
    out = tmp_path / "out"
    assert main(["run", str(frames), "--intrinsics", str(small_burst / "intrinsics.json"), "--out", str(out),
                 "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "too little parallax for depth" in err and "no depth was read" in err
    assert json.loads((out / "depth.json").read_text())["reliable"] is False
    assert np.load(out / "confidence.npy").max() == 0.0
    assert (out / "denoised.png").exists() and (out / "fused.png").exists()
    assert_complete(out)


def test_a_sub_millimetre_burst_is_flagged_with_no_confident_depth():
    burst = generate_burst(seed=0, n_frames=12, width=320, height=240, sigma=0.02, baseline_scale=0.1)
    assert np.linalg.norm(burst.cam_from_world_t, axis=1).max() < 1e-3  # metres
    depth = estimate_depth(burst.to_burst(), method="photometric")
    assert not depth.reliable and not depth.motion.sees_depth
    assert "too little parallax for depth" in depth.warnings[0]
    assert depth.confidence.mean() < 0.2


@pytest.mark.parametrize("method", ["dmvs", "photometric"])
def test_too_little_parallax_gives_a_flagged_low_confidence_depth(method):
    small_motion = generate_burst(seed=0, n_frames=12, width=320, height=240, sigma=0.02, baseline_scale=0.3)
    depth = estimate_depth(small_motion.to_burst(), method=method)
    assert depth.motion.depth_parallax_px() < MIN_DEPTH_PARALLAX_PX
    assert not depth.reliable and "too little parallax" in depth.warnings[0]
    assert depth.confidence.max() <= 0.1
    hand_held = generate_burst(seed=0, n_frames=12, width=320, height=240, sigma=0.02)
    depth = estimate_depth(hand_held.to_burst(), method="propagation")
    assert depth.reliable and depth.motion.depth_parallax_px() > 2 * MIN_DEPTH_PARALLAX_PX


def test_a_stray_shot_is_left_out_of_the_motion(small_burst):
    burst = load_burst([small_burst / "frames"], load_intrinsics(small_burst / "intrinsics.json"))
    turn = cv2.getRotationMatrix2D((119.5, 89.5), 20.0, 1.0)
    images = burst.images.copy()
    images[5] = cv2.warpAffine(images[5], turn, (240, 180), borderMode=cv2.BORDER_REFLECT)
    motion = structure_from_small_motion(dataclasses.replace(burst, images=images))
    assert motion.frames == (0, 1, 2, 3, 4, 6, 7)
    assert len(motion.notes) == 1 and re.search(r"frame 005.png: only \d+ of its tracks fit .* a stray shot", motion.notes[0])
    assert structure_from_small_motion(burst).frames == tuple(range(8))


@pytest.mark.parametrize("scene, expected", [("plane", (0.0, 1.5)), ("true depths", (MIN_DEPTH_SIGNAL_TO_NOISE, np.inf))])
def test_the_depth_signal_to_noise_tells_depth_from_noise(bracketed_burst, true_tracks, scene, expected):
    tracks, inverse_depth = true_tracks
    if scene == "plane":  # every point at depth 1: one homography per frame explains the tracks exactly
        inverse_depth = np.ones_like(inverse_depth)
    truth = bracketed_burst.true_reconstruction()
    n_frames, n_points = tracks.xy.shape[:2]
    rays = pixel_rays(bracketed_burst.K, tracks.xy[0]) / inverse_depth[:, None]
    xy = np.stack([project(bracketed_burst.K, rays @ R.T + t)
                   for R, t in zip(truth.cam_from_world_R, truth.cam_from_world_t)])
    xy[1:] += np.random.default_rng(0).normal(0.0, 0.1, xy[1:].shape)  # tracking noise, px
    reconstruction = dataclasses.replace(truth, track_indices=np.arange(n_points), reference_xy=xy[0],
                                         inverse_depth=inverse_depth, inliers=np.ones((n_frames, n_points), bool))
    motion = MotionResult(dataclasses.replace(tracks, xy=xy), reconstruction, {}, bracketed_burst.K)
    assert expected[0] <= motion.depth_signal_to_noise() < expected[1]
