"""Self-calibration of the focal length (and radial distortion): recovered lens and depth against the calibrated run.

Generated bursts (28 frames, 640x480). For each: the pipeline with the true K
(no calibration), then with the focal length hidden and started 20 % too short
and 20 % too long, self-calibrated (PipelineConfig(calibrate="focal")). Depth:
the propagated depth (``--method propagation``), bad pixels as in the paper.

Radial distortion: the same bursts' frames resampled as lenses with
distortion (k1, k2) would take them (geometry.distortion.distort_frames), then
run with the true K and no distortion model, with calibrate="focal" and with
calibrate="focal+distortion" (from both starts). The ground truth is the
pinhole view's depth, which the undistorted reference shows.

    python benchmarks/bench_calibration.py    # writes docs/calibration.md and docs/calibration_results.json
"""

import argparse
import dataclasses
import json
from datetime import date
from pathlib import Path

from timing import machine_description

from burstdepth.evaluation import depth_errors
from burstdepth.geometry.distortion import distort_frames
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth
from burstdepth.synth import generate_burst

DOCS = Path(__file__).resolve().parent.parent / "docs"
BURSTS = [(0, 0.02, True), (1, 0.02, True), (2, 0.02, True), (6, 0.02, False), (7, 0.02, False)]
STARTS = (0.8, 1.2)
TARGETS = {"focal_pct": 2.0, "bad_points": 1.0}
LENSES = ((0.0, 0.0), (0.1, 0.0), (-0.1, 0.02))  # (k1, k2): none, pincushion, barrel
LENS_BURSTS = BURSTS[2:]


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


def measure_lenses(seed: int, sigma: float, bracketed: bool) -> list[dict]:
    """One row per lens: bad pixels with the true K, then calibrated "focal" and "focal+distortion" per start."""
    synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
    pinhole = synthetic.to_burst()
    rows = []
    for lens in LENSES:
        burst = dataclasses.replace(pinhole, images=distort_frames(pinhole.images, pinhole.K, lens))
        true_K = estimate_depth(burst, method="propagation")
        row = {"seed": seed, "sigma": sigma, "bracketed": bracketed, "k1": lens[0], "k2": lens[1],
               "true_K_bad": depth_errors(depth_from_inverse_depth(true_K.inverse_depth), synthetic.depth).bad_pixel_rate}
        for calibrate in ("focal", "focal+distortion"):
            for start in STARTS:
                K = burst.K.copy()
                K[:2, :2] *= start
                result = estimate_depth(dataclasses.replace(burst, K=K), PipelineConfig(calibrate=calibrate),
                                        method="propagation")
                row[f"{calibrate}_{start}"] = {
                    "focal_error_pct": 100.0 * (result.motion.K[0, 0] / burst.K[0, 0] - 1.0),
                    "k1": result.motion.distortion[0], "k2": result.motion.distortion[1],
                    "bad": depth_errors(depth_from_inverse_depth(result.inverse_depth), synthetic.depth).bad_pixel_rate,
                    "seconds": result.timings_s["calibrate"] + result.timings_s["bundle_adjust"],
                }
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def _lens_lines(rows: list[dict]) -> list[str]:
    lines = [
        "## Radial distortion",
        "",
        "The bursts' frames as lenses with distortion (k1, k2) take them (model of geometry.distortion). *True K*: "
        "no calibration, no distortion model. *focal* and *focal+distortion*: `--calibrate` from each start; cells "
        "give the focal error %, the recovered (k1, k2) and the bad pixels %.",
        "",
        "The lens found is a pair that undistorts the frames much as the true lens would, not the true parameters: "
        "small motion barely tells a longer focal length from more barrel distortion, so compare the focal errors "
        "and (k1, k2) with the truth, and the bad pixels with the true-K run.",
        "",
        "| burst | seed | lens (k1, k2) | true K bad % | " + " | ".join(
            f"{c} start {s}" for c in ("focal", "focal+distortion") for s in STARTS) + " |",
        "|---|---|---|---|" + "---|" * (2 * len(STARTS)),
    ]
    for r in rows:
        kind = f"{'bracketed' if r['bracketed'] else 'constant'} σ={r['sigma']}"
        cells = []
        for calibrate in ("focal", "focal+distortion"):
            for start in STARTS:
                cell = r[f"{calibrate}_{start}"]
                lens = f" ({cell['k1']:+.3f}, {cell['k2']:+.3f})" if calibrate != "focal" else ""
                cells.append(f"{cell['focal_error_pct']:+.1f}{lens} / {100 * cell['bad']:.1f}")
        lines.append(f"| {kind} | {r['seed']} | ({r['k1']:+.2f}, {r['k2']:+.2f}) | {100 * r['true_K_bad']:.1f} | "
                     + " | ".join(cells) + " |")
    distorted = [r for r in rows if r["k1"] or r["k2"]]
    undistorted = [r for r in rows if not (r["k1"] or r["k2"])]

    def mean_bad(subset, calibrate):
        return 100 * sum(r[f"{calibrate}_{s}"]["bad"] for r in subset for s in STARTS) / (len(subset) * len(STARTS))

    lines += ["", f"Mean bad pixels over the distorted bursts and both starts: focal {mean_bad(distorted, 'focal'):.1f} %, "
              f"focal+distortion {mean_bad(distorted, 'focal+distortion'):.1f} %; over the undistorted bursts: focal "
              f"{mean_bad(undistorted, 'focal'):.1f} %, focal+distortion {mean_bad(undistorted, 'focal+distortion'):.1f} %.",
              "Mean calibration + bundle adjustment seconds: focal "
              f"{sum(r[f'focal_{s}']['seconds'] for r in rows for s in STARTS) / (len(rows) * len(STARTS)):.1f}, "
              "focal+distortion "
              f"{sum(r[f'focal+distortion_{s}']['seconds'] for r in rows for s in STARTS) / (len(rows) * len(STARTS)):.1f}.",
              ""]
    return lines


def write_report(rows: list[dict], docs: Path, command: str, lens_rows: list[dict]) -> None:
    lines = [
        "# Self-calibration of the focal length and radial distortion",
        "",
        f"{date.today().isoformat()}, {machine_description()}. Reproduce with `{command}`.",
        "",
        "Generated bursts of 28 frames at 640x480. *Calibrated*: the true K; *start x*: the focal length hidden and "
        "started at x times the true one, then self-calibrated from the tracks (burstdepth.motion.calibrate). Bad "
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
    (docs / "calibration.md").write_text("\n".join(lines + _lens_lines(lens_rows)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--quick", action="store_true", help="one burst (a smoke run)")
    args = parser.parse_args()
    rows = []
    for seed, sigma, bracketed in BURSTS[:1] if args.quick else BURSTS:
        rows.append(measure(seed, sigma, bracketed))
        print(json.dumps(rows[-1]), flush=True)
    lens_rows = [row for seed, sigma, bracketed in (LENS_BURSTS[:1] if args.quick else LENS_BURSTS)
                 for row in measure_lenses(seed, sigma, bracketed)]
    args.docs.mkdir(parents=True, exist_ok=True)
    (args.docs / "calibration_results.json").write_text(json.dumps({"focal": rows, "lens": lens_rows}, indent=2))
    write_report(rows, args.docs, "python benchmarks/bench_calibration.py" + (" --quick" if args.quick else ""),
                 lens_rows)


if __name__ == "__main__":
    main()
