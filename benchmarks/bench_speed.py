"""Speed: the whole run and the depth alone, timed side by side with Hugin's align_image_stack and enfuse.

Bursts: generated 28-frame 640x480 bursts (bracketed and constant exposure, polygon textures, and one bracketed
burst textured with real photographs through a lens blur), the 12-megapixel 28-frame bracket of
bench_resolution and a generated 8-frame 8-megapixel bracket. For each burst and repeat, one after the other
on the same cores: ``burstdepth run`` (the default method, photometric), ``run --depth-only``, the same two with
``--method dmvs`` (the network's refinement), then Hugin's ``align_image_stack -m -a`` on the frames and ``enfuse`` on what it
aligned (what a Hugin user runs for an aligned, fused photograph; ``align_image_stack`` alone is the peer of
``--depth-only``). Each run is a fresh process, timed from start to exit. Our peak memory is the process's
high-water mark; our stages are timings.json's. Where py-spy is installed, one default run of the first burst
is sampled and its top functions listed.

    python -m benchmarks.bench_speed           # writes docs/speed.md and docs/speed_results.json
    python -m benchmarks.bench_speed --quick   # the first burst only, once
"""

import collections
import math
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from burstdepth.png import write_png

from . import report
from .bench_resolution import SEED as RESOLUTION_SEED
from .bench_resolution import SIGMA as RESOLUTION_SIGMA
from .bench_resolution import SIZES as RESOLUTION_SIZES
from .common import (
    OUT,
    GeneratedBurst,
    argument_parser,
    cached_burst,
    median_run,
    median_time,
    run_cli,
    run_command_line,
    run_info,
)
from .photo_textures import PhotoBurst

RESOLUTION_BURST = GeneratedBurst(RESOLUTION_SEED, RESOLUTION_SIGMA, bracketed=True)  # bench_resolution's
# (label, source, frames, width, height, repeated): the large bursts run once (minutes each)
BURSTS = (
    ("640x480 bracketed", RESOLUTION_BURST, 28, 640, 480, True),
    ("640x480 constant", GeneratedBurst(6, 0.02, bracketed=False), 28, 640, 480, True),
    ("640x480 photo-textured bracketed", PhotoBurst(100, 0.02, True, "objects", photo=True), 28, 640, 480, True),
    ("12 MP bracketed", RESOLUTION_BURST, 28, 4000, 3000, False),
    ("8 MP bracketed, 8 frames", RESOLUTION_BURST, 8, 3264, 2448, False),
)
VARIANTS = {  # our runs: label -> options
    "run": [],
    "run --depth-only": ["--depth-only"],
    "dmvs run": ["--method", "dmvs"],
    "dmvs --depth-only": ["--method", "dmvs", "--depth-only"],
}
TARGETS = {"run_ratio": 0.25, "depth_only_ratio": 0.15, "run_12mp_s": 30.0, "memory_12mp_gb": 6.0,
           "run_8mp_s": 15.0}
PROFILE_RATE_HZ = 100
PROFILE_TOP = 15


def burst_folder(source, n_frames: int, width: int, height: int, cache: Path) -> Path:
    """Where a burst is cached: bench_resolution's folder for a burst it renders too (its default cache), else
    under ``cache``."""
    if source == RESOLUTION_BURST and n_frames == 28 and (width, height) in RESOLUTION_SIZES:
        return OUT / "bench_resolution" / f"{width}x{height}"
    return cache / f"{source.name} {n_frames}x{width}x{height}".replace(" ", "_").replace("σ=", "sigma")


def hugin_tools() -> dict:
    """Paths and Debian package versions of align_image_stack and enfuse; installs hugin-tools and enfuse with apt
    where they are missing and this process may (root). Raises SystemExit when they cannot be had."""
    if not (shutil.which("align_image_stack") and shutil.which("enfuse")) and shutil.which("apt-get") \
            and os.geteuid() == 0:
        print("installing hugin-tools and enfuse (apt-get) ...", flush=True)
        subprocess.run(["apt-get", "install", "-y", "-q", "hugin-tools", "enfuse"], capture_output=True)
    tools = {name: shutil.which(name) for name in ("align_image_stack", "enfuse")}
    if None in tools.values():
        raise SystemExit("bench_speed needs Hugin's align_image_stack and enfuse (Debian: apt install hugin-tools "
                         "enfuse)")
    versions = {}
    for package in ("hugin-tools", "enfuse"):
        query = subprocess.run(["dpkg-query", "-W", "-f=${Version}", package], capture_output=True, text=True) \
            if shutil.which("dpkg-query") else None
        versions[package] = query.stdout.strip() if query is not None and query.returncode == 0 else "unknown"
    return {"paths": tools, "versions": versions}


