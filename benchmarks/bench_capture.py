"""How large a flow error the residual-flow network corrects: its capture range, alone and inside the pipeline.

Two measurements, both against exact flow:

- **Injected offsets** on held-out generated pairs (``validation_set``, the
  seed of bench_net.py, 320² crops, bracketed and constant exposure): the
  initial flow is the true flow plus one constant offset of a given length in a
  random direction per pair; the end-point error (EPE) after one pass of the
  network, and after a 3-level pyramid (the same network on the pair
  downsampled 4x and 2x, each residual upsampled and added, then full
  resolution; not what the pipeline does). An offset of 0 shows what the
  network adds to a perfect flow.
- **Inside the pipeline** on generated bursts (28 frames, 640x480): the
  propagated depth of ``--method propagation`` predicts the flow into each of
  the refinement's frames (those of largest baseline, RefineConfig.max_frames); the bursts are de-rotated
  with the true poses so that the true depth gives the exact flow. The initial
  flow's per-pixel error is binned, and each bin's mean EPE is given before and
  after one pass of the shipped network, and after the pyramid. Then the depth
  itself: the pipeline's own refinement (its cameras, its initial depth) with
  the default prior and with none (``prior_baseline_px=0``: the frames alone).

``--candidate FILE`` adds other weights (e.g. a new training run's) to every
measurement, beside the shipped ones.

Pixels within 16 px of the border are left out (the network's zero padding).

    python benchmarks/bench_capture.py    # writes docs/capture.md and docs/capture_results.json
    python benchmarks/bench_capture.py --candidate out/propagated_train/residual_flow.pt --candidate-label ...
"""

import argparse
import dataclasses
import json
import shlex
import sys
from datetime import date
from pathlib import Path

import cv2
import numpy as np
import torch

from bench_depth import error_row
from bench_net import FINAL_WEIGHTS, PRETRAINED_WEIGHTS, VALIDATION_SEED, WEIGHTS_DIR, shown_path
from timing import machine_description

from burstdepth.geometry.flow_depth import flow_from_inverse_depth
from burstdepth.nets import FINETUNE, PRETRAIN, DataConfig, load_weights, read_weights, validation_set
from burstdepth.pipeline import PipelineConfig, estimate_depth
from burstdepth.depth.derotate import derotate
from burstdepth.depth.refine import (  # _residual_flow: the pipeline's network call
    RefineConfig,
    _residual_flow,
    frame_baselines,
    refine,
    visiting_order,
)
from burstdepth.synth import generate_burst

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
SHIPPED, PRETRAINED = "fine-tuned (shipped)", "pre-trained only"
WEIGHTS = {SHIPPED: WEIGHTS_DIR / FINAL_WEIGHTS, PRETRAINED: WEIGHTS_DIR / PRETRAINED_WEIGHTS}
CROP, PAIRS, QUICK_PAIRS = 320, 16, 4  # px side and number of the held-out pairs per set
OFFSETS_PX = (0.0, 0.25, 0.5, 1.0, 2.0)
PYRAMID_LEVELS = 2  # coarser levels before the full-resolution pass
MARGIN_PX = 16  # border left out of every EPE
BURSTS = ((0, 0.02, True), (3, 0.05, True), (6, 0.02, False))  # (seed, sigma, bracketed), as bench_depth.py
ERROR_BINS_PX = (0.0, 0.1, 0.2, 0.4, 0.8, 1.6, np.inf)
PRIORS_PX = (RefineConfig().prior_baseline_px, 0.0)  # the refinement's default prior, and none


def _halved(image: np.ndarray) -> np.ndarray:
    return cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2), interpolation=cv2.INTER_AREA)


def refined(predictor, reference: np.ndarray, target: np.ndarray, flow: np.ndarray, levels: int) -> np.ndarray:
    """The flow after ``levels`` coarser passes of the network (each 2x finer) and one at full resolution."""
    height, width = flow.shape[:2]
    for level in range(levels, 0, -1):
        ref, tgt = reference, target
        for _ in range(level):
            ref, tgt = _halved(ref), _halved(tgt)
        factor = 2**level
        coarse = cv2.resize(flow, (ref.shape[1], ref.shape[0]), interpolation=cv2.INTER_AREA) / factor
        step = _residual_flow(predictor, ref, tgt, np.ascontiguousarray(coarse, np.float32), rotation_average=False)
        flow = flow + factor * cv2.resize(step, (width, height), interpolation=cv2.INTER_LINEAR)
    return flow + _residual_flow(predictor, reference, target, flow, rotation_average=False)


