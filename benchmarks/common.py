"""What the benchmarks share: paths, the bursts they run on, their targets, error rows, timing and where they ran.

The benchmarks run from the repository root as modules, ``python -m benchmarks.<name>``; each writes its
results to ``docs/<report>_results.json`` and renders ``docs/<report>.md`` from them (benchmarks.report).
"""

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import date
from pathlib import Path

import cv2
import numpy as np

from burstdepth.depth.initial import InitialDepthConfig
from burstdepth.depth.median_filter import weighted_median
from burstdepth.depth.propagation import propagate
from burstdepth.evaluation import depth_errors
from burstdepth.nets.loading import SHIPPED_WEIGHTS
from burstdepth.nets.train import FINAL_WEIGHTS, PRETRAINED_WEIGHTS
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.synth import SyntheticBurst, generate_burst

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
OUT = ROOT / "out"  # caches and training runs, not committed
DATA = ROOT.parent / "shared" / "data"  # real captures beside the repository (optional: benchmarks skip them)
KITCHEN = DATA / "kitchen-7scenes"
FLOWER = DATA / "flower" / "Flower.avi"
SAMSUNG_BRACKET = DATA / "bracket-samsung"

WEIGHTS_DIR = SHIPPED_WEIGHTS.parent
PRETRAINED = WEIGHTS_DIR / PRETRAINED_WEIGHTS  # the shipped run's weights before fine-tuning (the paper's ablation)
# the first training command of docs/training.md: its weights before the small-motion stage (when out/ holds them)
FIRST_RUN = OUT / "residual_flow_train_per_image" / FINAL_WEIGHTS
# the held-out generated pairs of the network's benchmarks: distinct from the training seed and from
# TrainConfig.validation_seed (2018)
VALIDATION_SEED = 7000


@dataclass(frozen=True)
class GeneratedBurst:
    """One generated burst of the benchmarks: 28 frames of 640x480 unless said otherwise."""

    seed: int
    sigma: float  # signal-dependent noise level
    bracketed: bool

    @property
    def kind(self) -> str:
        """"bracketed σ=0.02" or "constant σ=0.05"."""
        return f"{'bracketed' if self.bracketed else 'constant'} σ={self.sigma}"

    @property
    def name(self) -> str:
        return f"{self.kind} seed {self.seed}"

    def generate(self, n_frames: int = 28, width: int = 640, height: int = 480) -> SyntheticBurst:
        return generate_burst(seed=self.seed, n_frames=n_frames, width=width, height=height, sigma=self.sigma,
                              bracketed=self.bracketed)


def _bursts(*groups: tuple[tuple[int, ...], float, bool]) -> tuple[GeneratedBurst, ...]:
    return tuple(GeneratedBurst(seed, sigma, bracketed) for seeds, sigma, bracketed in groups for seed in seeds)


# three of each kind: bracketed at sigma 0.02 and 0.05, constant exposure at 0.02
SFSM_BURSTS = _bursts(((0, 1, 2), 0.02, True), ((3, 4, 5), 0.05, True), ((6, 7, 8), 0.02, False))
# two of each kind: bracketed and constant, sigma 0.02 and 0.05
DEPTH_BURSTS = _bursts(((0, 1), 0.02, True), ((3, 4), 0.05, True), ((6, 7), 0.02, False), ((9, 10), 0.05, False))
ALIGN_BURSTS = _bursts(((0, 1), 0.02, True), ((9, 10), 0.05, False))  # bracketed at 0.02, constant at 0.05
CALIBRATION_BURSTS = _bursts(((0, 1, 2), 0.02, True), ((6, 7), 0.02, False))
CAPTURE_BURSTS = _bursts(((0,), 0.02, True), ((3,), 0.05, True), ((6,), 0.02, False))  # one of three kinds

CONFIDENT = 0.5  # the depth benchmarks count a pixel of at least this confidence as confident

