"""Self-calibration of the focal length: recovered focal length and depth against the calibrated run.

Generated bursts (28 frames, 640x480). For each: the pipeline with the true K
(no calibration), then with the focal length hidden and started 20 % too short
and 20 % too long, self-calibrated (PipelineConfig(calibrate="focal")). Depth:
the propagated depth (``--method propagation``), bad pixels as in the paper.

    python benchmarks/bench_calibration.py    # writes docs/calibration.md and docs/calibration_results.json
"""

import argparse
import dataclasses
import json
import os
import platform
from datetime import date
from pathlib import Path

from burstdepth.evaluation import depth_errors
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth
from burstdepth.synth import generate_burst

DOCS = Path(__file__).resolve().parent.parent / "docs"
BURSTS = [(0, 0.02, True), (1, 0.02, True), (2, 0.02, True), (6, 0.02, False), (7, 0.02, False)]
STARTS = (0.8, 1.2)
TARGETS = {"focal_pct": 2.0, "bad_points": 1.0}


def measure(seed: int, sigma: float, bracketed: bool) -> dict:
    synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
    burst = synthetic.to_burst()
    calibrated = estimate_depth(burst, method="propagation")
    row = {"seed": seed, "sigma": sigma, "bracketed": bracketed,
           "calibrated_bad": depth_errors(depth_from_inverse_depth(calibrated.inverse_depth), synthetic.depth).bad_pixel_rate}
    for start in STARTS:
        K = burst.K.copy()
        K[:2, :2] *= start
        result = estimate_depth(dataclasses.replace(burst, K=K), PipelineConfig(calibrate="focal"), method="propagation")
        row[f"start_{start}"] = {
            "focal_error_pct": 100.0 * (result.motion.K[0, 0] / burst.K[0, 0] - 1.0),
            "bad": depth_errors(depth_from_inverse_depth(result.inverse_depth), synthetic.depth).bad_pixel_rate,
            "calibrate_s": result.timings_s["calibrate"],
        }
    return row


def write_report(rows: list[dict], docs: Path, command: str) -> None:
    lines = [
        "# Self-calibration of the focal length",
        "",
        f"{date.today().isoformat()}, {platform.machine()}, {os.cpu_count()} cores. Reproduce with `{command}`.",
        "",
        "Generated bursts of 28 frames at 640x480. *Calibrated*: the true K; *start x*: the focal length hidden and "
        "started at x times the true one, then self-calibrated from the tracks (burstdepth.stages.calibrate). Bad "
        "pixels of the propagated depth (paper's metric).",
        "",
        f"Targets: focal length within {TARGETS['focal_pct']:.0f} %; bad pixels within {TARGETS['bad_points']:.0f} "
        "point of the calibrated run.",
        "",
        "| burst | seed | calibrated bad % | " + " | ".join(
            f"start {s}: focal error % / bad % / calibration s" for s in STARTS) + " |",
        "|---|---|---|" + "---|" * len(STARTS),
    ]
    for r in rows:
        kind = f"{'bracketed' if r['bracketed'] else 'constant'} σ={r['sigma']}"
        cells = [f"{r[f'start_{s}']['focal_error_pct']:+.2f} / {100 * r[f'start_{s}']['bad']:.1f} / "
                 f"{r[f'start_{s}']['calibrate_s']:.1f}" for s in STARTS]
        lines.append(f"| {kind} | {r['seed']} | {100 * r['calibrated_bad']:.1f} | " + " | ".join(cells) + " |")
    worst_focal = max(abs(r[f"start_{s}"]["focal_error_pct"]) for r in rows for s in STARTS)
    worst_bad = max(100 * (r[f"start_{s}"]["bad"] - r["calibrated_bad"]) for r in rows for s in STARTS)
    lines += ["", f"Worst focal error {worst_focal:.2f} % (target ≤ {TARGETS['focal_pct']:.0f} %); worst bad-pixel "
              f"increase over the calibrated run {worst_bad:+.1f} points (target ≤ {TARGETS['bad_points']:.0f}).", ""]
    (docs / "calibration.md").write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--quick", action="store_true", help="one burst (a smoke run)")
    args = parser.parse_args()
    rows = []
    for seed, sigma, bracketed in BURSTS[:1] if args.quick else BURSTS:
        rows.append(measure(seed, sigma, bracketed))
        print(json.dumps(rows[-1]), flush=True)
    args.docs.mkdir(parents=True, exist_ok=True)
    (args.docs / "calibration_results.json").write_text(json.dumps(rows, indent=2))
    write_report(rows, args.docs, "python benchmarks/bench_calibration.py" + (" --quick" if args.quick else ""))


if __name__ == "__main__":
    main()
