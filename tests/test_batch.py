"""`burstdepth batch`: many bursts on a Dask LocalCluster, a summary row each, resume, failures reported."""

import csv
import json
import subprocess

import cv2
import numpy as np
import pytest

from burstdepth import batch
from burstdepth.batch import find_bursts, is_complete, run_batch
from burstdepth.cli import main
from burstdepth.errors import BurstInputError
from burstdepth.synth import generate_burst

OPTIONS = {"method": "propagation", "depth_only": True}


@pytest.fixture(scope="module")
def bursts(tmp_path_factory):
    """ROOT with two small generated bursts (as `burstdepth synth` writes them) and one broken one."""
    root = tmp_path_factory.mktemp("bursts")
    for seed, name in ((2, "alpha"), (3, "beta")):
        generate_burst(seed=seed, n_frames=8, width=160, height=120, sigma=0.01).save(root / name)
    broken = root / "gamma"
    broken.mkdir()
    for i, size in enumerate(((160, 120), (160, 120), (80, 60))):  # frames of different sizes
        cv2.imwrite(str(broken / f"{i:03d}.png"), np.full((size[1], size[0], 3), 100 + i, np.uint8))
    return root


@pytest.fixture(scope="module")
def first_run(bursts, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch") / "out"
    rows = run_batch(bursts, out, OPTIONS, workers=2)
    return out, rows


def test_bursts_are_found_in_sub_folders_and_frames_folders(bursts):
    tasks = find_bursts(bursts)
    assert [task.name for task in tasks] == ["alpha", "beta", "gamma"]
    assert tasks[0].source == bursts / "alpha" / "frames" and tasks[0].intrinsics == bursts / "alpha" / "intrinsics.json"
    assert tasks[2].source == bursts / "gamma" and tasks[2].intrinsics is None


def test_two_complete_outputs_and_one_clear_failure(first_run):
    out, rows = first_run
    by_name = {row.name: row for row in rows}
    assert [by_name[name].status for name in ("alpha", "beta", "gamma")] == ["done", "done", "failed"]
    assert "size" in by_name["gamma"].message and "\n" not in by_name["gamma"].message
    for name in ("alpha", "beta"):
        row = by_name[name]
        assert is_complete(out / name)
        cameras = json.loads((out / name / "cameras.json").read_text())
        assert row.frames == len(cameras["frames"]) == 8
        assert row.tracks == cameras["sparse"]["points"] > 0
        assert row.reprojection_rms_px == cameras["sparse"]["reprojection_rms_px"]
        assert row.seconds > 0
    assert not (out / "gamma").exists()  # nothing half-written


def test_summary_files_hold_one_row_per_burst(first_run):
    out, rows = first_run
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["bursts"], summary["done"], summary["failed"]) == (3, 2, 1)
    assert [row["name"] for row in summary["rows"]] == ["alpha", "beta", "gamma"]
    with open(out / "summary.csv", newline="") as file:
        table = list(csv.DictReader(file))
    assert [row["status"] for row in table] == ["done", "done", "failed"]
    assert table[0]["frames"] == "8" and float(table[0]["reprojection_rms_px"]) == rows[0].reprojection_rms_px
    assert table[2]["message"] == rows[2].message


def test_resume_runs_nothing_that_is_complete(first_run, bursts, tmp_path, monkeypatch):
    out, _ = first_run
    stamps = {name: (out / name / "manifest.json").stat().st_mtime_ns for name in ("alpha", "beta")}
    complete_only = tmp_path / "root"
    complete_only.mkdir()
    for name in ("alpha", "beta"):
        (complete_only / name).symlink_to(bursts / name)

    def no_cluster(*args):
        raise AssertionError("a cluster was started though every burst is complete")

    monkeypatch.setattr(batch, "_client", no_cluster)
    rows = run_batch(complete_only, out, OPTIONS, resume=True)
    assert [row.status for row in rows] == ["complete", "complete"]
    assert rows[0].tracks is not None and rows[0].seconds is None
    assert stamps == {name: (out / name / "manifest.json").stat().st_mtime_ns for name in ("alpha", "beta")}


def test_a_changed_result_is_not_taken_as_complete(first_run, tmp_path):
    out, _ = first_run
    copy = tmp_path / "alpha"
    subprocess.run(["cp", "-r", str(out / "alpha"), str(copy)], check=True)
    assert is_complete(copy)
    np.save(copy / "depth.npy", np.zeros((2, 2)))
    assert not is_complete(copy)


@pytest.mark.parametrize("arguments, message", [
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"], "--workers sizes a local cluster"),
    (["--scheduler", "tcp://127.0.0.1:1"], "cannot reach a Dask scheduler"),
])
def test_batch_option_errors_take_one_line(bursts, tmp_path, capsys, monkeypatch, arguments, message):
    monkeypatch.setattr(batch, "_SCHEDULER_TIMEOUT_S", 1)
    assert main(["batch", str(bursts), "--out", str(tmp_path / "o"), *arguments]) == 1
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and message in error


def test_a_folder_without_bursts_is_refused(tmp_path):
    with pytest.raises(BurstInputError, match="holds no burst"):
        find_bursts(tmp_path)
    cv2.imwrite(str(tmp_path / "000.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(BurstInputError, match="holds images itself"):
        find_bursts(tmp_path)


def test_the_command_passes_run_options_and_sums_up(first_run, bursts, tmp_path, monkeypatch, capsys):
    out, _ = first_run
    root = tmp_path / "root"
    root.mkdir()
    (root / "alpha").symlink_to(bursts / "alpha")
    passed = []
    monkeypatch.setattr(batch, "run_batch", lambda *args, **kwargs: passed.append((args, kwargs)) or [
        batch.BurstRow("alpha", "complete", frames=8)])
    assert main(["batch", str(root), "--out", str(out), "--resume", "--method", "planesweep", "--depth-only"]) == 0
    (given_root, given_out, options), keywords = passed[0]
    assert (given_root, given_out, keywords["resume"]) == (root, out, True)
    assert options["method"] == "planesweep" and options["depth_only"] and "frames" not in options
    assert "1 bursts: 0 run, 1 already complete, 0 failed" in capsys.readouterr().err


def test_an_unknown_run_option_fails_that_burst_in_one_line(bursts, tmp_path):
    row = batch.run_burst(find_bursts(bursts)[0], tmp_path, {"methd": "propagation"})
    assert row.status == "failed" and "'methd' is not an option" in row.message


def test_a_result_made_with_other_options_is_run_again(first_run, bursts):
    out, _ = first_run
    alpha = find_bursts(bursts)[0]
    assert is_complete(out / "alpha", batch._recorded_options(alpha, out, OPTIONS))
    assert not is_complete(out / "alpha", batch._recorded_options(alpha, out, {**OPTIONS, "method": "planesweep"}))
    assert not is_complete(out / "alpha", batch._recorded_options(alpha, out, {"depth_only": True}))  # dmvs
