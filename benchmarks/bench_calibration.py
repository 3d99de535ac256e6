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

    python -m benchmarks.bench_calibration    # writes docs/calibration.md and docs/calibration_results.json
"""

import dataclasses
import json

from burstdepth.evaluation import depth_errors
from burstdepth.geometry.distortion import distort_frames
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth

from . import report
from .common import CALIBRATION_BURSTS, TARGETS, GeneratedBurst, argument_parser, run_info

STARTS = (0.8, 1.2)  # the hidden focal length's start, times the true one
LENSES = ((0.0, 0.0), (0.1, 0.0), (-0.1, 0.02))  # (k1, k2): none, pincushion, barrel
LENS_BURSTS = CALIBRATION_BURSTS[2:]
LENS_MODELS = ("focal", "focal+distortion")  # the lens models of the distortion runs


def measure(spec: GeneratedBurst) -> dict:
    """Bad pixels with the true K, then the focal error, bad pixels and calibration seconds per start."""
    synthetic = spec.generate()
    burst = synthetic.to_burst()
    calibrated = estimate_depth(burst, method="propagation")
    row = {"seed": spec.seed, "sigma": spec.sigma, "bracketed": spec.bracketed,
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


def measure_lenses(spec: GeneratedBurst) -> list[dict]:
    """One row per lens: bad pixels with the true K, then calibrated "focal" and "focal+distortion" per start."""
    synthetic = spec.generate()
    pinhole = synthetic.to_burst()
    rows = []
    for lens in LENSES:
        burst = dataclasses.replace(pinhole, images=distort_frames(pinhole.images, pinhole.K, lens))
        true_K = estimate_depth(burst, method="propagation")
        row = {"seed": spec.seed, "sigma": spec.sigma, "bracketed": spec.bracketed, "k1": lens[0], "k2": lens[1],
               "true_K_bad": depth_errors(depth_from_inverse_depth(true_K.inverse_depth), synthetic.depth).bad_pixel_rate}
        for calibrate in LENS_MODELS:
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


def summarise(rows: list[dict], lens_rows: list[dict]) -> dict:
    """The worst focal error (%) and bad-pixel increase (points) over the starts; per lens model, the mean bad
    pixels (%) over the distorted and the undistorted lenses and both starts, and the mean seconds."""
    distorted = [r for r in lens_rows if r["k1"] or r["k2"]]
    undistorted = [r for r in lens_rows if not (r["k1"] or r["k2"])]

    def mean_bad_pct(subset: list[dict], calibrate: str) -> float:
        return 100 * sum(r[f"{calibrate}_{s}"]["bad"] for r in subset for s in STARTS) / (len(subset) * len(STARTS))

    return {
        "worst_focal_error_pct": max(abs(r[f"start_{s}"]["focal_error_pct"]) for r in rows for s in STARTS),
        "worst_bad_increase_points": max(100 * (r[f"start_{s}"]["bad"] - r["calibrated_bad"])
                                         for r in rows for s in STARTS),
        "lens": {calibrate: {
            "distorted_bad_pct": mean_bad_pct(distorted, calibrate),
            "undistorted_bad_pct": mean_bad_pct(undistorted, calibrate),
            "seconds": sum(r[f"{calibrate}_{s}"]["seconds"] for r in lens_rows for s in STARTS)
            / (len(lens_rows) * len(STARTS))} for calibrate in LENS_MODELS},
    }


def main() -> None:
    args = argument_parser(__doc__, "one burst, and one for the lenses (a smoke run)").parse_args()
    rows = []
    for spec in CALIBRATION_BURSTS[:1] if args.quick else CALIBRATION_BURSTS:
        rows.append(measure(spec))
        print(json.dumps(rows[-1]), flush=True)
    lens_rows = [row for spec in (LENS_BURSTS[:1] if args.quick else LENS_BURSTS) for row in measure_lenses(spec)]
    results = {
        "run": run_info(__name__),
        "settings": {"starts": list(STARTS), "lenses": [list(lens) for lens in LENSES],
                     "calibrations": list(LENS_MODELS)},
        "targets": TARGETS["calibration"],
        "focal": rows, "lens": lens_rows,
        "summary": summarise(rows, lens_rows),
    }
    report.write("calibration", results, args.docs)


if __name__ == "__main__":
    main()
