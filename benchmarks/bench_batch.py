"""Many bursts: `burstdepth batch` on a Dask LocalCluster of 1 and 2 workers against a shell loop of `burstdepth run`.

Eight generated bursts (the bursts of docs/depth.md: 28 frames, 640x480, as `burstdepth synth` writes them,
frames/ and intrinsics.json) in one folder. Timed, one after the other on the same machine:

- *shell loop*: ``burstdepth run`` once per burst, one after the other (each run uses every core);
- *batch, 1 worker* and *batch, 2 workers*: ``burstdepth batch ROOT --out OUT --workers N`` (one thread per
  worker).

Wall seconds of each whole command (Python start-up, the cluster's start and the summary included), and
per burst the seconds ``batch`` measured in its worker (summary.json).

    python -m benchmarks.bench_batch           # docs/batch.md and docs/batch_results.json
    python -m benchmarks.bench_batch --quick   # 2 bursts of 160x120
"""

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import report
from .common import DEPTH_BURSTS, OUT, argument_parser, run_info


def burst_folder(cache: Path, quick: bool) -> Path:
    """The folder of the generated bursts (one sub-folder each), generated once."""
    root = cache / ("quick" if quick else "vga")
    for generated in DEPTH_BURSTS[:2] if quick else DEPTH_BURSTS:
        folder = root / generated.name.replace(" ", "_").replace("σ=", "sigma")
        if not (folder / "intrinsics.json").is_file():
            size = {"width": 160, "height": 120, "n_frames": 8} if quick else {}
            generated.generate(**size).save(folder)
    return root


def timed_command(arguments: list[str]) -> float:
    """Wall seconds of ``python -m burstdepth ARGUMENTS`` (it must succeed)."""
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "burstdepth", *arguments], check=True, capture_output=True, text=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argument_parser(__doc__, "2 small bursts (a smoke run)")
    parser.add_argument("--cache", type=Path, default=OUT / "bench_batch", help="where the bursts are kept")
    args = parser.parse_args()
    root = burst_folder(args.cache, args.quick)
    names = sorted(path.name for path in root.iterdir() if path.is_dir())
    modes = []
    with tempfile.TemporaryDirectory() as scratch:
        outputs = Path(scratch)
        start = time.perf_counter()
        for name in names:
            timed_command(["run", str(root / name / "frames"), "--intrinsics", str(root / name / "intrinsics.json"),
                           "--out", str(outputs / "loop" / name), "--quiet"])
        modes.append({"mode": "shell loop of burstdepth run", "workers": None, "wall_s": time.perf_counter() - start})
        for workers in (1, 2):
            out = outputs / f"batch{workers}"
            wall = timed_command(["batch", str(root), "--out", str(out), "--workers", str(workers), "--quiet"])
            summary = json.loads((out / "summary.json").read_text())
            if summary["done"] != len(names):
                raise SystemExit(f"batch with {workers} workers completed {summary['done']} of {len(names)} bursts")
            modes.append({"mode": f"batch, {workers} worker{'s' if workers > 1 else ''}", "workers": workers,
                          "wall_s": wall, "burst_s": {row["name"]: row["seconds"] for row in summary["rows"]}})
            shutil.rmtree(out)
    loop_s = modes[0]["wall_s"]
    for mode in modes:
        mode["speed_up"] = loop_s / mode["wall_s"]
    results = {"run": run_info(__name__), "bursts": names, "quick": args.quick, "modes": modes,
               "frames": "8 frames of 160x120" if args.quick else "28 frames of 640x480"}
    report.write("batch", results, args.docs)


if __name__ == "__main__":
    main()
