"""Large frames: depth at the working size with guided upsampling against depth at the input resolution.

Generated bracketed bursts (28 frames, noise sigma 0.02) at 640x480, 1280x960,
1920x1440 and 4000x3000 (12 megapixels) run through the whole ``burstdepth run``
(depth, alignment, denoising, fusion at the input resolution): with the default
working size (long side 1024) and, up to 1920x1440, with ``--working-size 0``
(depth at the input resolution). Measured: wall seconds of the command, its peak resident memory,
the stage times and the depth's bad-pixel rate against the generator's truth
at the input resolution.

    python benchmarks/bench_resolution.py     # writes docs/resolution.md and docs/resolution_results.json
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import cv2
import numpy as np

from timing import machine_description

from burstdepth.evaluation import depth_errors
from burstdepth.synth import generate_burst

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
SIZES = ((640, 480), (1280, 960), (1920, 1440), (4000, 3000))
SEED = 5
MAX_INPUT_RESOLUTION_DEPTH = 1920  # px: the depth stages at a larger input size take minutes (skipped)
# runs the CLI in a fresh interpreter and prints its peak resident memory (kB) last: VmHWM, the high-water mark of
# the interpreter's own address space. Not ru_maxrss: Linux carries that over fork and exec from this process, so
# after generating a 12 MP burst here it reported 12.1 GiB for a run that peaks at 5.8 GiB
_RUNNER = ("import sys; from burstdepth.cli import main; code = main(sys.argv[1:]); "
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
        synthetic = generate_burst(seed=SEED, n_frames=28, width=width, height=height, sigma=0.02, bracketed=True)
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--cache", type=Path, default=ROOT / "out" / "bench_resolution",
                        help="generated bursts are kept here (the 12-megapixel one takes about 20 min to render)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs per row; the run of median wall time is reported (default 3)")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    rows = []
    for width, height in SIZES:
        folder = cached_burst(width, height, args.cache)
        truth = np.load(folder / "depth.npy")
        with tempfile.TemporaryDirectory() as out_folder:
            for label, working_size in (("working size 1024", None), ("input resolution", 0)):
                if label == "input resolution" and not 1024 < max(width, height) <= MAX_INPUT_RESOLUTION_DEPTH:
                    continue  # the same run as the default, or beyond what the depth stages can do at full size
                out = Path(out_folder) / label.replace(" ", "_")
                runs = [run_cli(folder / "frames", folder / "intrinsics.json", out, working_size)
                        for _ in range(args.repeats)]
                median_run = sorted(runs, key=lambda run: run["wall_s"])[len(runs) // 2]
                row = {"size": f"{width}x{height}", "depth at": label, **median_run,
                       "walls_s": [run["wall_s"] for run in runs]}
                row["bad_pixel_rate"] = depth_errors(np.load(out / "depth.npy"), truth).bad_pixel_rate
                rows.append(row)
                print(json.dumps(row), flush=True)
    (args.docs / "resolution_results.json").write_text(json.dumps(rows, indent=1))
    write_report(rows, args.docs)


def write_report(rows: list[dict], docs: Path) -> None:
    lines = [
        "# Large frames: working size and guided upsampling",
        "",
        f"{date.today().isoformat()}, {machine_description()}. Reproduce with "
        "`python benchmarks/bench_resolution.py`.",
        "",
        f"Generated bracketed bursts (seed {SEED}, 28 frames, σ = 0.02, 8-bit PNG) through the whole `burstdepth run` "
        "(depth, then alignment, denoising and fusion at the input resolution). *Working size 1024*: the default, "
        "depth at a long side of 1024 px and guided upsampling to the input size; *input resolution*: "
        f"`--working-size 0` (not run above {MAX_INPUT_RESOLUTION_DEPTH} px). Wall time of the command (Python "
        "start-up, reading the frames and writing every output included), its peak resident memory, and the "
        f"bad-pixel rate of depth.npy against the truth at the input resolution. Each row is run "
        f"{len(rows[0]['walls_s'])} times; the run of median wall time is shown (its memory, stage times and depth), "
        "and every run's wall time in the last column.",
        "",
        "| frames | depth at | wall s | peak memory GiB | depth stages s | photographs s | bad pixels % | "
        "runs' wall s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    photographic = ("align", "merge", "refocus")
    for row in rows:
        stages = row["stages_s"]
        photographs = sum(stages.get(k, 0.0) for k in photographic)
        depth = sum(v for k, v in stages.items() if k not in photographic)
        lines.append(f"| {row['size']} | {row['depth at']} | {row['wall_s']:.1f} | {row['peak_gb']:.2f} | "
                     f"{depth:.1f} | {photographs:.1f} | {100 * row['bad_pixel_rate']:.1f} | "
                     + ", ".join(f"{wall:.1f}" for wall in row["walls_s"]) + " |")
    stage_names = list(dict.fromkeys(name for row in rows for name in row["stages_s"]))
    lines += ["", "Seconds per stage (timings.json; the rest of the wall time is start-up, reading and writing):", "",
              "| frames | depth at | " + " | ".join(stage_names) + " |",
              "|---|---|" + "---|" * len(stage_names)]
    for row in rows:
        cells = [f"{row['stages_s'][name]:.1f}" if name in row["stages_s"] else "–" for name in stage_names]
        lines.append(f"| {row['size']} | {row['depth at']} | " + " | ".join(cells) + " |")
    lines += ["", "Above 1024 px the depth stages cost about the same at every input size (they run at the working "
              "size); what grows with the frames is reading them, alignment, the merge (denoising and the exposure "
              "levels), the refocus and writing 28 aligned PNGs. The refocus runs on its own thread beside the "
              "merge's exposure fusion, and the aligned PNGs are written beside the merge: the photographs column "
              "(align + merge + refocus) counts that overlap twice.", ""]
    (docs / "resolution.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
