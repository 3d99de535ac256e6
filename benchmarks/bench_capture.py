"""How large a flow error the residual-flow network corrects: its capture range, alone and inside the pipeline.

Two measurements, both against exact flow:

- **Injected offsets** on held-out generated pairs (``validation_set``, the
  seed of bench_net.py, 320² crops, bracketed and constant exposure): the
  initial flow is the true flow plus one constant offset of a given length in a
  random direction per pair; the end-point error (EPE) after one pass of the
  network, and after a 3-level pyramid (the same network on the pair
  downsampled 4x and 2x, each residual upsampled and added, then full
  resolution; not what the pipeline does, nor the area-averaged pyramid of
  benchmarks/experiments/flow_pyramid.py). An offset of 0 shows what the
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

    python -m benchmarks.bench_capture    # writes docs/capture.md and docs/capture_results.json
    python -m benchmarks.bench_capture --candidate out/propagated_train/residual_flow.pt --candidate-label ...
"""

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import torch

from burstdepth.depth.derotate import derotate
from burstdepth.depth.refine import (  # residual_flow: the pipeline's network call
    RefineConfig,
    frame_baselines,
    refine,
    residual_flow,
    visiting_order,
)
from burstdepth.geometry.flow_depth import flow_from_inverse_depth
from burstdepth.nets import FINETUNE, PRETRAIN, DataConfig, load_weights, read_weights, validation_set
from burstdepth.nets.loading import SHIPPED_WEIGHTS
from burstdepth.pipeline import PipelineConfig, estimate_depth

from . import report
from .common import (
    CAPTURE_BURSTS,
    PRETRAINED,
    VALIDATION_SEED,
    GeneratedBurst,
    argument_parser,
    error_row,
    run_info,
    shown_path,
)

SHIPPED_LABEL, PRETRAINED_LABEL = "fine-tuned (shipped)", "pre-trained only"
WEIGHTS = {SHIPPED_LABEL: SHIPPED_WEIGHTS, PRETRAINED_LABEL: PRETRAINED}
CROP, PAIRS, QUICK_PAIRS = 320, 16, 4  # px side and number of the held-out pairs per set
OFFSETS_PX = (0.0, 0.25, 0.5, 1.0, 2.0)
PYRAMID_LEVELS = 2  # coarser levels before the full-resolution pass
MARGIN_PX = 16  # border left out of every EPE
ERROR_BINS_PX = (0.0, 0.1, 0.2, 0.4, 0.8, 1.6, np.inf)
PRIORS_PX = (RefineConfig().prior_baseline_px, 0.0)  # the refinement's default prior, and none


def _halved(image: np.ndarray) -> np.ndarray:
    return cv2.resize(image, (image.shape[1] // 2, image.shape[0] // 2), interpolation=cv2.INTER_AREA)


def refined(predictor, reference: np.ndarray, target: np.ndarray, flow: np.ndarray, levels: int) -> np.ndarray:
    """The (H, W, 2) flow px after ``levels`` coarser passes of the network (each 2x finer) and one at full
    resolution, of the (H, W, 3) float32 images."""
    height, width = flow.shape[:2]
    for level in range(levels, 0, -1):
        ref, tgt = reference, target
        for _ in range(level):
            ref, tgt = _halved(ref), _halved(tgt)
        factor = 2**level
        coarse = cv2.resize(flow, (ref.shape[1], ref.shape[0]), interpolation=cv2.INTER_AREA) / factor
        step = residual_flow(predictor, ref, tgt, np.ascontiguousarray(coarse, np.float32))
        flow = flow + factor * cv2.resize(step, (width, height), interpolation=cv2.INTER_LINEAR)
    return flow + residual_flow(predictor, reference, target, flow)


def _inner(shape: tuple[int, ...]) -> tuple[slice, slice]:
    return slice(MARGIN_PX, shape[0] - MARGIN_PX), slice(MARGIN_PX, shape[1] - MARGIN_PX)


def injected_offsets(predictors: dict, pairs: int) -> dict:
    """EPE (px) after the network against the length of a constant error of the initial flow, per set and weights."""
    _, meta = read_weights(WEIGHTS[PRETRAINED_LABEL])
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


def pipeline_bins(spec: GeneratedBurst, predictors: dict) -> dict:
    """One burst: per weights, the flow EPE binned by the initial flow's error, and the refined depth's errors."""
    synthetic = spec.generate()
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
    return {"name": spec.name, "frames": list(frames), "before_px": float(before.mean()),
            "propagation": error_row(propagated.inverse_depth, synthetic.depth), "weights": weights}


def summarise(offsets: dict, bursts: list[dict]) -> dict:
    """The shipped weights' EPE (px) left of no offset and of a 1 px one, per set and scheme; per weights, on how
    many bursts one pass leaves a larger mean flow error than the propagated depth's."""
    one_px = OFFSETS_PX.index(1.0)
    shipped = {}
    for set_name in ("bracketed", "constant"):
        single = offsets[f"{set_name} | {SHIPPED_LABEL} | one pass"]
        pyramid = offsets[f"{set_name} | {SHIPPED_LABEL} | pyramid {PYRAMID_LEVELS + 1} levels"]
        shipped[set_name] = {"one_pass_0px": single[0], "one_pass_1px": single[one_px], "pyramid_0px": pyramid[0],
                             "pyramid_1px": pyramid[one_px]}
    worse = {name: sum(burst["weights"][name]["after_px"] > burst["before_px"] for burst in bursts)
             for name in bursts[0]["weights"]}
    return {"shipped": shipped, "worse_after_one_pass": worse}


def main() -> None:
    parser = argument_parser(__doc__, f"{QUICK_PAIRS} pairs and one burst (a smoke run)")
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
    in_pipeline = {name: predictor for name, predictor in predictors.items() if name != PRETRAINED_LABEL}
    pairs = QUICK_PAIRS if args.quick else PAIRS
    offsets = injected_offsets(predictors, pairs)
    bursts = []
    for spec in CAPTURE_BURSTS[:1] if args.quick else CAPTURE_BURSTS:
        bursts.append(pipeline_bins(spec, in_pipeline))
        print(json.dumps(bursts[-1]), flush=True)
    results = {
        "run": run_info(__name__),
        "settings": {"crop": CROP, "validation_seed": VALIDATION_SEED, "margin_px": MARGIN_PX,
                     "coarser_levels": PYRAMID_LEVELS, "refine_frames": RefineConfig().max_frames,
                     "prior_baseline_px": RefineConfig().prior_baseline_px},
        "targets": None,  # none set for the capture range: it is measured, not required
        "pairs": pairs, "offsets_px": list(OFFSETS_PX), "offsets": offsets, "bursts": bursts, "candidate": candidate,
        "summary": summarise(offsets, bursts),
    }
    report.write("capture", results, args.docs)


if __name__ == "__main__":
    main()
