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
import tempfile
from pathlib import Path

import numpy as np

from burstdepth.evaluation import depth_errors
from burstdepth.pipeline import PipelineConfig

from . import report
from .common import OUT, GeneratedBurst, argument_parser, cached_burst, median_run, run_cli, run_info

SIZES = ((640, 480), (1280, 960), (1920, 1440), (4000, 3000))
SEED = 5
SIGMA = 0.02  # signal-dependent noise level
MAX_INPUT_RESOLUTION_DEPTH = 1920  # px: the depth stages at a larger input size take minutes (skipped)
PHOTOGRAPHIC = ("align", "merge", "refocus")  # the stages of the photographs; the others make the depth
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
        folder = cached_burst(GeneratedBurst(SEED, SIGMA, bracketed=True), args.cache / f"{width}x{height}",
                              width=width, height=height)
        truth = np.load(folder / "depth.npy")
        with tempfile.TemporaryDirectory() as out_folder:
            for label, working_size in (("working size 1024", None), ("input resolution", 0)):
                if label == "input resolution" and not 1024 < max(width, height) <= MAX_INPUT_RESOLUTION_DEPTH:
                    continue  # the same run as the default, or beyond what the depth stages can do at full size
                out = Path(out_folder) / label.replace(" ", "_")
                options = ["--intrinsics", str(folder / "intrinsics.json")]
                if working_size is not None:
                    options += ["--working-size", str(working_size)]
                runs = [run_cli(folder / "frames", out, options) for _ in range(repeats)]
                row = {"size": f"{width}x{height}", "depth at": label, **median_run(runs)}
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
