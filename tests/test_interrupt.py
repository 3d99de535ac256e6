"""A run stopped part-way (an error while writing, Ctrl-C, SIGTERM, SIGKILL) leaves OUT as it was or complete."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from output_checks import assert_complete, staging_left, tree

from burstdepth import cli
from burstdepth.cli import EXIT_ERROR, main
from burstdepth.synth import generate_burst


@pytest.fixture(scope="module")
def burst(tmp_path_factory):
    """8 bracketed frames of 240x180 saved as a burst folder, and a complete earlier result of it."""
    folder = tmp_path_factory.mktemp("interrupt")
    generate_burst(seed=5, n_frames=8, width=240, height=180, sigma=0.01).save(folder)
    earlier = folder / "earlier"
    assert main(["run", str(folder / "frames"), "--intrinsics", str(folder / "intrinsics.json"), "--out", str(earlier),
                 "--method", "propagation", "--quiet"]) == 0
    return folder


def _args(burst: Path, out: Path) -> list[str]:
    return ["run", str(burst / "frames"), "--intrinsics", str(burst / "intrinsics.json"), "--out", str(out),
            "--method", "propagation", "--reference", "2", "--quiet"]


def _earlier_result(burst: Path, tmp_path: Path) -> tuple[Path, dict]:
    out = tmp_path / "out"
    shutil.copytree(burst / "earlier", out)
    return out, tree(out)


def _full_disk(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "points.ply")


def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


@pytest.mark.parametrize("where, failure, status, message", [
    ("write_point_cloud", _full_disk, EXIT_ERROR, "burstdepth: error: No space left on device: points.ply"),
    ("make_photographs", _interrupt, 130, "burstdepth: interrupted"),
    ("write_run_report", _interrupt, 130, "burstdepth: interrupted"),
])
def test_a_run_failing_while_it_writes_leaves_the_earlier_result(burst, tmp_path, capsys, monkeypatch, where,
                                                                 failure, status, message):
    out, before = _earlier_result(burst, tmp_path)
    if where == "write_run_report":
        monkeypatch.setattr("burstdepth.report.write_run_report", failure)
    else:
        monkeypatch.setattr(cli, where, failure)
    assert main(_args(burst, out)) == status
    assert capsys.readouterr().err.strip().splitlines()[-1] == message
    assert tree(out) == before and staging_left(tmp_path) == []


def _start(burst: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "burstdepth", *_args(burst, out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for(condition, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "the run never got there"
        time.sleep(0.005)


def _staging(parent: Path) -> list[Path]:
    return [parent / name for name in staging_left(parent)]


# when the signal comes: as soon as the process starts, once the run has made its staging folder (the depth
# being computed), once the depth's files are in it (the photographs being made and written)
MOMENTS = {
    "starting": lambda parent: True,
    "computing": lambda parent: bool(_staging(parent)),
    "writing": lambda parent: any((staging / "depth.npy").exists() for staging in _staging(parent)),
}


@pytest.mark.parametrize("moment", MOMENTS)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_a_stopped_run_leaves_the_earlier_result_or_a_complete_one(burst, tmp_path, signum, moment):
    out, before = _earlier_result(burst, tmp_path)
    process = _start(burst, out)
    try:
        _wait_for(lambda: MOMENTS[moment](tmp_path) or process.poll() is not None)
        process.send_signal(signum)
        _, err = process.communicate(timeout=120)
    finally:
        process.kill()
    assert "Traceback" not in err, err
    if process.returncode == 0:  # it finished before the signal came
        assert json.loads((out / "manifest.json").read_text())["options"]["reference"] == 2
        assert_complete(out)
        return
    assert process.returncode in (130, 143, -signum), (process.returncode, err)  # -signum: before Python was up
    assert tree(out) == before
    if signum != signal.SIGKILL:
        assert staging_left(tmp_path) == []
        return
    # a killed run leaves its hidden staging folder at most; the next run beside it removes it
    assert main(_args(burst, out)) == 0
    assert staging_left(tmp_path) == [] and assert_complete(out)["options"]["reference"] == 2


def test_ctrl_c_while_an_import_swallows_it_stops_the_command(tmp_path, monkeypatch):
    """torch's import can swallow the KeyboardInterrupt of a Ctrl-C that lands inside it (scipy.fft's turns it into
    an ImportError); the command imports such modules holding the signal back and raises it once the import is
    done."""
    (tmp_path / "swallowing.py").write_text(
        "import os, signal\n"
        "try:\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "except BaseException:\n"
        "    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    from burstdepth.held_signals import imported_holding_signals

    with pytest.raises(KeyboardInterrupt):
        imported_holding_signals("swallowing")
    assert "swallowing" in sys.modules  # the import itself went through