def _inner(shape: tuple[int, ...]) -> tuple[slice, slice]:
    return slice(MARGIN_PX, shape[0] - MARGIN_PX), slice(MARGIN_PX, shape[1] - MARGIN_PX)


def injected_offsets(predictors: dict, pairs: int) -> dict:
    """EPE (px) after the network against the length of a constant error of the initial flow, per set and weights."""
    _, meta = read_weights(WEIGHTS[PRETRAINED])
    data = dataclasses.replace(DataConfig(**meta["config"]["data"]), crop=CROP)
    results = {}
    for set_name, mode in (("bracketed", FINETUNE), ("constant", PRETRAIN)):
        batch = validation_set(data, VALIDATION_SEED, pairs, mode)
        angles = np.random.default_rng(VALIDATION_SEED).uniform(0.0, 2 * np.pi, pairs)
        inner = _inner(batch.flow.shape[1:])
        for weights, predictor in predictors.items():
            for levels in (0, PYRAMID_LEVELS):
                row = []
                for offset in OFFSETS_PX:
                    errors = []
                    for k in range(pairs):
                        shift = offset * np.array([np.cos(angles[k]), np.sin(angles[k])], np.float32)
                        flow = refined(predictor, batch.reference[k], batch.target[k], batch.flow[k] + shift, levels)
                        error = np.linalg.norm(flow - batch.flow[k], axis=-1)[inner]
                        errors.append(error[batch.visible[k][inner]])
                    row.append(float(np.concatenate(errors).mean()))
                results[f"{set_name} | {weights} | {'one pass' if levels == 0 else f'pyramid {levels + 1} levels'}"] = row
                print(set_name, weights, levels, np.round(row, 3), flush=True)
    return results


def _bins(before: np.ndarray, after: np.ndarray, pyramid: np.ndarray) -> list[dict]:
    """Share of pixels and mean EPE before/after per bin of the error before (arrays of per-pixel EPE, px)."""
    bins = []
    for low, high in zip(ERROR_BINS_PX[:-1], ERROR_BINS_PX[1:]):
        chosen = (before >= low) & (before < high)
        bins.append({"low_px": low, "high_px": None if np.isinf(high) else high,
                     "share_pct": 100.0 * float(chosen.mean()),
                     "before_px": float(before[chosen].mean()) if chosen.any() else None,
                     "after_px": float(after[chosen].mean()) if chosen.any() else None,
                     "pyramid_px": float(pyramid[chosen].mean()) if chosen.any() else None})
    return bins


def pipeline_bins(seed: int, sigma: float, bracketed: bool, predictors: dict) -> dict:
    """One burst: per weights, the flow EPE binned by the initial flow's error, and the refined depth's errors."""
    synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
    burst = synthetic.to_burst()
    config = PipelineConfig()
    propagated = estimate_depth(burst, config, "propagation")
    true_w = 1.0 / synthetic.depth.astype(np.float64)
    known = propagated.inverse_depth > 0
    scale = float(np.median(propagated.inverse_depth[known] / true_w[known]))  # gauge -> metres
    initial_w = (propagated.inverse_depth / scale).astype(np.float32)
    cameras = dataclasses.replace(propagated.motion.reconstruction, cam_from_world_R=synthetic.cam_from_world_R,
                                  cam_from_world_t=synthetic.cam_from_world_t)
    transform = config.refine.transform
    derotated = derotate(burst.as_float(), cameras, transform)
    K = propagated.motion.K
    frames = visiting_order(frame_baselines(derotated, K, initial_w, transform), derotated.reference, config.refine)
    inner = _inner(initial_w.shape)
    before, after, pyramid = [], {name: [] for name in predictors}, {name: [] for name in predictors}
    for frame in frames:
        t = derotated.translations[frame]
        truth = flow_from_inverse_depth(true_w.astype(np.float32), K, t, transform)
        initial = flow_from_inverse_depth(initial_w, K, t, transform)
        reference, image = derotated.images[derotated.reference], derotated.images[frame]
        usable = (derotated.valid[frame] & known)[inner]
        before.append(np.linalg.norm(initial - truth, axis=-1)[inner][usable])
        for name, predictor in predictors.items():
            for errors, levels in ((after[name], 0), (pyramid[name], PYRAMID_LEVELS)):
                flow = refined(predictor, reference, image, initial, levels)
                errors.append(np.linalg.norm(flow - truth, axis=-1)[inner][usable])
    before = np.concatenate(before)

    own = derotate(burst.as_float(), propagated.motion.reconstruction, transform)  # the pipeline's own cameras
    weights = {}
    for name, predictor in predictors.items():
        a, p = np.concatenate(after[name]), np.concatenate(pyramid[name])
        depth = {f"{prior:g}": error_row(refine(own, K, propagated.inverse_depth, predictor,
                                                RefineConfig(prior_baseline_px=prior)).inverse_depth, synthetic.depth)
                 for prior in PRIORS_PX}
        weights[name] = {"after_px": float(a.mean()), "pyramid_px": float(p.mean()), "bins": _bins(before, a, p),
                         "depth": depth}
    return {"name": f"{'bracketed' if bracketed else 'constant'} σ={sigma} seed {seed}", "frames": list(frames),
            "before_px": float(before.mean()), "propagation": error_row(propagated.inverse_depth, synthetic.depth), "weights": weights}


