"""Large frames: depth at the working size with guided upsampling against depth at the input resolution.

Generated bracketed bursts (28 frames, noise sigma 0.02) at 640x480, 1280x960,
1920x1440 and 4000x3000 (12 megapixels) run through the whole ``burstdepth run``
(depth, alignment, denoising, fusion at the input resolution): with the default
working size (long side 1024) and, up to 1920x1440, with ``--working-size 0``
(depth at the input resolution). Measured: wall seconds of the command, its peak resident memory,
the stage times and the depth's bad-pixel rate against the generator's truth
at the input resolution.

    python -m benchmarks.bench_resolution     # writes docs/resolution.md and docs/resolution_results.json
"""

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from burstdepth.evaluation import depth_errors
from burstdepth.pipeline import PipelineConfig

from . import report
from .common import OUT, GeneratedBurst, argument_parser, run_info

SIZES = ((640, 480), (1280, 960), (1920, 1440), (4000, 3000))
SEED = 5
SIGMA = 0.02  # signal-dependent noise level
MAX_INPUT_RESOLUTION_DEPTH = 1920  # px: the depth stages at a larger input size take minutes (skipped)
PHOTOGRAPHIC = ("align", "merge", "refocus")  # the stages of the photographs; the others make the depth
# runs the command as users run it (burstdepth.__main__: its process options, then the command line from sys.argv)
# in a fresh interpreter and prints its peak resident memory (kB) last: VmHWM, the high-water mark of the
# interpreter's own address space. Not ru_maxrss: Linux carries that over fork and exec from this process, so
# after generating a 12 MP burst here it reported 12.1 GiB for a run that peaks at 5.8 GiB
_RUNNER = ("import sys; from burstdepth.__main__ import main; code = main(); "
           "print(next(line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM:'))); "
           "sys.exit(code)")


def run_cli(frames: Path, intrinsics: Path, out: Path, working_size: int | None) -> dict:
    """Wall seconds, peak resident memory (GiB, 2**30 bytes) and stage seconds of one ``burstdepth run``."""
    command = [sys.executable, "-c", _RUNNER, "run", str(frames), "--intrinsics", str(intrinsics),
               "--out", str(out), "--quiet"]
    if working_size is not None:
        command += ["--working-size", str(working_size)]
    start = time.perf_counter()
    completed = subprocess.run(command, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - start
    peak_kb = int(completed.stdout.strip().splitlines()[-1])
    return {"wall_s": wall, "peak_gb": peak_kb / 1024**2,
            "stages_s": json.loads((out / "timings.json").read_text())["seconds"]}


def cached_burst(width: int, height: int, cache: Path) -> Path:
    """The folder of the generated burst of this size (frames/, intrinsics.json, depth.npy), generated once."""
    folder = cache / f"{width}x{height}"
    if not (folder / "depth.npy").exists():
        start = time.perf_counter()
        synthetic = GeneratedBurst(SEED, SIGMA, bracketed=True).generate(width=width, height=height)
        frames = folder / "frames"
        frames.mkdir(parents=True, exist_ok=True)
        for index, frame in enumerate(synthetic.frames):
            cv2.imwrite(str(frames / f"{index:03d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        K = synthetic.K
        (folder / "intrinsics.json").write_text(json.dumps(
            {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": width, "height": height}))
        np.save(folder / "depth.npy", synthetic.depth)
        print(f"{width}x{height}: generated in {time.perf_counter() - start:.0f} s", flush=True)
    return folder


def summarise(rows: list[dict]) -> dict:
    """Per row, the seconds of the depth stages and of the photographs' (PHOTOGRAPHIC); every stage's name."""
    photographs = [sum(row["stages_s"].get(name, 0.0) for name in PHOTOGRAPHIC) for row in rows]
    depth = [sum(seconds for name, seconds in row["stages_s"].items() if name not in PHOTOGRAPHIC) for row in rows]
    stage_names = list(dict.fromkeys(name for row in rows for name in row["stages_s"]))
    return {"depth_s": depth, "photographs_s": photographs, "stage_names": stage_names}


def main() -> None:
    parser = argument_parser(__doc__, "the 640x480 row only, one run (a smoke run)")
    parser.add_argument("--cache", type=Path, default=OUT / "bench_resolution",
                        help="generated bursts are kept here (the 12-megapixel one takes about 20 min to render)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs per row; the run of median wall time is reported (default 3)")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    sizes, repeats = (SIZES[:1], 1) if args.quick else (SIZES, args.repeats)
    rows = []
    for width, height in sizes:
        folder = cached_burst(width, height, args.cache)
        truth = np.load(folder / "depth.npy")
        with tempfile.TemporaryDirectory() as out_folder:
            for label, working_size in (("working size 1024", None), ("input resolution", 0)):
                if label == "input resolution" and not 1024 < max(width, height) <= MAX_INPUT_RESOLUTION_DEPTH:
                    continue  # the same run as the default, or beyond what the depth stages can do at full size
                out = Path(out_folder) / label.replace(" ", "_")
                runs = [run_cli(folder / "frames", folder / "intrinsics.json", out, working_size)
                        for _ in range(repeats)]
                median_run = sorted(runs, key=lambda run: run["wall_s"])[len(runs) // 2]
                row = {"size": f"{width}x{height}", "depth at": label, **median_run,
                       "walls_s": [run["wall_s"] for run in runs]}
                row["bad_pixel_rate"] = depth_errors(np.load(out / "depth.npy"), truth).bad_pixel_rate
                rows.append(row)
                print(json.dumps(row), flush=True)
    results = {
        "run": run_info(__name__),
        "settings": {"seed": SEED, "sigma": SIGMA, "max_input_resolution_depth_px": MAX_INPUT_RESOLUTION_DEPTH,
                     "working_long_side": PipelineConfig().working_long_side,
                     "repeats": repeats, "photographic": list(PHOTOGRAPHIC)},
        "targets": {},  # a measurement of the working size, no targets of its own
        "rows": rows,
        "summary": summarise(rows),
    }
    report.write("resolution", results, args.docs)


if __name__ == "__main__":
    main()
