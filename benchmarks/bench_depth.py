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
180-degree rotation averaging, and every frame instead of the few of largest
baseline (RefineConfig.max_frames). The wall time is that of the
``burstdepth run`` command on 28 VGA frames, as a user sees it.

    python benchmarks/bench_depth.py     # writes docs/depth.md, docs/depth_results.json, docs/depth_*.png
"""

import argparse
import dataclasses
import functools
import json
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import cv2
import numpy as np

import kinect
from timing import bfloat16_network, machine_description

from burstdepth.evaluation import depth_errors
from burstdepth.geometry.camera import intrinsics_matrix
from burstdepth.io import load_burst
from burstdepth.nets import load_weights
from burstdepth.nets.loading import SHIPPED_WEIGHTS
from burstdepth.outputs import depth_from_inverse_depth, inverse_depth_preview
from burstdepth.pipeline import PipelineConfig, estimate_depth
from burstdepth.depth.derotate import derotate
from burstdepth.depth.refine import RefineConfig, refine
from burstdepth.synth import exposure_offsets, generate_burst, simulate_capture
from burstdepth.types import Burst

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
DATA = ROOT.parent / "shared" / "data"
KITCHEN = DATA / "kitchen-7scenes"
FLOWER = DATA / "flower" / "Flower.avi"
PRETRAINED = SHIPPED_WEIGHTS.with_name("residual_flow_pretrained.pt")
# the first training command of docs/training.md: its weights before the small-motion stage
FIRST_RUN = ROOT / "out" / "residual_flow_train_per_image" / "residual_flow.pt"
# (seed, sigma, bracketed): two bursts of each kind
BURSTS = [(0, 0.02, True), (1, 0.02, True), (3, 0.05, True), (4, 0.05, True),
          (6, 0.02, False), (7, 0.02, False), (9, 0.05, False), (10, 0.05, False)]
ABLATIONS = {
    "capture order": {"refine": RefineConfig(order="capture")},
    "paper transform": {"refine": RefineConfig(transform="paper")},
    "no fine-tuning": {"weights": PRETRAINED},
    "exposure fine-tuning only": {"weights": FIRST_RUN},
    "rotation averaging": {"refine": RefineConfig(rotation_average=True)},
    "all frames": {"refine": RefineConfig(max_frames=None)},
}
TARGETS = {"bad_median": 0.025, "bad_worst": 0.04, "bad_kitchen": 0.06, "rmse_ratio": 0.7, "run_s": 10.0}
CONFIDENT = 0.5  # the confidence split reported beside the errors


def error_row(inverse_depth: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> dict:
    """Bad-pixel rate and RMSE of an inverse depth against a z-depth truth (non-positive w: unknown)."""
    errors = depth_errors(depth_from_inverse_depth(inverse_depth), truth, valid)
    return {"bad_pixel_rate": errors.bad_pixel_rate, "rmse": errors.rmse}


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
            derotated = derotate(burst, result.motion.reconstruction, config.transform)
            refined = refine(derotated, burst.K, result.initial.inverse_depth, predictor, config)
            row[name] = error_row(refined.inverse_depth, truth, valid)
    maps = {"reference": burst.images[burst.reference], "propagation": result.initial.inverse_depth,
            "dmvs": result.inverse_depth, "confidence": result.confidence}
    return row, maps


def kinect_depth(colour_file: Path) -> tuple[np.ndarray, np.ndarray]:
    """The Kinect depth (H, W) float32 m beside a 7-Scenes colour frame, as recorded, and its validity (H, W) bool."""
    raw = cv2.imread(str(colour_file).replace(".color.jpg", ".depth.png"), cv2.IMREAD_UNCHANGED)
    valid = (raw > 0) & (raw < 65535)
    return np.where(valid, raw, 0).astype(np.float32) / np.float32(1000.0), valid


@functools.cache
def kitchen_registration() -> kinect.Registration:
    """The depth camera registered to the colour camera (kinect.register) on the first, middle and last frame."""
    files = sorted(KITCHEN.glob("frame-*.color.jpg"))
    frames = []
    for file in (files[0], files[len(files) // 2], files[-1]):
        colour = cv2.cvtColor(cv2.imread(str(file)), cv2.COLOR_BGR2RGB)
        frames.append((*kinect_depth(file), colour))
    return kinect.register(frames)


def kitchen_burst(sigma: float, bracketed: bool, registered: bool = True) -> tuple[Burst, np.ndarray, np.ndarray]:
    """The 14 kitchen frames re-exposed (simulate_capture), the Kinect depth of the reference (m) and its validity.

    registered: the depth warped into the colour camera and the colour camera's fitted focal length
    (kitchen_registration); else the depth map as recorded and 7-Scenes' default intrinsics (585 px, the
    depth camera's), as this benchmark did before 2026-12-17.
    """
    files = sorted(KITCHEN.glob("frame-*.color.jpg"))
    depth, valid = kinect_depth(files[0])
    focal = kinect.DEPTH_FOCAL_PX
    if registered:
        registration = kitchen_registration()
        depth, valid = kinect.depth_in_colour(depth, valid, registration)
        focal = registration.colour_focal_px
    real = load_burst(files, intrinsics_matrix(focal, focal, *kinect.PRINCIPAL_POINT))
    frames = simulate_capture(real.as_float().images, exposure_offsets(real.n_frames, bracketed), sigma, seed=0)
    burst = dataclasses.replace(real, images=frames.astype(np.float32) / np.float32(255.0))
    return burst, depth, valid


def time_cli_run(repeats: int, options: tuple[str, ...] = ()) -> dict:
    """Median wall seconds of ``burstdepth run --depth-only [options]`` on a saved 28-frame VGA burst, and its
    stage times."""
    synthetic = generate_burst(seed=0, n_frames=28, width=640, height=480, sigma=0.02, bracketed=True)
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
    height, width = tiles[0].shape[:2]
    size = (320, int(round(320 * height / width)))
    cv2.imwrite(str(path), np.hstack([cv2.resize(t, size, interpolation=cv2.INTER_AREA) for t in tiles]))


def _pct(value) -> str:
    return "–" if value is None else f"{100 * value:.1f}"


def write_report(rows: list[dict], kitchen: dict | None, cli: dict, flower: bool, docs: Path, command: str) -> None:
    generated = [r for r in rows if "seed" in r]
    bad = [r["dmvs"]["bad_pixel_rate"] for r in generated]
    ratios = [r["dmvs"]["rmse"] / r["propagation"]["rmse"] for r in generated]
    lines = [
        "# Depth: DMVS refinement against propagation",
        "",
        f"{date.today().isoformat()}, {machine_description()}. Reproduce with `{command}`.",
        "",
        "Bad pixels: |s z - z_true| above 10 % of the maximum true depth after median scale alignment (the paper's "
        f"metric); RMSE in the truth's units. *Confident*: pixels with confidence ≥ {CONFIDENT}, their share and "
        "their bad-pixel rate. Generated bursts: 28 frames, 640x480 (`burstdepth.synth`). Kitchen: the 14 real "
        "7-Scenes frames, re-exposed with simulated bracketing and noise (`burstdepth.synth.simulate_capture`), "
        "against the Kinect depth registered to the colour camera, and with the colour camera's focal length, both "
        "fitted on the images (`benchmarks/kinect.py`, docs/kitchen.md; before 2026-12-17 the depth map as recorded "
        "and 7-Scenes' 585 px, the depth camera's).",
        "",
        f"Targets: bad pixels median ≤ {100 * TARGETS['bad_median']:.1f} %, worst ≤ {100 * TARGETS['bad_worst']:.0f} % "
        f"(generated), ≤ {100 * TARGETS['bad_kitchen']:.0f} % (kitchen); RMSE ≤ {TARGETS['rmse_ratio']} x propagation's "
        f"on every burst; `burstdepth run` on 28 VGA frames ≤ {TARGETS['run_s']:.0f} s.",
        "",
        "| burst | dmvs bad % | dmvs RMSE | propagation bad % | propagation RMSE | RMSE ratio | confident share % / bad % "
        + "".join(f"| {name} bad % " for name in ABLATIONS) + "|",
        "|---|---|---|---|---|---|---|" + "---|" * len(ABLATIONS),
    ]
    notes = ("Ablations, each changing one thing of the dmvs refinement: the paper's capture order, the paper's "
             "constant-vector transform, the pre-trained weights (no fine-tuning), the first training run's weights "
             "(exposure fine-tuning only), the 180-degree rotation averaging, and every frame instead of the "
             f"{RefineConfig().max_frames} of largest baseline.")
    missing = [name for name in ABLATIONS if not any(name in row for row in rows)]
    for row in rows + ([kitchen] if kitchen else []):
        name = row["name"]
        d, p = row["dmvs"], row["propagation"]
        ablation = " | ".join(_pct(row[a]["bad_pixel_rate"]) if a in row else "–" for a in ABLATIONS)
        lines.append(
            f"| {name} | {_pct(d['bad_pixel_rate'])} | {d['rmse']:.3f} | {_pct(p['bad_pixel_rate'])} | {p['rmse']:.3f} "
            f"| {d['rmse'] / p['rmse']:.2f} | {_pct(row['confident_share'])} / {_pct(row['confident_bad_pixel_rate'])} "
            f"| {ablation} |"
        )
    lines += [
        "",
        notes,
        "",
        *([f"–: not run ({', '.join(missing)}: its weights are not in this checkout; they come from the first "
           f"training command of docs/training.md, in {FIRST_RUN.relative_to(ROOT)}).", ""] if missing else []),
        f"Generated bursts: dmvs bad pixels median {_pct(float(np.median(bad)))} %, worst {_pct(max(bad))} % "
        f"(targets {100 * TARGETS['bad_median']:.1f} % / {100 * TARGETS['bad_worst']:.0f} %); "
        f"RMSE ratio to propagation {min(ratios):.2f}–{max(ratios):.2f} (target ≤ {TARGETS['rmse_ratio']}). "
        "`benchmarks/bench_refine_oracle.py` (docs/refine_oracle.md) measures what network the refinement would "
        "need for these targets, and where the frames' colours do not favour the true depth.",
    ]
    if kitchen:
        lines.append(f"Kitchen: dmvs {_pct(kitchen['dmvs']['bad_pixel_rate'])} % bad pixels "
                     f"(target ≤ {100 * TARGETS['bad_kitchen']:.0f} %); `benchmarks/bench_kitchen.py` "
                     "(docs/kitchen.md) looks for where that error comes from.")
    else:
        lines.append(f"Kitchen: skipped ({KITCHEN} not found).")
    default, every = cli["default"], cli["all frames"]
    stages = ", ".join(f"{name} {seconds:.2f} s" for name, seconds in default["stages_s"].items())
    lines += [
        "",
        "## Wall time",
        "",
        f"`burstdepth run --depth-only` on a saved 28-frame 640x480 bracketed burst, median of {default['repeats']}: "
        f"**{default['wall_s']:.1f} s** (target ≤ {TARGETS['run_s']:.0f} s), including Python start-up, reading the "
        f"PNGs and writing every output. Stages: {stages}. With `--refine-frames 0` (every frame, as the paper): "
        f"{every['wall_s']:.1f} s, of which refine {every['stages_s']['refine']:.2f} s."
        + ("" if bfloat16_network() else " This CPU has no AMX, so the network runs in float32, about 9x slower "
           "than the bfloat16 path of the 2-core AMX machine the target is set for (docs/training.md)."),
        "",
        "## Pictures",
        "",
        "![seed 0](depth_seed0.png)",
        "",
        "Bracketed σ = 0.02, seed 0: reference, true inverse depth, propagation, dmvs (both scale-aligned, one "
        "colour scale), confidence (white = 1).",
        "",
    ]
    if kitchen:
        lines += ["![kitchen](depth_kitchen.png)", "",
                  "Kitchen, bracketed σ = 0.02: reference, Kinect inverse depth, propagation, dmvs, confidence.", ""]
    if flower:
        lines += ["![flower](depth_flower.png)", "",
                  "Flower.avi (real hand-held clip, 30 frames, no intrinsics: the default 60° field of view): "
                  "reference, propagation, dmvs, confidence.", ""]
    (docs / "depth.md").write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--repeats", type=int, default=3, help="runs of the timed command")
    parser.add_argument("--quick", action="store_true", help="two bursts, no ablations, one timed run (a smoke run)")
    args = parser.parse_args()
    args.docs.mkdir(parents=True, exist_ok=True)
    predictors = {path: load_weights(path) for path in (SHIPPED_WEIGHTS, PRETRAINED, FIRST_RUN) if path.is_file()}
    rows = []
    for seed, sigma, bracketed in BURSTS[:2] if args.quick else BURSTS:
        synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
        row, maps = evaluate(synthetic.to_burst(), synthetic.depth, predictors, ablations=not args.quick)
        row.update(name=f"{'bracketed' if bracketed else 'constant'} σ={sigma} seed {seed}", seed=seed, sigma=sigma,
                   bracketed=bracketed)
        rows.append(row)
        if seed == 0:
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
    (args.docs / "depth_results.json").write_text(json.dumps({"bursts": rows, "kitchen": kitchen, "cli": cli}, indent=2))
    write_report(rows, kitchen, cli, flower, args.docs, "python benchmarks/bench_depth.py" + (" --quick" if args.quick else ""))


if __name__ == "__main__":
    main()
