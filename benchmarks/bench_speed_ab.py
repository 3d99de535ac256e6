"""Our default whole run against an earlier commit's, interleaved, on bench_speed's large bursts.

bench_speed runs the large bursts once, and one run of them wanders by more than a round of changes. Here each
large burst's default ``burstdepth run`` is timed ``--repeats`` times, each of our runs followed by the
baseline's (the burstdepth package in ``--baseline``, e.g. the src/ of a ``git worktree`` of an earlier
commit); every run is a fresh process, timed from start to exit, with its CPU seconds (user and system, all its
threads): a measure of the work done that the machine's other load moves less than the wall time.

    python -m benchmarks.bench_speed_ab --baseline WORKTREE/src   # docs/speed_ab.md and docs/speed_ab_results.json
"""

import tempfile
from pathlib import Path

import numpy as np

from . import report
from .bench_speed import BURSTS, TARGETS, baseline_commit, burst_folder
from .common import OUT, argument_parser, cached_burst, run_cli, run_info

LARGE_BURSTS = [burst for burst in BURSTS if not burst[5]]  # the ones bench_speed runs once


def summary(runs: list[dict]) -> dict:
    """Every run's wall seconds, peak GiB and user and system CPU seconds, and their medians."""
    walls, peaks = [run["wall_s"] for run in runs], [run["peak_gb"] for run in runs]
    users, systems = [run["user_s"] for run in runs], [run["system_s"] for run in runs]
    cpus = [user + system for user, system in zip(users, systems)]
    return {"walls_s": walls, "peaks_gb": peaks, "users_s": users, "systems_s": systems, "cpus_s": cpus,
            "median_s": float(np.median(walls)), "median_peak_gb": float(np.median(peaks)),
            "median_user_s": float(np.median(users)), "median_system_s": float(np.median(systems)),
            "median_cpu_s": float(np.median(cpus))}


def main() -> None:
    parser = argument_parser(__doc__)
    parser.add_argument("--baseline", type=Path, required=True,
                        help="a folder holding an older burstdepth package, timed after ours in every repeat")
    parser.add_argument("--repeats", type=int, default=4, help="runs of each burst, ours and the baseline's (4)")
    parser.add_argument("--cache", type=Path, default=OUT / "bench_speed", help="bench_speed's cache of bursts")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    if not (args.baseline / "burstdepth" / "__init__.py").is_file():
        parser.error(f"--baseline {args.baseline}: no burstdepth package there")
    rows = []
    for label, source, n_frames, width, height, _ in LARGE_BURSTS:
        folder = cached_burst(source, burst_folder(source, n_frames, width, height, args.cache), n_frames, width,
                              height)
        options = ["--intrinsics", str(folder / "intrinsics.json")]
        ours, before = [], []
        for _ in range(args.repeats):
            for package, runs in ((None, ours), (args.baseline, before)):
                with tempfile.TemporaryDirectory() as out:
                    runs.append(run_cli(folder / "frames", Path(out) / "run", options, package))
        row = {"burst": label, "ours": summary(ours), "baseline": summary(before)}
        rows.append(row)
        print(label, f"ours {row['ours']['median_s']:.1f} s, before {row['baseline']['median_s']:.1f} s", flush=True)
    results = {"run": run_info(__name__), "settings": {"repeats": args.repeats,
                                                       "baseline": baseline_commit(args.baseline)},
               "targets": TARGETS, "rows": rows}
    report.write("speed_ab", results, args.docs)


if __name__ == "__main__":
    main()
