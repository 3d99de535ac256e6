"""Reliability: what the command does with bad, degraded and interrupted input, and when it calls a depth unreliable.

Three parts:

- *The matrix*: each case (a broken file, implausible intrinsics, a stray frame, an unusable OUT, a bad
  option, a stopped run, ...) run through ``burstdepth`` on a generated burst (16 bracketed frames of
  480x360, σ = 0.02) and on the real Samsung bracket's JPEGs (../shared/data) where the case is about JPEG
  files. Every ``run`` case is given an OUT that already holds a complete result; the row says the exit
  status, the one line the user sees (the error, or the notes and warnings of a run that went on), what OUT
  holds afterwards (as before, complete by its manifest, or absent) and, for runs that went on, the depth's
  bad pixels against the truth and its ``reliable`` flag (depth.json).
- *Parallax*: the depth's bad pixels against the parallax that shows it (MotionResult.depth_parallax_px,
  depth_signal_to_noise) on generated bursts whose camera path is scaled down and on the first k of the real kitchen frames
  (Kinect depth as the truth), with the pipeline's ``reliable`` flag: the flag should fall where the depth
  goes bad, and nowhere else.
- *Real bursts*: the parallax, the flag and the confident share on the real captures without ground truth
  (the Samsung bracket and subsets of it, the flower clip).

    python -m benchmarks.bench_reliability          # writes docs/reliability.md and docs/reliability_results.json
    python -m benchmarks.bench_reliability --quick  # the matrix only, and two parallax rows
"""

import contextlib
import dataclasses
import hashlib
import io
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from burstdepth.cli import main as burstdepth
from burstdepth.evaluation import depth_errors
from burstdepth.geometry.camera import intrinsics_matrix
from burstdepth.io import load_burst
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import MIN_DEPTH_PARALLAX_PX, MIN_DEPTH_SIGNAL_TO_NOISE, estimate_depth
from burstdepth.synth import generate_burst

from . import report
from .common import FLOWER, KITCHEN, SAMSUNG_BRACKET, argument_parser, run_info, shown_path
from .kinect import PRINCIPAL_POINT, colour_files, depth_in_colour, kinect_depth, kitchen_registration

MATRIX_BURST = dict(seed=2, n_frames=16, width=480, height=360, sigma=0.02)
PARALLAX_SCALES = (1.0, 0.6, 0.4, 0.3, 0.2)  # the generated camera paths scaled by these
PARALLAX_SEEDS = (0, 1)
KITCHEN_FRAMES = (3, 4, 6, 9, 14)  # the first k kitchen frames
SAMSUNG_SUBSETS = {"all 16": (slice(None), 8), "first 8": (slice(0, 8), 4), "last 8": (slice(8, 16), 4),
                   "every second": (slice(None, None, 2), 4)}  # frames and reference


@dataclasses.dataclass(frozen=True)
class Case:
    """One row of the matrix: ``prepare(work)`` spoils the copy of the burst in ``work`` (frames/,
    intrinsics.json, and out/: a copy of the earlier result ``earlier``) and returns the command's arguments,
    ``{frames}``, ``{K}`` and ``{out}`` filled in by the runner."""

    group: str
    name: str
    prepare: Callable[[Path], list[str]]
    stop: signal.Signals | None = None  # a signal sent once the run is writing its depth
    earlier: str = "full"  # OUT before the case: the earlier "full" result or a "depth-only" one


RUN = ["run", "{frames}", "--intrinsics", "{K}", "--out", "{out}", "--quiet"]


def _frame(work: Path, name: str) -> Path:
    return work / "frames" / name


def _spoil_frame(name: str, spoil: Callable[[np.ndarray], np.ndarray]) -> Callable[[Path], list[str]]:
    def prepare(work: Path) -> list[str]:
        path = _frame(work, name)
        cv2.imwrite(str(path), spoil(cv2.imread(str(path))))
        return RUN

    return prepare


def _write_frame(name: str, data: Callable[[bytes], bytes]) -> Callable[[Path], list[str]]:
    def prepare(work: Path) -> list[str]:
        path = _frame(work, name)
        path.write_bytes(data(path.read_bytes()))
        return RUN

    return prepare


def _rotated(degrees: float) -> Callable[[np.ndarray], np.ndarray]:
    def rotate(image: np.ndarray) -> np.ndarray:
        height, width = image.shape[:2]
        turn = cv2.getRotationMatrix2D(((width - 1) / 2, (height - 1) / 2), degrees, 1.0)
        return cv2.warpAffine(image, turn, (width, height), borderMode=cv2.BORDER_REFLECT)

    return rotate


