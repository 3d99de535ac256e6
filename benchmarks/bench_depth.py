"""End-to-end depth: DMVS refinement against propagation, ablations, wall time, real frames.

Generated bursts of 28 frames at 640x480 (bracketed and constant exposure, noise
sigma 0.02 and 0.05), the real Kinect kitchen frames of ../shared/data (with
simulated noise and bracketing, the Kinect depth registered to the colour
camera as the truth: benchmarks/kinect.py), and the real
hand-held clip ../shared/data/flower/Flower.avi (no truth: a picture).

Depth errors follow the paper (burstdepth.evaluation.depth_errors): bad pixels
have |s z - z_true| above 10 % of the maximum true depth, s the median ratio.
The ablations reuse each burst's cameras and propagated depth and change one
thing of the refinement: the paper's capture order, the paper's constant-vector
transform, the weights without any fine-tuning, the weights of the first
training run (exposure fine-tuning only, when out/ still holds them), the
180-degree rotation averaging (benchmarks/experiments), and every frame instead
of the few of largest baseline (RefineConfig.max_frames). The wall time is that
of the ``burstdepth run`` command on 28 VGA frames, as a user sees it.

    python -m benchmarks.bench_depth     # writes docs/depth.md, docs/depth_results.json, docs/depth_*.png
"""

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from burstdepth.depth.derotate import derotate
from burstdepth.depth.refine import RefineConfig, refine
from burstdepth.evaluation import depth_errors
from burstdepth.io import load_burst
from burstdepth.nets import load_weights
from burstdepth.nets.loading import SHIPPED_WEIGHTS
from burstdepth.outputs import depth_from_inverse_depth, inverse_depth_preview
from burstdepth.pipeline import PipelineConfig, estimate_depth
from burstdepth.types import Burst

from . import report
from .common import (
    CONFIDENT,
    DEPTH_BURSTS,
    FIRST_RUN,
    FLOWER,
    KITCHEN,
    PRETRAINED,
    TARGETS,
    argument_parser,
    bfloat16_network,
    error_row,
    run_info,
    shown_path,
)
from .experiments.rotation_average import RotationAveraged
from .kinect import kitchen_burst
from .plotting import picture_row

ABLATIONS = {  # name: what it changes (the refinement's settings, the weights, the network's use)
    "capture order": {"refine": RefineConfig(order="capture")},
    "paper transform": {"refine": RefineConfig(transform="paper")},
    "no fine-tuning": {"weights": PRETRAINED},
    "exposure fine-tuning only": {"weights": FIRST_RUN},
    "rotation averaging": {"rotation_averaged": True},
    "all frames": {"refine": RefineConfig(max_frames=None)},
}


def _confidence_split(inverse_depth, confidence, truth, valid=None) -> dict:
    """Bad-pixel rate among the confident pixels and the share of pixels that are confident."""
    confident = confidence >= CONFIDENT
    if valid is not None:
        confident &= valid
    errors = depth_errors(depth_from_inverse_depth(inverse_depth), truth, confident) if confident.any() else None
    return {"confident_share": float(confident.mean()),
            "confident_bad_pixel_rate": None if errors is None else errors.bad_pixel_rate}


def evaluate(burst: Burst, truth: np.ndarray, predictors: dict, valid: np.ndarray | None = None,
             ablations: bool = True) -> tuple[dict, dict]:
    """Errors of dmvs and propagation (one pipeline run) and of each ablation; the maps for pictures."""
    result = estimate_depth(burst, PipelineConfig(), "dmvs", predictor=predictors[SHIPPED_WEIGHTS])
    row = {
        "dmvs": error_row(result.inverse_depth, truth, valid),
        "propagation": error_row(result.initial.inverse_depth, truth, valid),
        "timings_s": result.timings_s,
        **_confidence_split(result.inverse_depth, result.confidence, truth, valid),
    }
    if ablations:
        for name, change in ABLATIONS.items():
            config = change.get("refine", RefineConfig())
            predictor = predictors.get(change.get("weights", SHIPPED_WEIGHTS))
            if predictor is None:  # weights not on this machine
                continue
            if change.get("rotation_averaged"):
                predictor = RotationAveraged(predictor)
            derotated = derotate(burst, result.motion.reconstruction, config.transform)
            refined = refine(derotated, burst.K, result.initial.inverse_depth, predictor, config)
            row[name] = error_row(refined.inverse_depth, truth, valid)
    maps = {"reference": burst.images[burst.reference], "propagation": result.initial.inverse_depth,
            "dmvs": result.inverse_depth, "confidence": result.confidence}
    return row, maps