def _fmt(value) -> str:
    return "–" if value is None else f"{value:.3f}"


def _bin_name(bin_: dict) -> str:
    high = "∞" if bin_["high_px"] is None else f"{bin_['high_px']:g}"
    return f"[{bin_['low_px']:g}, {high}) px"


def write_report(results: dict, docs: Path, command: str) -> None:
    lines = [
        "# Capture range of the residual-flow network",
        "",
        f"{results['date']}, {results['machine']}. Reproduce with `` {command} ``.",
        "",
        "## Injected offsets on held-out pairs",
        "",
        f"{results['pairs']} held-out pairs per set ({CROP}² px, `validation_set(..., seed={VALIDATION_SEED})`), "
        "initial flow = true flow + a constant offset of the given length in a random direction per pair. "
        f"Mean EPE (px) over the visible pixels at least {MARGIN_PX} px from the border, after one pass of the "
        f"network and after a {PYRAMID_LEVELS + 1}-level pyramid (the network at 1/4 and 1/2 resolution first).",
        "",
        "| set | weights | scheme | " + " | ".join(f"offset {o:g} px" for o in OFFSETS_PX) + " |",
        "|---|---|---|" + "---|" * len(OFFSETS_PX),
    ]
    for key, row in results["offsets"].items():
        lines.append("| " + " | ".join(key.split(" | ")) + " | " + " | ".join(_fmt(v) for v in row) + " |")
    one_px = OFFSETS_PX.index(1.0)
    for set_name in ("bracketed", "constant"):
        single = results["offsets"][f"{set_name} | {SHIPPED} | one pass"]
        pyramid = results["offsets"][f"{set_name} | {SHIPPED} | pyramid {PYRAMID_LEVELS + 1} levels"]
        lines += ["", f"{set_name.capitalize()}, shipped weights: one pass leaves {single[one_px]:.2f} px of a 1 px "
                  f"offset ({single[0]:.3f} px of none); the pyramid {pyramid[one_px]:.2f} px "
                  f"({pyramid[0]:.3f} px of none)."]
    candidate = results.get("candidate")
    if candidate is not None:
        lines += ["", f"*{candidate['label']}*: `{candidate['path']}` ({candidate['stage']}, {candidate['steps']} "
                  f"steps), {candidate['note']}"]
    lines += [
        "",
        "## Inside the pipeline",
        "",
        "The propagated depth (`--method propagation`) predicts the flow into each of the refinement's "
        f"{RefineConfig().max_frames} frames; "
        "true poses for the de-rotation and the true depth give the exact flow. Pixels binned by the initial "
        "flow's error; per bin its share of the pixels and the mean EPE (px) before → after one pass of the "
        f"network / after the {PYRAMID_LEVELS + 1}-level pyramid.",
        "",
        "| burst | weights | all pixels | " + " | ".join(_bin_name(b) for b in
                                                     next(iter(results["bursts"][0]["weights"].values()))["bins"]) + " |",
        "|---|---|---|" + "---|" * (len(ERROR_BINS_PX) - 1),
    ]
    for burst in results["bursts"]:
        for name, row in burst["weights"].items():
            cells = [f"{b['share_pct']:.1f} %: {_fmt(b['before_px'])} → {_fmt(b['after_px'])} / "
                     f"{_fmt(b['pyramid_px'])}" for b in row["bins"]]
            lines.append(f"| {burst['name']} | {name} | {burst['before_px']:.3f} → {row['after_px']:.3f} / "
                         f"{row['pyramid_px']:.3f} | " + " | ".join(cells) + " |")
    for name in results["bursts"][0]["weights"]:
        worse = sum(burst["weights"][name]["after_px"] > burst["before_px"] for burst in results["bursts"])
        lines += ["", f"{name}: after one pass the mean flow error is larger than the propagated depth's on "
                  f"{worse} of the {len(results['bursts'])} bursts."]
    priors = list(results["bursts"][0]["weights"][SHIPPED]["depth"])
    lines += [
        "",
        "## The depth",
        "",
        "The pipeline's own refinement of each burst (its cameras and initial depth, `RefineConfig()` but for "
        "the prior): bad pixels (%, error above 10 % of the maximum depth after the median scale) and the RMSE "
        "relative to the propagated depth's. *Prior 8 px* is the default, where the initial depth weighs like a "
        "frame of 8 px baseline; *prior 0* leaves the depth to the frames' network flows alone.",
        "",
        "| burst | propagation | " + " | ".join(f"{name}, prior {prior} px" for name in results["bursts"][0]["weights"]
                                                for prior in priors) + " |",
        "|---|---|" + "---|" * (len(priors) * len(results["bursts"][0]["weights"])),
    ]
    for burst in results["bursts"]:
        base = burst["propagation"]
        cells = [f"{100 * row['depth'][prior]['bad_pixel_rate']:.2f} % ({row['depth'][prior]['rmse'] / base['rmse']:.3f})"
                 for row in burst["weights"].values() for prior in priors]
        lines.append(f"| {burst['name']} | {100 * base['bad_pixel_rate']:.2f} % | " + " | ".join(cells) + " |")
    lines.append("")
    (docs / "capture.md").write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_PAIRS} pairs and one burst (a smoke run)")
    parser.add_argument("--candidate", type=Path, help="other weights to measure beside the shipped ones")
    parser.add_argument("--candidate-label", default="candidate", help="their name in the tables")
    parser.add_argument("--candidate-note", default="", help="where they come from, as reported")
    args = parser.parse_args()
    torch.set_num_threads(2)
    predictors = {name: load_weights(path) for name, path in WEIGHTS.items()}
    candidate = None
    if args.candidate is not None:
        predictors[args.candidate_label] = load_weights(args.candidate)
        metadata = read_weights(args.candidate)[1]
        candidate = {"label": args.candidate_label, "path": shown_path(args.candidate), "note": args.candidate_note,
                     "stage": metadata["stage"], "steps": metadata["steps"], "config": metadata["config"]}
    in_pipeline = {name: predictor for name, predictor in predictors.items() if name != PRETRAINED}
    pairs = QUICK_PAIRS if args.quick else PAIRS
    offsets = injected_offsets(predictors, pairs)
    bursts = []
    for seed, sigma, bracketed in BURSTS[:1] if args.quick else BURSTS:
        bursts.append(pipeline_bins(seed, sigma, bracketed, in_pipeline))
        print(json.dumps(bursts[-1]), flush=True)
    results = {"date": date.today().isoformat(), "machine": machine_description(), "pairs": pairs,
               "offsets_px": list(OFFSETS_PX), "offsets": offsets, "bursts": bursts, "candidate": candidate}
    args.docs.mkdir(parents=True, exist_ok=True)
    (args.docs / "capture_results.json").write_text(json.dumps(results, indent=2) + "\n")
    write_report(results, args.docs, "python benchmarks/bench_capture.py" + ("" if len(sys.argv) == 1 else
                                                                            " " + shlex.join(sys.argv[1:])))


if __name__ == "__main__":
    main()
