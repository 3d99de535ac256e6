"""Large frames: depth at the working size with guided upsampling against depth at the input resolution.

Generated bracketed bursts (28 frames, noise sigma 0.02) at 640x480, 1280x960
and 1920x1440 run through the whole ``burstdepth run`` (depth, alignment,
denoising, fusion at the input resolution) twice: with the default working
size (long side 1024) and with ``--working-size 0`` (depth at the input
resolution). Measured: wall seconds of the command, its peak resident memory,
the stage times and the depth's bad-pixel rate against the generator's truth
at the input resolution.

    python benchmarks/bench_resolution.py     # writes docs/resolution.md and docs/resolution_results.json
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

from burstdepth.evaluation import depth_errors
from burstdepth.synth import generate_burst

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
SIZES = ((640, 480), (1280, 960), (1920, 1440))
SEED = 5
# runs the CLI in a fresh interpreter and prints its peak resident memory (kB) last
_RUNNER = ("import resource, sys; from burstdepth.cli import main; code = main(sys.argv[1:]); "
           "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(code)")


def run_cli(frames: Path, intrinsics: Path, out: Path, working_size: int | None) -> dict:
    """Wall seconds, peak memory (GB) and stage seconds of one ``burstdepth run``."""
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    args = parser.parse_args()
    rows = []
    for width, height in SIZES:
        start = time.perf_counter()
        synthetic = generate_burst(seed=SEED, n_frames=28, width=width, height=height, sigma=0.02, bracketed=True)
        generated_s = time.perf_counter() - start
        with tempfile.TemporaryDirectory() as folder:
            synthetic.save(folder)
            frames, intrinsics = Path(folder) / "frames", Path(folder) / "intrinsics.json"
            for label, working_size in (("working size 1024", None), ("input resolution", 0)):
                if label == "input resolution" and max(width, height) <= 1024:
                    continue  # the same run as the default
                out = Path(folder) / label.replace(" ", "_")
                row = {"size": f"{width}x{height}", "depth at": label, **run_cli(frames, intrinsics, out, working_size)}
                row["bad_pixel_rate"] = depth_errors(np.load(out / "depth.npy"), synthetic.depth).bad_pixel_rate
                rows.append(row)
                print(json.dumps(row), flush=True)
        print(f"{width}x{height}: generated in {generated_s:.0f} s", flush=True)
    (args.docs / "resolution_results.json").write_text(json.dumps(rows, indent=1))
    lines = [
        "# Large frames: working size and guided upsampling",
        "",
        f"{date.today().isoformat()}, {platform.machine()}, {os.cpu_count()} cores. Reproduce with "
        "`python benchmarks/bench_resolution.py`.",
        "",
        f"Generated bracketed bursts (seed {SEED}, 28 frames, σ = 0.02) through the whole `burstdepth run` "
        "(depth, then alignment, denoising and fusion at the input resolution). *Working size 1024*: the default, "
        "depth at a long side of 1024 px and guided upsampling to the input size; *input resolution*: "
        "`--working-size 0`. Wall time of the command (Python start-up and writing every output included), its peak "
        "resident memory, and the bad-pixel rate of depth.npy against the truth at the input resolution.",
        "",
        "| frames | depth at | wall s | peak memory GB | depth stages s | photographs s | bad pixels % |",
        "|---|---|---|---|---|---|---|",
    ]
    photographic = ("align", "merge", "refocus")
    for row in rows:
        stages = row["stages_s"]
        photographs = sum(stages.get(k, 0.0) for k in photographic)
        depth = sum(v for k, v in stages.items() if k not in photographic)
        lines.append(f"| {row['size']} | {row['depth at']} | {row['wall_s']:.1f} | {row['peak_gb']:.2f} | "
                     f"{depth:.1f} | {photographs:.1f} | {100 * row['bad_pixel_rate']:.1f} |")
    lines.append("")
    (args.docs / "resolution.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