def time_cli_run(repeats: int, options: tuple[str, ...] = ()) -> dict:
    """Median wall seconds of ``burstdepth run --depth-only [options]`` on a saved 28-frame VGA burst, and its
    stage times."""
    synthetic = DEPTH_BURSTS[0].generate()
    walls, stages = [], []
    with tempfile.TemporaryDirectory() as folder:
        synthetic.save(folder)
        for repeat in range(repeats):
            out = Path(folder) / f"out{repeat}"
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "burstdepth", "run", str(Path(folder) / "frames"), "--depth-only",
                            "--intrinsics", str(Path(folder) / "intrinsics.json"), "--out", str(out), "--quiet", *options],
                           check=True)
            walls.append(time.perf_counter() - start)
            stages.append(json.loads((out / "timings.json").read_text())["seconds"])
    median = int(np.argsort(walls)[len(walls) // 2])
    return {"wall_s": walls[median], "stages_s": stages[median], "repeats": repeats}


def picture(maps: dict, path: Path, truth: np.ndarray | None = None) -> None:
    """One row: reference, (true inverse depth,) propagation, dmvs, confidence; inverse depths on one colour scale."""
    scale_from = 1.0 / truth[truth > 0] if truth is not None else maps["dmvs"][maps["dmvs"] > 0]
    low, high = np.percentile(scale_from, [2, 98])

    def colour(inverse_depth, scale=1.0):
        w = inverse_depth * scale
        return inverse_depth_preview(np.where(w > 0, np.clip(w, low, high), 0.0), w > 0)

    def aligned(inverse_depth):  # the estimate in the truth's scale (median ratio), for shared colours
        if truth is None:
            return 1.0
        known = (inverse_depth > 0) & (truth > 0)
        return float(np.median(1.0 / truth[known] / inverse_depth[known]))

    tiles = [cv2.cvtColor(np.round(255 * maps["reference"]).astype(np.uint8), cv2.COLOR_RGB2BGR)]
    if truth is not None:
        tiles.append(colour(np.where(truth > 0, 1.0 / np.maximum(truth, 1e-6), 0.0)))
    tiles += [colour(maps["propagation"], aligned(maps["propagation"])), colour(maps["dmvs"], aligned(maps["dmvs"]))]
    tiles.append(cv2.cvtColor(np.round(255 * maps["confidence"]).astype(np.uint8), cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(path), picture_row(tiles))


def summarise(bursts: list[dict]) -> dict:
    """The generated bursts' figures the report states against the targets."""
    bad = [row["dmvs"]["bad_pixel_rate"] for row in bursts]
    ratios = [row["dmvs"]["rmse"] / row["propagation"]["rmse"] for row in bursts]
    return {"bad_median": float(np.median(bad)), "bad_worst": max(bad), "rmse_ratio_min": min(ratios),
            "rmse_ratio_max": max(ratios),
            "ablations_not_run": [name for name in ABLATIONS if not any(name in row for row in bursts)]}


def main() -> None:
    args = argument_parser(__doc__, "two bursts, no ablations, one timed run (a smoke run)")
    args.add_argument("--repeats", type=int, default=3, help="runs of the timed command")
    args = args.parse_args()
    args.docs.mkdir(parents=True, exist_ok=True)
    predictors = {path: load_weights(path) for path in (SHIPPED_WEIGHTS, PRETRAINED, FIRST_RUN) if path.is_file()}
    rows = []
    for spec in DEPTH_BURSTS[:2] if args.quick else DEPTH_BURSTS:
        synthetic = spec.generate()
        row, maps = evaluate(synthetic.to_burst(), synthetic.depth, predictors, ablations=not args.quick)
        row.update(name=spec.name, seed=spec.seed, sigma=spec.sigma, bracketed=spec.bracketed)
        rows.append(row)
        if spec.seed == 0:
            picture(maps, args.docs / "depth_seed0.png", synthetic.depth)
        print(json.dumps(row), flush=True)
    kitchen = None
    if KITCHEN.is_dir():
        burst, truth, valid = kitchen_burst(0.02, bracketed=True)
        kitchen, maps = evaluate(burst, truth, predictors, valid, ablations=not args.quick)
        kitchen["name"] = "kitchen, bracketed σ=0.02"
        picture(maps, args.docs / "depth_kitchen.png", np.where(valid, truth, 0.0))
        print(json.dumps(kitchen), flush=True)
    flower = FLOWER.is_file()
    if flower:
        clip = load_burst([FLOWER], None)
        result = estimate_depth(clip, PipelineConfig(), "dmvs", predictor=predictors[SHIPPED_WEIGHTS])
        picture({"reference": clip.frame(clip.reference), "propagation": result.initial.inverse_depth,
                 "dmvs": result.inverse_depth, "confidence": result.confidence}, args.docs / "depth_flower.png")
    repeats = 1 if args.quick else args.repeats
    cli = {"default": time_cli_run(repeats), "all frames": time_cli_run(repeats, ("--refine-frames", "0"))}
    results = {
        "run": run_info(__name__),
        "settings": {"ablations": list(ABLATIONS), "confident": CONFIDENT, "refine_frames": RefineConfig().max_frames,
                     "bfloat16_network": bfloat16_network(), "first_run": shown_path(FIRST_RUN),
                     "kitchen": shown_path(KITCHEN), "flower": flower},
        "targets": TARGETS["depth"],
        "bursts": rows, "kitchen": kitchen, "cli": cli,
        "summary": summarise(rows),
    }
    report.write("depth", results, args.docs)


if __name__ == "__main__":
    main()