def _another_scene(image: np.ndarray) -> np.ndarray:
    other = generate_burst(**{**MATRIX_BURST, "seed": 99, "n_frames": 2})
    return cv2.cvtColor(other.frames[1], cv2.COLOR_RGB2BGR)


def _all_frames(value: int) -> Callable[[Path], list[str]]:
    def prepare(work: Path) -> list[str]:
        for path in (work / "frames").iterdir():
            cv2.imwrite(str(path), np.full_like(cv2.imread(str(path)), value))
        return RUN

    return prepare


def _identical(work: Path) -> list[str]:
    first = (work / "frames" / "000.png").read_bytes()
    for path in (work / "frames").iterdir():
        path.write_bytes(first)
    return RUN


def _intrinsics(text: str) -> Callable[[Path], list[str]]:
    def prepare(work: Path) -> list[str]:
        (work / "intrinsics.json").write_text(text)
        return RUN

    return prepare


def _samsung(spoil: Callable[[bytes], bytes] | None) -> Callable[[Path], list[str]]:
    """The Samsung bracket's first 8 JPEGs (no intrinsics: from EXIF), the 4th spoiled by ``spoil``."""

    def prepare(work: Path) -> list[str]:
        folder = work / "samsung"
        folder.mkdir()
        for path in sorted(SAMSUNG_BRACKET.glob("*.JPG"))[:8]:
            shutil.copy(path, folder / path.name)
        if spoil is not None:
            fourth = sorted(folder.iterdir())[3]
            fourth.write_bytes(spoil(fourth.read_bytes()))
        return ["run", str(folder), "--reference", "4", "--out", "{out}", "--quiet", "--depth-only"]

    return prepare


def _scrambled_middle(data: bytes) -> bytes:
    middle = len(data) // 2
    noise = np.random.default_rng(0).integers(0, 256, 2000, dtype=np.uint8).tobytes()
    return data[:middle] + noise + data[middle + 2000:]


def _out(choose: Callable[[Path], Path]) -> Callable[[Path], list[str]]:
    def prepare(work: Path) -> list[str]:
        return ["run", "{frames}", "--intrinsics", "{K}", "--out", str(choose(work)), "--quiet"]

    return prepare


def _file(path: Path) -> Path:
    path.write_text("keep me")
    return path


def _foreign_folder(work: Path) -> Path:
    (work / "thesis").mkdir()
    (work / "thesis" / "chapter1.tex").write_text("keep me")
    return work / "thesis"


def _effect(argv: list[str], spoil: Callable[[Path], object] = lambda out: None) -> Callable[[Path], list[str]]:
    """refocus / stylize on the earlier result in OUT, spoiled first by ``spoil(out)``."""

    def prepare(work: Path) -> list[str]:
        spoil(work / "out")
        return [argv[0], "{out}", *argv[1:], "--quiet"]

    return prepare


def _pickled_weights(work: Path) -> list[str]:
    import torch

    torch.save({"state_dict": {}, "metadata": {"made by": Path("elsewhere")}}, work / "pickled.pt")
    return RUN + ["--method", "dmvs", "--weights", str(work / "pickled.pt")]


def _hidden_file(work: Path) -> list[str]:
    _frame(work, "._000.png").write_bytes(b"\x00\x05\x16\x07 AppleDouble")
    return RUN


def _two_frames(work: Path) -> list[str]:
    for path in sorted((work / "frames").iterdir())[2:]:
        path.unlink()
    return RUN


def _no_intrinsics_file(work: Path) -> list[str]:
    (work / "intrinsics.json").unlink()
    return RUN


def _args(*argv: str) -> Callable[[Path], list[str]]:
    return lambda work: list(argv)