TARGETS = {  # what the issues ask for, per report
    "sfsm": {"rms_px": 0.3, "rotation_deg": 0.02, "translation_deg": 3.0, "inverse_depth_pct": 3.0, "tracks": 500,
             "time_s": 1.0},
    "init_depth": {"bad_pixel_median": 0.10, "propagate_s": 0.5, "derotate_s": 0.2},
    "depth": {"bad_median": 0.025, "bad_worst": 0.04, "bad_kitchen": 0.06, "rmse_ratio": 0.7, "run_s": 10.0},
    "align": {"aligned_db": 33.0, "gap_db": 5.0, "denoise_gain_db": 6.0},
    "calibration": {"focal_pct": 2.0, "bad_points": 1.0},
    "training": {"bracketed_reduction_pct": 50.0, "time_s": 0.2},  # EPE reduction on bracketed pairs; s per VGA pair
}


def shown_path(path: Path) -> str:
    """A path as results and pages show it: relative to the repository where it lies inside the repository or
    beside it (../shared/data), else as given."""
    resolved = Path(path).resolve()
    for base, prefix in ((ROOT, ""), (ROOT.parent, "../")):
        if resolved.is_relative_to(base):
            return prefix + str(resolved.relative_to(base))
    return str(path)


def truth_gauge(reconstruction, truth_inverse_depth: np.ndarray) -> float:
    """The median ratio of the (H, W) true inverse depth at a reconstruction's points in front of the camera to
    their inverse depths: what takes its gauge to the truth's."""
    xy = np.round(reconstruction.reference_xy).astype(int)
    in_front = reconstruction.inverse_depth > 0
    rows = xy[in_front, 1].clip(0, truth_inverse_depth.shape[0] - 1)
    columns = xy[in_front, 0].clip(0, truth_inverse_depth.shape[1] - 1)
    return float(np.median(truth_inverse_depth[rows, columns] / reconstruction.inverse_depth[in_front]))