def _timed(command: list[str]) -> float:
    """Wall seconds of a command that must succeed (its output discarded)."""
    start = time.perf_counter()
    subprocess.run(command, capture_output=True, check=True)
    return time.perf_counter() - start


def time_hugin(frames: Path, work: Path) -> dict:
    """Seconds of ``align_image_stack -m -a`` on the frames and of ``enfuse`` on its aligned TIFFs."""
    prefix = work / "aligned_"
    align_s = _timed(["align_image_stack", "-m", "-a", str(prefix), *map(str, sorted(frames.glob("*.png")))])
    enfuse_s = _timed(["enfuse", "-o", str(work / "fused.tif"), *map(str, sorted(work.glob("aligned_*.tif")))])
    return {"align_image_stack_s": align_s, "enfuse_s": enfuse_s}


def measure(folder: Path, repeats: int, baseline: Path | None) -> dict:
    """Every variant's runs (each followed by the ``baseline`` package's, if given) and Hugin's on the burst in
    ``folder``, in turn, ``repeats`` times; the median run of each (wall seconds, peak GiB, stage seconds) and every
    run's wall seconds."""
    runs, baseline_runs = collections.defaultdict(list), collections.defaultdict(list)
    hugin = collections.defaultdict(list)
    options = ["--intrinsics", str(folder / "intrinsics.json")]
    sources = [(None, runs)] + ([(baseline, baseline_runs)] if baseline is not None else [])
    for _ in range(repeats):
        for label, variant in VARIANTS.items():
            for source, measured in sources:
                with tempfile.TemporaryDirectory() as out:
                    measured[label].append(run_cli(folder / "frames", Path(out) / "run", [*options, *variant], source))
        with tempfile.TemporaryDirectory() as work:
            for name, seconds in time_hugin(folder / "frames", Path(work)).items():
                hugin[name].append(seconds)
    return {"ours": {label: median_run(measured) for label, measured in runs.items()},
            "baseline": {label: median_run(measured) for label, measured in baseline_runs.items()} if baseline else None,
            "hugin": {name: float(np.median(seconds)) for name, seconds in hugin.items()},
            "hugin_runs_s": dict(hugin)}


def ratios(row: dict) -> dict:
    """Our wall time over Hugin's: the run over align_image_stack + enfuse, --depth-only over align_image_stack."""
    hugin = row["hugin"]
    both = hugin["align_image_stack_s"] + hugin["enfuse_s"]
    ours = row["ours"]
    return {
        "run": ours["run"]["wall_s"] / both,
        "run --depth-only": ours["run --depth-only"]["wall_s"] / hugin["align_image_stack_s"],
        "dmvs run": ours["dmvs run"]["wall_s"] / both,
        "dmvs --depth-only": ours["dmvs --depth-only"]["wall_s"] / hugin["align_image_stack_s"],
    }


def profile(folder: Path) -> dict | None:
    """CPU seconds per burstdepth function (the innermost one on each sampled stack, every thread) of one default
    run of the burst in ``folder``, sampled by py-spy; None without py-spy."""
    if shutil.which("py-spy") is None:
        return None
    with tempfile.TemporaryDirectory() as out:
        samples = Path(out) / "samples.txt"
        run = run_command_line(folder / "frames", Path(out) / "run", ["--intrinsics", str(folder / "intrinsics.json")])
        subprocess.run(["py-spy", "record", "-r", str(PROFILE_RATE_HZ), "-f", "raw", "--threads", "-o", str(samples),
                        "--", *run], capture_output=True, check=True)
        seconds = collections.Counter()
        for line in samples.read_text().splitlines():
            stack, count = line.rsplit(" ", 1)
            ours = [frame for frame in stack.split(";") if "burstdepth/" in frame]
            # "function (burstdepth/module.py:line)": one entry per function, whatever its line
            name = ours[-1].rsplit(":", 1)[0] + ")" if ours else "outside burstdepth's functions (start-up, imports)"
            seconds[name] += int(count) / PROFILE_RATE_HZ
    total = sum(seconds.values())
    return {"total_cpu_s": total, "rate_hz": PROFILE_RATE_HZ,
            "top": [{"function": name, "cpu_s": cpu_s} for name, cpu_s in seconds.most_common(PROFILE_TOP)]}