def cases() -> list[Case]:
    return [
        Case("frames", "two frames only", _two_frames),
        Case("frames", "a frame of another size", _spoil_frame("005.png", lambda image: image[:100, :100])),
        Case("frames", "a frame turned by 90°", _spoil_frame("005.png", lambda image: cv2.rotate(image, 0))),
        Case("frames", "a text file named .png", _write_frame("005.png", lambda data: b"not an image")),
        Case("frames", "an empty file", _write_frame("005.png", lambda data: b"")),
        Case("frames", "a truncated PNG", _write_frame("005.png", lambda data: data[: len(data) // 2])),
        Case("frames", "a 16-bit frame among 8-bit ones",
             _spoil_frame("005.png", lambda image: image.astype(np.uint16) * 257)),
        Case("frames", "every frame flat grey", _all_frames(128)),
        Case("frames", "every frame saturated", _all_frames(255)),
        Case("frames", "every frame the same (a tripod)", _identical),
        Case("frames", "a saturated frame", _spoil_frame("005.png", lambda image: np.full_like(image, 255))),
        Case("frames", "a black frame", _spoil_frame("005.png", lambda image: np.zeros_like(image))),
        Case("frames", "a frame turned by 20° (a stray shot)", _spoil_frame("005.png", _rotated(20.0))),
        Case("frames", "a frame of another scene", _spoil_frame("005.png", _another_scene)),
        Case("frames", "a hidden AppleDouble file (._000.png)", _hidden_file),
        Case("frames", "reference out of range", lambda work: RUN + ["--reference", "40"]),
        Case("real JPEGs", "the Samsung bracket, first 8 frames", _samsung(None)),
        Case("real JPEGs", "its 4th frame truncated to 60 %", _samsung(lambda data: data[: len(data) * 6 // 10])),
        Case("real JPEGs", "its 4th frame scrambled in the middle", _samsung(_scrambled_middle)),
        Case("intrinsics", "missing file", _no_intrinsics_file),
        Case("intrinsics", "not JSON", _intrinsics("{fx: 300")),
        Case("intrinsics", '"fx": true', _intrinsics('{"fx": true, "fy": 400, "cx": 160, "cy": 120}')),
        Case("intrinsics", '"fx": NaN', _intrinsics('{"fx": NaN, "fy": 400, "cx": 160, "cy": 120}')),
        Case("intrinsics", "fx 1e-9", _intrinsics('{"fx": 1e-9, "fy": 1e-9, "cx": 160, "cy": 120}')),
        Case("intrinsics", "fx 1e12", _intrinsics('{"fx": 1e12, "fy": 1e12, "cx": 160, "cy": 120}')),
        Case("intrinsics", "principal point far outside",
             _intrinsics('{"fx": 400, "fy": 400, "cx": 5000, "cy": 120}')),
        Case("intrinsics", "width/height not the frames'",
             _intrinsics('{"fx": 400, "fy": 400, "cx": 160, "cy": 120, "width": 640, "height": 480}')),
        Case("weights", "--method dmvs --weights missing",
             lambda work: RUN + ["--method", "dmvs", "--weights", str(work / "nonexistent.pt")]),
        Case("weights", "--method dmvs --weights a text file",
             lambda work: RUN + ["--method", "dmvs", "--weights", str(_file(work / "corrupt.pt"))]),
        Case("weights", "--method dmvs --weights a pickle of other objects", _pickled_weights),
        Case("output", "OUT is a file", _out(lambda work: _file(work / "out.txt"))),
        Case("output", "OUT is the input folder", _out(lambda work: work / "frames")),
        Case("output", "OUT holds the input", _out(lambda work: work)),
        Case("output", "OUT holds other files", _out(_foreign_folder)),
        Case("output", "--out ''", _out(lambda work: Path(""))),
        Case("output", "OUT under a file", _out(lambda work: _file(work / "plain") / "out")),
        Case("output", "a depth-only run into an earlier full result", lambda work: RUN + ["--depth-only"]),
        Case("stopped", "Ctrl-C (SIGINT) while the depth is written", lambda work: RUN, signal.SIGINT),
        Case("stopped", "SIGTERM while the depth is written", lambda work: RUN, signal.SIGTERM),
        Case("stopped", "SIGKILL while the depth is written", lambda work: RUN, signal.SIGKILL),
        Case("options", "--labels 20000", lambda work: RUN + ["--method", "planesweep", "--labels", "20000"]),
        Case("options", "--every 0", lambda work: RUN + ["--every", "0"]),
        Case("options", "refocus --aperture nan", _args("refocus", "{out}", "--aperture", "nan")),
        Case("options", "refocus --aperture -5", _args("refocus", "{out}", "--aperture", "-5")),
        Case("options", "refocus --focus-depth 0", _args("refocus", "{out}", "--focus-depth", "0")),
        Case("options", "synth --sigma -1", _args("synth", "{out}", "--sigma", "-1")),
        Case("effects", "refocus on a complete result", _effect(["refocus"])),
        Case("effects", "refocus without a manifest", _effect(["refocus"], lambda out: (out / "manifest.json").unlink())),
        Case("effects", "refocus on a truncated depth.npy",
             _effect(["refocus"], lambda out: (out / "depth.npy").write_bytes((out / "depth.npy").read_bytes()[:999]))),
        Case("effects", "stylize on garbage depth.npy",
             _effect(["stylize", "--near", "0.5", "--far", "1.5"], lambda out: (out / "depth.npy").write_text("x"))),
        Case("effects", "refocus on a depth-only result", _effect(["refocus"]), earlier="depth-only"),
    ]


def _tree(folder: Path) -> dict[str, str] | None:
    if not folder.exists():
        return None
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _state(work: Path, before: dict) -> str:
    """What a case left in its folder ``work``: "as before", "OUT complete" (only OUT changed, and every file of
    it as its manifest says) or "CHANGED" with the paths."""
    after = _tree(work)
    if after == before:
        return "as before"
    changed = sorted(name for name in before.keys() | after.keys() if before.get(name) != after.get(name))
    out = work / "out"
    if all(name.startswith("out/") for name in changed) and (out / "manifest.json").is_file():
        recorded = {name: entry["sha256"] for name, entry in json.loads((out / "manifest.json").read_text())["files"].items()}
        if recorded == {k: v for k, v in _tree(out).items() if k != "manifest.json"}:
            return "OUT complete"
    return "CHANGED: " + ", ".join(changed[:3]) + (", ..." if len(changed) > 3 else "")


def _command(argv: list[str]) -> tuple[int, str]:
    """Exit status and standard error of ``burstdepth argv`` run in this process."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            status = burstdepth(argv)
        except SystemExit as stop:  # argparse's usage errors
            status = stop.code
    return status, err.getvalue()


def _default_interrupt() -> None:
    """In a started run, before it execs: Ctrl-C's default action. A benchmark started in the background (``&``,
    nohup) has SIGINT ignored, its children inherit that, and Python keeps an inherited ignore."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _stopped(argv: list[str], stop: signal.Signals, work: Path) -> tuple[int, str]:
    """Exit status and standard error of ``burstdepth argv`` in a process sent ``stop`` once its staging folder
    holds depth.npy."""
    process = subprocess.Popen([sys.executable, "-m", "burstdepth", *argv], stderr=subprocess.PIPE, text=True,
                               preexec_fn=_default_interrupt)
    deadline = time.monotonic() + 120
    while process.poll() is None and time.monotonic() < deadline:
        if any((p / "depth.npy").exists() for p in work.glob(".out.partial-*")):
            process.send_signal(stop)
            break
        time.sleep(0.002)
    _, err = process.communicate()
    if stop == signal.SIGKILL:  # the next run beside it clears what it left
        err += f"(killed; hidden staging folders left: {len(list(work.glob('.out.partial-*')))}"
        _command(["synth", str(work / "later"), "--frames", "2", "--width", "8", "--height", "8", "--quiet"])
        shutil.rmtree(work / "later")
        err += f", after the next command beside it: {len(list(work.glob('.out.partial-*')))})"
    return process.returncode, err


def _said(err: str, work: Path) -> str:
    """The lines the user sees (the case's folder shown as CASE), traceback flagged."""
    lines = [line.replace(str(work), "CASE") for line in err.strip().splitlines() if line.strip()]
    if any("Traceback" in line for line in lines):
        return "TRACEBACK: " + lines[-1]
    return " / ".join(lines) if lines else "(nothing)"


def run_matrix(work_root: Path) -> list[dict]:
    """Every case of :func:`cases`, each in a fresh copy of the burst with a complete earlier result as OUT."""
    source = work_root / "source"
    synthetic = generate_burst(**MATRIX_BURST)
    synthetic.save(source)
    earlier = work_root / "earlier"
    base = [str(source / "frames"), "--intrinsics", str(source / "intrinsics.json"), "--quiet"]
    assert burstdepth(["run", *base, "--out", str(earlier)]) == 0
    depth_only = work_root / "earlier_depth_only"
    assert burstdepth(["run", *base, "--out", str(depth_only), "--depth-only"]) == 0
    rows = []
    for number, case in enumerate(cases()):
        work = work_root / f"case{number:02d}"
        shutil.copytree(source, work)
        out = work / "out"
        shutil.copytree(depth_only if case.earlier == "depth-only" else earlier, out)
        argv = case.prepare(work)
        before = _tree(work)
        filled = [a.format(frames=work / "frames", K=work / "intrinsics.json", out=out) for a in argv]
        start = time.perf_counter()
        status, err = _stopped(filled, case.stop, work) if case.stop else _command(filled)
        row = {"group": case.group, "case": case.name, "status": status, "said": _said(err, work),
               "left": _state(work, before),
               "seconds": time.perf_counter() - start, "bad": None, "reliable": None}
        if status == 0 and argv[0] == "run" and (out / "depth.json").exists():
            row["reliable"] = json.loads((out / "depth.json").read_text())["reliable"]
            if "samsung" not in filled[1]:
                row["bad"] = depth_errors(np.load(out / "depth.npy"), synthetic.depth).bad_pixel_rate
        print(json.dumps(row), flush=True)
        rows.append(row)
        shutil.rmtree(work, ignore_errors=True)
    return rows


def _depth_row(name: str, burst, truth: np.ndarray | None = None, valid: np.ndarray | None = None) -> dict:
    result = estimate_depth(burst)
    row = {"burst": name, "frames": burst.n_frames, "parallax_px": result.motion.depth_parallax_px(),
           "signal_to_noise": result.motion.depth_signal_to_noise(),
           "reliable": result.reliable, "warnings": list(result.warnings),
           "confident_share": float(np.mean(result.confidence >= 0.3)), "bad": None, "refused": None}
    if truth is not None:
        row["bad"] = depth_errors(depth_from_inverse_depth(result.inverse_depth), truth, valid).bad_pixel_rate
    print(json.dumps(row), flush=True)
    return row


def parallax_rows(quick: bool) -> list[dict]:
    """Bad pixels against parallax: generated bursts with scaled camera paths, then the first k kitchen frames."""
    rows = []
    for seed in PARALLAX_SEEDS[:1] if quick else PARALLAX_SEEDS:
        for scale in (PARALLAX_SCALES[0], PARALLAX_SCALES[-2]) if quick else PARALLAX_SCALES:
            synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=0.02, baseline_scale=scale)
            try:
                rows.append({**_depth_row(f"generated seed {seed}, path x{scale}", synthetic.to_burst(),
                                          synthetic.depth), "scale": scale})
            except Exception as error:  # refused: too little motion
                rows.append({"burst": f"generated seed {seed}, path x{scale}", "scale": scale, "refused": str(error)})
    if quick or not KITCHEN.is_dir():
        return rows
    registration = kitchen_registration()
    files = colour_files()
    depth, valid = depth_in_colour(*kinect_depth(files[0]), registration)
    K = intrinsics_matrix(registration.colour_focal_px, registration.colour_focal_px, *PRINCIPAL_POINT)
    for count in KITCHEN_FRAMES:
        try:
            rows.append(_depth_row(f"kitchen, first {count} frames", load_burst(files[:count], K), depth, valid))
        except Exception as error:
            rows.append({"burst": f"kitchen, first {count} frames", "refused": str(error)})
    return rows


def real_rows() -> list[dict]:
    """The flag on real captures without ground truth."""
    rows = []
    if SAMSUNG_BRACKET.is_dir():
        files = sorted(SAMSUNG_BRACKET.glob("*.JPG"))
        for name, (frames, reference) in SAMSUNG_SUBSETS.items():
            rows.append(_depth_row(f"Samsung bracket, {name}", load_burst(files[frames], None, reference=reference)))
    if FLOWER.is_file():
        rows.append(_depth_row("flower clip", load_burst([FLOWER], None)))
    return rows


def main() -> None:
    args = argument_parser(__doc__, "the matrix and two parallax rows").parse_args()
    with tempfile.TemporaryDirectory() as work:
        matrix = run_matrix(Path(work))
    results = {
        "run": run_info(__name__),
        "settings": {"matrix_burst": MATRIX_BURST, "min_parallax_px": MIN_DEPTH_PARALLAX_PX,
                     "min_signal_to_noise": MIN_DEPTH_SIGNAL_TO_NOISE,
                     "samsung": shown_path(SAMSUNG_BRACKET), "kitchen": shown_path(KITCHEN)},
        "matrix": matrix,
        "parallax": parallax_rows(args.quick),
        "real": [] if args.quick else real_rows(),
        "summary": {"cases": len(matrix), "tracebacks": sum(row["said"].startswith("TRACEBACK") for row in matrix),
                    "changed": sum(row["left"].startswith("CHANGED") for row in matrix)},
    }
    report.write("reliability", results, args.docs)


if __name__ == "__main__":
    main()