def error_row(inverse_depth: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """Bad-pixel rate and RMSE of an (H, W) inverse depth against an (H, W) z-depth truth (w <= 0: unknown)."""
    errors = depth_errors(depth_from_inverse_depth(inverse_depth), truth, valid)
    return {"bad_pixel_rate": errors.bad_pixel_rate, "rmse": errors.rmse}


def propagated_depth(reference: np.ndarray, xy: np.ndarray, inverse_depth: np.ndarray,
                     config: InitialDepthConfig = InitialDepthConfig()) -> np.ndarray:
    """(H, W) float32: (P, 2) points' (P,) inverse depths propagated over the (H, W, 3) float32 reference and
    median-filtered, as the pipeline makes its initial depth from its sparse points."""
    dense = propagate(reference, xy, inverse_depth, config.propagation)
    return weighted_median(dense, reference, config.median)


# runs the command as users run it (burstdepth.__main__: its process options, then the command line from sys.argv)
# in a fresh interpreter and prints last its peak resident memory (kB), VmHWM, the high-water mark of the
# interpreter's own address space. Not ru_maxrss: Linux carries that over fork and exec from this process, so
# after generating a 12 MP burst here it reported 12.1 GiB for a run that peaks at 5.8 GiB; then its user and
# system CPU seconds (os.times: every thread of the process)
_RUNNER = ("import os, sys; from burstdepth.__main__ import main; code = main(); times = os.times(); "
           "print(next(line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM:')), "
           "times.user, times.system); sys.exit(code)")


def run_command_line(frames: Path, out: Path, options: Sequence[str] = ()) -> list[str]:
    """The command line of ``burstdepth run FRAMES --out OUT --quiet OPTIONS`` in a fresh interpreter, printing its
    peak resident memory (kB) and its user and system CPU seconds (all its threads) last."""
    return [sys.executable, "-c", _RUNNER, "run", str(frames), "--out", str(out), "--quiet", *options]


def run_cli(frames: Path, out: Path, options: Sequence[str] = (), source: Path | None = None) -> dict:
    """Wall seconds, peak resident memory (GiB, 2**30 bytes), user and system CPU seconds and stage seconds
    (timings.json) of one ``burstdepth run FRAMES --out OUT --quiet OPTIONS``, in a fresh interpreter; with
    ``source`` (a folder holding a ``burstdepth`` package, e.g. an older checkout's src/), that package's instead of
    the installed one."""
    command = run_command_line(frames, out, options)
    environment = None if source is None else {**os.environ, "PYTHONPATH": str(source)}
    start = time.perf_counter()
    completed = subprocess.run(command, capture_output=True, text=True, check=True, env=environment)
    wall = time.perf_counter() - start
    peak_kb, user_s, system_s = completed.stdout.strip().splitlines()[-1].split()
    return {"wall_s": wall, "peak_gb": int(peak_kb) / 1024**2, "user_s": float(user_s), "system_s": float(system_s),
            "stages_s": json.loads((out / "timings.json").read_text())["seconds"]}


def median_run(runs: Sequence[dict]) -> dict:
    """The run (run_cli's) of median wall time, with every run's wall seconds as ``walls_s``."""
    median = sorted(runs, key=lambda run: run["wall_s"])[len(runs) // 2]
    return {**median, "walls_s": [run["wall_s"] for run in runs]}


def cached_burst(source, folder: Path, n_frames: int = 28, width: int = 640, height: int = 480) -> Path:
    """``folder`` holding the burst ``source`` (a GeneratedBurst or photo_textures.PhotoBurst) generates at this size:
    frames/NNN.png, intrinsics.json and depth.npy (the truth); generated once, then read from there."""
    if not (folder / "depth.npy").exists():
        start = time.perf_counter()
        synthetic = source.generate(n_frames=n_frames, width=width, height=height)
        frames = folder / "frames"
        frames.mkdir(parents=True, exist_ok=True)
        for index, frame in enumerate(synthetic.frames):
            cv2.imwrite(str(frames / f"{index:03d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        K = synthetic.K
        (folder / "intrinsics.json").write_text(json.dumps(
            {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": width, "height": height}))
        np.save(folder / "depth.npy", synthetic.depth)
        print(f"{source.name}, {n_frames} frames of {width}x{height}: generated in {time.perf_counter() - start:.0f} s",
              flush=True)
    return folder


def median_time(function: Callable[[], object], repeats: int) -> tuple[object, float]:
    """(result of the last call, median wall seconds over ``repeats`` calls)."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return result, float(np.median(times))


def cpu_name() -> str:
    """The CPU's model name from /proc/cpuinfo where there is one, else what Python knows of it."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def bfloat16_network() -> bool:
    """Whether the network takes its bfloat16 fast path on this CPU (AMX), as the pipeline decides it."""
    import torch  # here: most benchmarks never load the network

    from burstdepth.nets.model import bfloat16_is_fast

    return bfloat16_is_fast(torch.device("cpu"))


def machine_description() -> str:
    """Where a benchmark ran: architecture, CPU, cores, and whether the network's bfloat16 fast path runs (the
    network's time differs several-fold between the two)."""
    fast = "bfloat16 network (AMX)" if bfloat16_network() else "float32 network (no AMX)"
    return f"{platform.machine()}, {cpu_name()}, {os.cpu_count()} cores, {fast}"


def run_info(module: str) -> dict:
    """When and where a benchmark ran, and the command that reproduces it (``module``: its __name__); ``note``: a
    sentence a page adds about them (None; set by hand where a page was made with code that has since changed)."""
    if module == "__main__":  # run by python -m: the module's own name is in its spec
        module = sys.modules["__main__"].__spec__.name
    command = shlex.join(["python", "-m", module, *sys.argv[1:]])
    return {"date": date.today().isoformat(), "machine": machine_description(), "command": command, "note": None}


def argument_parser(doc: str, quick_help: str | None = None) -> argparse.ArgumentParser:
    """A benchmark's command line: its docstring's first line, ``--docs``, and ``--quick`` where it has a quick mode
    (``quick_help`` says what it does)."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS, help="output folder (default: the repository's docs/)")
    if quick_help is not None:
        parser.add_argument("--quick", action="store_true", help=quick_help)
    return parser