def network_work(width: int, height: int) -> dict:
    """The shipped network's multiply-adds per pass over a (width x height) pair (its convolutions' outputs times
    their kernels' inputs), how many frames the refinement passes by default, and the GFLOP/s of a large float32
    matrix product here (torch's threads)."""
    import torch  # here: the rest of the benchmark runs the command in other processes

    from burstdepth.depth.refine import RefineConfig
    from burstdepth.nets import load_default

    multiply_adds = [0]

    def count(layer, inputs, output) -> None:
        multiply_adds[0] += output.numel() * layer.in_channels // layer.groups * math.prod(layer.kernel_size)

    network = load_default().net
    hooks = [layer.register_forward_hook(count) for layer in network.modules()
             if isinstance(layer, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    with torch.no_grad():
        network(torch.zeros(1, 8, height, width))
    for hook in hooks:
        hook.remove()
    side = 2048  # a float32 matrix product of this size: what this CPU's cores do at best, GFLOP/s
    matrix = torch.rand(side, side)
    product_s = median_time(lambda: matrix @ matrix, 3)[1]
    return {"gmac_per_pass": multiply_adds[0] / 1e9, "size": f"{width}x{height}",
            "frames_refined": RefineConfig().max_frames, "matrix_product_gflops": 2 * side**3 / product_s / 1e9}


def png_work(folder: Path) -> dict:
    """Seconds (median of 3, one core) to read one of the burst's PNG frames and to write it as an aligned frame is
    written (RGBA, png.write_png, as outputs.submit_aligned_frames): what reading the frames and writing aligned/
    cost per frame, whatever else the run does."""
    path = sorted((folder / "frames").glob("*.png"))[0]
    read_s = median_time(lambda: cv2.imread(str(path), cv2.IMREAD_UNCHANGED), 3)[1]
    rgba = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGBA)
    with tempfile.TemporaryDirectory() as out:
        write_s = median_time(lambda: write_png(Path(out) / "aligned.png", rgba), 3)[1]
    height, width = rgba.shape[:2]
    return {"size": f"{width}x{height}", "read_s": read_s, "write_s": write_s}


def baseline_commit(source: Path) -> str:
    """The commit of the git checkout holding ``source`` (short hash and subject), or the folder's path."""
    described = subprocess.run(["git", "-C", str(source), "log", "-1", "--format=%h (%ad)", "--date=short"],
                               capture_output=True, text=True)
    return described.stdout.strip() if described.returncode == 0 else str(source)


def main() -> None:
    parser = argument_parser(__doc__, "the first burst only, once")
    parser.add_argument("--cache", type=Path, default=OUT / "bench_speed",
                        help="generated bursts are kept here (the 12 MP one is bench_resolution's: about 20 min to "
                             "render)")
    parser.add_argument("--repeats", type=int, default=3, help="runs of the 640x480 bursts (default 3)")
    parser.add_argument("--baseline", type=Path,
                        help="a folder holding an older burstdepth package (e.g. the src/ of a `git worktree` of an "
                             "earlier commit), whose runs are timed after ours in every repeat")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    if args.baseline is not None and not (args.baseline / "burstdepth" / "__init__.py").is_file():
        parser.error(f"--baseline {args.baseline}: no burstdepth package there")
    tools = hugin_tools()
    bursts = BURSTS[:1] if args.quick else BURSTS
    rows = []
    for label, source, n_frames, width, height, repeated in bursts:
        folder = cached_burst(source, burst_folder(source, n_frames, width, height, args.cache), n_frames, width,
                              height)
        repeats = 1 if args.quick or not repeated else args.repeats
        row = {"burst": label, "source": source.name, "frames": n_frames, "size": f"{width}x{height}",
               "repeats": repeats, **measure(folder, repeats, args.baseline)}
        row["ratios"] = ratios(row)
        rows.append(row)
        print(label, {name: round(value, 3) for name, value in row["ratios"].items()}, flush=True)
    results = {
        "run": run_info(__name__),
        "settings": {"variants": VARIANTS, "cpu_count": os.cpu_count(),
                     "baseline": None if args.baseline is None else baseline_commit(args.baseline)},
        "hugin": tools,
        "targets": TARGETS,
        "rows": rows,
        "stage_names": list(dict.fromkeys(name for row in rows for run in row["ours"].values()
                                          for name in run["stages_s"])),
        "network": network_work(640, 480),
        "png": None if args.quick else png_work(burst_folder(*BURSTS[3][1:5], args.cache)),
        "profile": profile(burst_folder(*bursts[0][1:5], args.cache)),
    }
    report.write("speed", results, args.docs)


if __name__ == "__main__":
    main()
