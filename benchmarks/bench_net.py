"""The residual-flow network on held-out generated pairs: accuracy against the initial flow, and speed.

Two held-out validation sets from :func:`burstdepth.nets.data.validation_set`
with a seed that neither training nor its own validation uses: bracketed pairs
(FINETUNE: independent exposure, gamma, jitter and noise per image) and
constant-exposure pairs (PRETRAIN: one shared jitter), at the training crop
size, plus a few larger pairs. On each: the end-point error (EPE) of the
initial flow, after the pre-trained-only weights (the paper's "without
fine-tuning" ablation, Fig. 2e) and after the final weights, in float32, each
as one pass and as a coarse-to-fine pyramid (nets.model.refine_flow_pyramid).
Then the bfloat16 fast path against float32, and the wall time per 640x480
pair (one pass and pyramid).
The figures of the training run come from its log.csv.

Timings are only meaningful on an otherwise idle machine.

    python benchmarks/bench_net.py --log out/residual_flow_train/log.csv
    # writes docs/training.md, docs/training_results.json and docs/training_curves.png
"""

import argparse
import csv
import dataclasses
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable
from datetime import date
from pathlib import Path

import cv2
import numpy as np
import torch

from burstdepth.nets import (
    FINETUNE,
    PRETRAIN,
    DataConfig,
    FlowBatch,
    ResidualFlowNet,
    ResidualFlowPredictor,
    WeightsError,
    input_from_numpy,
    read_weights,
    stack_input,
    validation_set,
)
from burstdepth.nets.data import GAMMA
from burstdepth.nets.model import (
    FLOW_SCALE_PX,
    PYRAMID_COARSEST_PX,
    PYRAMID_MOST_LEVELS,
    bfloat16_is_fast,
    pyramid_levels,
    refine_flow_pyramid,
)
from plotting import dashed_line, nice_ticks
from timing import cpu_name

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"
WEIGHTS_DIR = REPO / "src" / "burstdepth" / "nets" / "weights"
FINAL_WEIGHTS = "residual_flow.pt"
PRETRAINED_WEIGHTS = "residual_flow_pretrained.pt"
DEFAULT_COMMAND = ("burstdepth train --out out/residual_flow_train_per_image --pretrain-steps 16000 "
                   "--finetune-steps 8000 --seed 0")
VALIDATION_SEED = 7000  # distinct from the training seed and from TrainConfig.validation_seed (2018)
PAIRS, QUICK_PAIRS = 256, 32  # pairs per validation set (bracketed, constant) at the training crop
LARGE_CROP = 320  # px, side of the larger pairs (data.py renders square crops only)
LARGE_PAIRS, QUICK_LARGE_PAIRS = 32, 2  # larger pairs per set (8 were too few: 50.7 % reduction on 8, 31.8 % on 32)
CHUNK = 16  # pairs per network call during evaluation
TIMING_SIZE = (480, 640)  # (H, W) px of the timed pair
TIMING_FLOW_PX = (1.5, -0.75)  # (dx, dy) px, the constant initial flow of the timed pair
WARMUP_RUNS = 2  # untimed calls before the timed ones (oneDNN builds its kernels on the first)
TARGET_REDUCTION_PCT = 50.0  # bracketed pairs: EPE after the network at least this much below the initial EPE
TARGET_TIME_S = 0.2  # per 640x480 pair, 2 cores
PYRAMID_NETS = ("pretrained", "final")  # also evaluated as a pyramid (nets.model.refine_flow_pyramid)
MODES = {"bracketed": FINETUNE, "constant": PRETRAIN}  # set name -> generation mode
BF16_PERCENTILE = 99.0


# --------------------------------------------------------------------------------------------- evaluation


def _tensor(array: np.ndarray) -> torch.Tensor:
    """(B, H, W, C) numpy -> (B, C, H, W) contiguous tensor of the same dtype."""
    return torch.from_numpy(array).permute(0, 3, 1, 2).contiguous()


def _inputs(batch: FlowBatch) -> torch.Tensor:
    """(B, 8, H, W) float32 network input of a FlowBatch (reference, warped target, initial flow)."""
    return stack_input(_tensor(batch.reference), _tensor(batch.target), _tensor(batch.initial_flow))


def _residuals(model: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> np.ndarray:
    """(B, H, W, 2) float32 residual flow of ``model`` on input ``x`` (B, 8, H, W), pixels, in chunks."""
    parts = []
    with torch.no_grad():
        for start in range(0, x.shape[0], CHUNK):
            parts.append(model(x[start:start + CHUNK]).float().permute(0, 2, 3, 1).numpy())
    return np.concatenate(parts)


def _pyramid_residuals(model: Callable[[torch.Tensor], torch.Tensor], batch: FlowBatch, levels: int) -> np.ndarray:
    """(B, H, W, 2) float32 refined-minus-initial flow of ``model`` run as a pyramid of ``levels``, px, in chunks."""
    parts = []
    with torch.no_grad():
        for start in range(0, batch.flow.shape[0], CHUNK):
            chunk = slice(start, start + CHUNK)
            initial = _tensor(batch.initial_flow[chunk])
            refined = refine_flow_pyramid(model, _tensor(batch.reference[chunk]), _tensor(batch.target[chunk]),
                                          initial, levels)
            parts.append((refined - initial).permute(0, 2, 3, 1).numpy())
    return np.concatenate(parts)


def _epe(batch: FlowBatch, flow: np.ndarray) -> dict[str, float]:
    """Mean end-point error of ``flow`` (B, H, W, 2) px against the truth: all, visible and hidden pixels.

    Hidden: the pixels that are not visible (occluded in the target, outside it, or at a soft layer edge),
    where the target holds no photometric evidence of the flow.
    """
    error = np.linalg.norm(flow.astype(np.float64) - batch.flow, axis=-1)  # (B, H, W), pixels
    return {"all_px": float(error.mean()), "visible_px": float(error[batch.visible].mean()),
            "hidden_px": float(error[~batch.visible].mean())}


def _reduction_pct(initial: float, after: float) -> float:
    """Relative EPE reduction in percent (positive: the network helps)."""
    return 100.0 * (initial - after) / initial


def evaluate_set(batch: FlowBatch, nets: dict[str, ResidualFlowNet], pyramid: tuple[str, ...],
                 fast: ResidualFlowPredictor | None) -> tuple[dict, np.ndarray | None]:
    """EPEs of the initial flow and of each network (float32) on one set, and the bfloat16 differences.

    Args:
        batch: the held-out pairs.
        nets: float32 networks by name; "final" is the one the fast path is compared with.
        pyramid: the names in ``nets`` also run as a pyramid (refine_flow_pyramid, pyramid_levels of the
            pairs' size); their rows are named "<name>_pyramid".
        fast: the bfloat16 fast path of the final network, or None to skip that comparison.

    Returns:
        A dict of plain values (for the JSON file), and the (B, H, W) float32
        end-point difference of the fast path's refined flow from float32's, pixels (None without ``fast``).
    """
    x = _inputs(batch)
    levels = pyramid_levels(*batch.flow.shape[1:3])
    result = {"pairs": int(batch.flow.shape[0]), "height": int(batch.flow.shape[1]),
              "width": int(batch.flow.shape[2]), "pyramid_levels": levels,
              "hidden_pixel_pct": 100.0 * float((~batch.visible).mean()), "initial": _epe(batch, batch.initial_flow)}
    residuals = {name: _residuals(net, x) for name, net in nets.items()}
    residuals.update({f"{name}_pyramid": _pyramid_residuals(nets[name], batch, levels) for name in pyramid})
    for name, residual in residuals.items():
        epe = _epe(batch, batch.initial_flow + residual)
        result[name] = {**epe, "reduction_pct": {key: _reduction_pct(result["initial"][key], value)
                                                 for key, value in epe.items()}}
    if fast is None:
        return result, None
    fast_residual = _residuals(fast, x)
    result["final_bf16"] = _epe(batch, batch.initial_flow + fast_residual)
    return result, np.linalg.norm(fast_residual - residuals["final"], axis=-1)


def _bf16_summary(differences: list[np.ndarray]) -> dict[str, float]:
    """Mean, 99th percentile and maximum of the per-pixel end-point differences (px)."""
    values = np.concatenate([d.ravel() for d in differences]).astype(np.float64)
    return {"mean_px": float(values.mean()), "p99_px": float(np.percentile(values, BF16_PERCENTILE)),
            "max_px": float(values.max()), "pixels": int(values.size)}


# --------------------------------------------------------------------------------------------- timing


def _median_time(function: Callable[[], object], repeats: int) -> float:
    """Median wall seconds of ``repeats`` calls after WARMUP_RUNS untimed ones."""
    for _ in range(WARMUP_RUNS):
        function()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _timing_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The timed pair: (H, W, 3) float32 random reference, the target shifted by (1, 2) px, (H, W, 2) constant flow."""
    height, width = TIMING_SIZE
    reference = np.random.default_rng(0).random((height, width, 3), dtype=np.float32)
    target = np.roll(reference, (1, 2), axis=(0, 1))
    initial_flow = np.broadcast_to(np.array(TIMING_FLOW_PX, np.float32), (height, width, 2)).copy()
    return reference, target, initial_flow


def time_inference(path: Path, repeats: int) -> dict:
    """Wall time per 640x480 pair: float32 in the default layout, and the fast path (ResidualFlowPredictor).

    Each is timed from the pipeline's numpy arrays (input stacking, i.e. the
    warp, included) and for the network call alone.
    """
    height, width = TIMING_SIZE
    reference, target, initial_flow = _timing_pair()
    x = input_from_numpy(reference, target, initial_flow)
    float32, _ = read_weights(path)  # float32, default (contiguous) layout, eval mode
    fast = ResidualFlowPredictor(read_weights(path)[0])  # its own copy: the predictor converts its network

    def run_float32(inputs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return float32(inputs)

    paths = {"float32": run_float32, "fast_path": fast}
    result = {"height": height, "width": width, "repeats": repeats, "fast_path_bfloat16": fast.bfloat16}
    for name, model in paths.items():
        result[name] = {
            "pair_s": _median_time(lambda: model(input_from_numpy(reference, target, initial_flow)), repeats),
            "network_s": _median_time(lambda: model(x), repeats),
        }
    return result


def time_pyramid(path: Path, repeats: int) -> dict:
    """Wall time of the fast path on one 640x480 pair: one pass against the pyramid (refine_flow_pyramid).

    Both from (1, C, H, W) tensors, the warps included, so the ratio is what the pyramid adds to one pass.
    """
    height, width = TIMING_SIZE
    reference, target, initial_flow = (_tensor(array[None]) for array in _timing_pair())
    fast = ResidualFlowPredictor(read_weights(path)[0])
    levels = pyramid_levels(height, width)
    return {"height": height, "width": width, "repeats": repeats, "levels": levels, "bfloat16": fast.bfloat16,
            "one_pass_s": _median_time(lambda: initial_flow + fast(stack_input(reference, target, initial_flow)),
                                       repeats),
            "pyramid_s": _median_time(lambda: refine_flow_pyramid(fast, reference, target, initial_flow, levels),
                                      repeats)}


# --------------------------------------------------------------------------------------------- training log


def read_log(path: Path) -> list[dict]:
    """Rows of a training log.csv: numbers as floats (NaN where empty), "stage" as str."""
    with Path(path).open(newline="") as file:
        rows = list(csv.DictReader(file))
    return [{key: value if key == "stage" else (float(value) if value != "" else float("nan"))
             for key, value in row.items()} for row in rows]


def log_summary(rows: list[dict]) -> dict:
    """Duration, speed and the last figures of each stage from a training log."""
    last = rows[-1]
    stages = {}
    for stage in (PRETRAIN, FINETUNE):
        own = [row for row in rows if row["stage"] == stage]
        validated = [row for row in own if np.isfinite(row["val_epe"])]
        if not own:
            continue
        stages[stage] = {"last_step": int(own[-1]["step"]), "train_epe_px": own[-1]["train_epe"]}
        if validated:
            v = validated[-1]
            stages[stage].update(validation_step=int(v["step"]), val_epe_px=v["val_epe"],
                                 val_epe_bracketed_px=v["val_epe_bracketed"], val_initial_epe_px=v["val_initial_epe"])
    return {"steps": int(last["step"]), "seconds": last["seconds"], "steps_per_s": last["step"] / last["seconds"],
            "stages": stages}


def plot_curves(rows: list[dict], path: Path) -> None:
    """Train EPE and validation EPEs (constant, bracketed, initial) against the step; stage boundary marked.

    Drawn with OpenCV: 1000x600 px PNG.
    """
    width, height = 1000, 600
    left, right, top, bottom = 90, width - 30, 50, height - 70
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    black, grey = (0, 0, 0), (150, 150, 150)
    image = np.full((height, width, 3), 255, np.uint8)
    steps = np.array([row["step"] for row in rows])
    series = [  # (label, column, BGR colour, markers, dashed)
        ("train EPE (running mean)", "train_epe", (120, 170, 60), False, False),
        ("validation, constant exposure", "val_epe", (180, 90, 20), True, False),
        ("validation, bracketed", "val_epe_bracketed", (20, 100, 230), True, False),
        ("validation, initial flow", "val_initial_epe", (60, 60, 60), False, True),
    ]
    values = np.concatenate([[row[column] for row in rows] for _, column, *_ in series])
    y_high = float(np.nanmax(values)) * 1.08
    x_high = float(steps.max())

    def to_px(step: np.ndarray, value: np.ndarray) -> np.ndarray:
        x = left + step / x_high * (right - left)
        y = bottom - value / y_high * (bottom - top)
        return np.stack([x, y], axis=-1)

    for tick in nice_ticks(0.0, y_high, count=8):
        y = int(round(bottom - tick / y_high * (bottom - top)))
        cv2.line(image, (left, y), (right, y), (235, 235, 235), 1)
        cv2.putText(image, f"{tick:.2f}", (left - 48, y + 5), font, scale, black, 1, cv2.LINE_AA)
    for tick in nice_ticks(0.0, x_high):
        x = int(round(left + tick / x_high * (right - left)))
        cv2.line(image, (x, bottom), (x, bottom + 5), black, 1)
        label = f"{tick:.0f}"
        (w, _), _ = cv2.getTextSize(label, font, scale, 1)
        cv2.putText(image, label, (x - w // 2, bottom + 22), font, scale, black, 1, cv2.LINE_AA)
    cv2.rectangle(image, (left, top), (right, bottom), black, 1)

    finetune = [row["step"] for row in rows if row["stage"] == FINETUNE]
    pretrain = [row["step"] for row in rows if row["stage"] == PRETRAIN]
    if finetune and pretrain:
        x = int(round(left + max(pretrain) / x_high * (right - left)))
        dashed_line(image, (x, top), (x, bottom), grey)
        cv2.putText(image, "pre-training", (x - 110, top + 18), font, scale, grey, 1, cv2.LINE_AA)
        cv2.putText(image, "fine-tuning", (x + 8, top + 18), font, scale, grey, 1, cv2.LINE_AA)

    for label, column, colour, markers, dashed in series:
        value = np.array([row[column] for row in rows])
        keep = np.isfinite(value)
        points = to_px(steps[keep], value[keep])
        if dashed:
            for p, q in zip(points[:-1], points[1:]):
                dashed_line(image, tuple(int(v) for v in p), tuple(int(v) for v in q), colour)
        elif len(points) > 1:
            cv2.polylines(image, [np.round(points * 16).astype(np.int32)], False, colour, 2, cv2.LINE_AA, 4)
        if markers:
            for p in points:
                cv2.circle(image, tuple(int(v) for v in np.round(p)), 4, colour, -1, cv2.LINE_AA)

    legend_x, legend_y = left + 25, bottom - 22 * len(series) + 2  # legend box, bottom left inside the axes
    legend_right = legend_x + 50 + max(cv2.getTextSize(label, font, scale, 1)[0][0] for label, *_ in series)
    corners = (legend_x - 10, legend_y - 18), (legend_right, legend_y + 22 * len(series) - 8)
    cv2.rectangle(image, *corners, (255, 255, 255), -1)
    cv2.rectangle(image, *corners, grey, 1)
    for i, (label, _, colour, markers, dashed) in enumerate(series):
        y = legend_y + 22 * i
        if dashed:
            dashed_line(image, (legend_x, y - 4), (legend_x + 30, y - 4), colour, dash_px=5)
        else:
            cv2.line(image, (legend_x, y - 4), (legend_x + 30, y - 4), colour, 2, cv2.LINE_AA)
        if markers:
            cv2.circle(image, (legend_x + 15, y - 4), 4, colour, -1, cv2.LINE_AA)
        cv2.putText(image, label, (legend_x + 40, y), font, scale, black, 1, cv2.LINE_AA)

    cv2.putText(image, "Residual-flow network: training and validation EPE", (left, top - 18), font, 0.6, black, 1,
                cv2.LINE_AA)
    (w, _), _ = cv2.getTextSize("step", font, scale, 1)
    cv2.putText(image, "step", ((left + right - w) // 2, height - 25), font, scale, black, 1, cv2.LINE_AA)
    y_label = "end-point error (px)"
    (w, h), _ = cv2.getTextSize(y_label, font, scale, 1)
    strip = np.full((h + 8, w + 4, 3), 255, np.uint8)
    cv2.putText(strip, y_label, (2, h + 2), font, scale, black, 1, cv2.LINE_AA)
    strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
    y0 = (top + bottom - strip.shape[0]) // 2
    image[y0:y0 + strip.shape[0], 12:12 + strip.shape[1]] = strip
    cv2.imwrite(str(path), image)


# --------------------------------------------------------------------------------------------- report


def _machine(threads: int) -> dict:
    """Where the benchmark ran."""
    return {"platform": platform.platform(), "cpu": cpu_name(), "cores": os.cpu_count(), "torch_threads": threads,
            "python": platform.python_version(), "torch": torch.__version__,
            "bfloat16_fast": bfloat16_is_fast(torch.device("cpu"))}


def _fmt(value: float, digits: int = 3) -> str:
    return f"{value:.{digits}f}" if np.isfinite(value) else "–"


def _data_name(data: dict) -> str:
    """How the report names a run's training data (a DataConfig as a dict, as the weights' JSON metadata holds it)."""

    def same(config: DataConfig) -> bool:
        return json.loads(json.dumps(dataclasses.asdict(config))) == json.loads(json.dumps(data))

    if same(DataConfig.small_motion()):
        return "small-motion data (`DataConfig.small_motion()`: the flows and initial-flow errors of propagated bursts)"
    if same(DataConfig.propagated()):
        return "propagated-burst data (`DataConfig.propagated()`)"
    if same(DataConfig()):
        return "hand-held data (the `DataConfig` defaults, as the first run)"
    return f"data of its own (`DataConfig(**{data})`)"


def _data_section(data: DataConfig, train: dict) -> list[str]:
    """What the generator of burstdepth.nets.data renders (from its docstrings), with the run's settings."""
    return [
        "## The data",
        "",
        "The paper trains on Flying Chairs; `burstdepth.nets.data` renders pairs from procedural layers instead. "
        f"A textured background and 1-{data.max_layers} textured foreground layers (random polygon or ellipse "
        f"masks, radius {data.layer_radius[0]}-{data.layer_radius[1]} of the crop) each move by their own affine "
        f"motion: the background translates by up to {data.background_motion_px} px, a foreground layer either "
        f"along the background's direction (parallax, probability {data.parallax_probability}) or by its own "
        f"translation (std {data.relative_motion_px} px per axis); the linear part of every motion has std "
        f"{data.affine_sigma}. Each image is rendered exactly: every layer's texture and mask are inverse-warped "
        "(bilinear, float32) by that layer's affine map and composited back to front, so the flow of a reference "
        "pixel is the motion of the front-most layer there. Textures come from a pool of "
        f"{data.n_textures} procedural textures of {data.texture_size}² texels; the validation sets draw their "
        "own pool and pairs from random streams that training never uses.",
        "",
        "The initial flow that the network corrects is the ground truth degraded the way sparse-to-dense "
        "propagation degrades it: patches of a neighbouring layer's flow near discontinuities (probability "
        f"{data.wrong_patch_probability} per foreground layer), a mix of a light and a heavy Gaussian blur "
        f"(std {data.init_blur_px[0]}-{data.init_blur_px[1]} px) that bleeds the flow across layer boundaries, "
        f"a global scale error (std {data.init_scale_sigma}) and bias (std {data.init_bias_px} px per axis), and "
        f"smooth low-frequency noise (amplitude up to {data.init_noise_px} px).",
        "",
        f"Augmentation as in the paper: a global rotation (±{data.max_rotation_deg}°) and zoom "
        f"([{data.zoom[0]}, {data.zoom[1]}]) of the whole pair, composed into the layer maps so that the flow "
        f"stays exact; colour jitter (brightness std {data.brightness_sigma}, log contrast std "
        f"{data.contrast_sigma}, log saturation std {data.saturation_sigma}) and Gaussian noise (std uniform in "
        f"[0, {data.noise_sigma_max}]). Pre-training pairs (*constant exposure*) share one photometric jitter; "
        "fine-tuning pairs (*bracketed*) get independent jitter and exposure on reference and target — a gain "
        f"of 2^ev in linear space with gamma {GAMMA}, ev uniform in ±{data.reference_ev_max} stops for the "
        f"reference and ±{data.ev_max} stops for the target — and signal-dependent noise σ√I on the linear "
        f"image, σ uniform in [0, {data.shot_noise_max}], as a bracketed burst has.",
        "",
        f"Training crops are {data.crop}² px, {train['batch_size']} pairs per step; every batch is a pure function "
        "of (seed, step), so a resumed run sees the same data. The loss is the average end-point error of the "
        "residual flow.",
        "",
        "Departures from the paper, as the code documents them:",
        "",
        "- generated layered pairs instead of Flying Chairs (`nets/data.py`);",
        f"- a linear learning-rate warm-up over the first {train['warmup_steps']} steps of pre-training, before "
        f"the step schedule {train['lr']:g} → {train['lr_decayed']:g} (after {train['decay_at']:.0%} of stage 1) "
        f"and {train['lr_finetune']:g} for fine-tuning; the paper has no warm-up, and without it Adam's first "
        "steps switch off most ReLUs of the 16-channel layer, the network collapses to a zero residual and "
        "learning stalls (`nets/train.py`);",
        "- the paper does not say how it scales the flow channels of the input; here they are divided by "
        f"{FLOW_SCALE_PX:g} px (`nets/model.py`);",
        "- training runs under bfloat16 autocast with channels-last memory on CPUs with AMX (`nets/train.py`).",
        "",
    ]


def write_report(results: dict, command: str, bench_command: str, curves: bool) -> str:
    meta, machine, train = results["weights"], results["machine"], results["train_config"]
    epe, bf16, timing = results["epe"], results["bf16"], results["inference"]
    lines = [
        "# Residual-flow network: training and results",
        "",
        f"Written by `{bench_command}` on {results['date']}. Every number below was measured by that script "
        "(or read from the training log and the weights' metadata).",
        "",
        "## Training run",
        "",
        f"- Command: `{command}`",
        f"- Seed: {train['seed']} (initial weights and training data); steps: {train['pretrain_steps']} "
        f"pre-training + {train['finetune_steps']} fine-tuning, batches of {train['batch_size']} crops of "
        f"{results['data']['crop']}² px",
        f"- Weights: `{meta['final']['path']}` (stage {meta['final']['stage']}, {meta['final']['steps']} steps) and "
        f"`{meta['pretrained']['path']}` (stage {meta['pretrained']['stage']}, {meta['pretrained']['steps']} steps)",
        f"- Input normalisation of the images: {meta['final']['input_normalisation']} "
        "(`burstdepth.nets.normalise_input`: per_image standardises each image by its own mean and spread per "
        "channel, which cancels exposure gains and colour jitter; imagenet uses fixed ImageNet statistics, "
        "as the paper)",
    ]
    log = results.get("training_log")
    if log is None:
        lines += ["- No training log was given (`--log`): duration and training curves not reported."]
    else:
        seconds = log["seconds"]
        lines += [f"- Duration: {seconds:.0f} s ({seconds / 3600:.2f} h) for {log['steps']} steps, "
                  f"{log['steps_per_s']:.2f} steps/s (training time from `{log['path']}`, validation included)"]
        if results.get("further_config") is None and log["steps"] != meta["final"]["steps"]:
            lines += [f"- **Warning**: the log ends at step {log['steps']}, the final weights are from step "
                      f"{meta['final']['steps']}: the log and the weights may come from different runs."]
    further = results.get("further_config")
    if further is not None:
        lines += [f"- Further fine-tuning (the final weights): from `{further['init_weights']}`, seed {further['seed']}, "
                  f"{further['finetune_steps']} steps at lr {further['lr_finetune']:g} on {_data_name(further['data'])}"
                  + (f", trained as a {further['pyramid_levels']}-level pyramid (`--pyramid-levels`)"
                     if further.get("pyramid_levels", 1) > 1 else "")]
        flog = results.get("further_log")
        if flog is not None:
            lines += [f"- Its duration: {flog['seconds']:.0f} s for {flog['steps']} steps, {flog['steps_per_s']:.2f} "
                      f"steps/s (from `{flog['path']}`)"]
    lines += [
        f"- Machine (where this benchmark ran; the log does not record the training machine): {machine['cpu']}, "
        f"{machine['cores']} cores, {machine['platform']}, Python {machine['python']}, torch {machine['torch']}",
        f"- Date of the benchmark: {results['date']}",
        "",
    ]
    if log is not None:
        lines += [
            "Last figures of each stage in the training log (validation: the run's own held-out set of "
            f"{train['validation_pairs']} pairs per kind, seed {train['validation_seed']}, evaluated under the "
            "training's autocast; EPE over all pixels):",
            "",
            "| stage | last step | train EPE px | validation step | constant px | bracketed px | initial px |",
            "|---|---|---|---|---|---|---|",
        ]
        runs = [("", log)] + ([("further fine-tuning, small motion: ", results["further_log"])]
                              if "further_log" in results else [])
        for prefix, run in runs:
            for stage, row in run["stages"].items():
                lines.append(
                    f"| {prefix}{stage} | {row['last_step']} | {_fmt(row['train_epe_px'])} | "
                    f"{row.get('validation_step', '–')} | {_fmt(row.get('val_epe_px', float('nan')))} | "
                    f"{_fmt(row.get('val_epe_bracketed_px', float('nan')))} | "
                    f"{_fmt(row.get('val_initial_epe_px', float('nan')))} |")
        lines.append("")
        if len(runs) > 1:
            lines += ["The further fine-tuning validates on its own data (small motion), so its figures compare with "
                      "the small-motion rows of the benchmark below, not with the first run's.", ""]

    validation = results["validation"]
    lines += [
        "## Benchmark: end-point error on held-out pairs",
        "",
        f"Held-out sets from `validation_set(..., seed={validation['seed']})` (textures and pairs from random "
        "streams that training never draws from; the seed differs from the training seed and from the "
        "training's validation seed). The bracketed and constant sets share their geometry, hence their "
        "initial flow, and differ in photometry only. The larger pairs use the training's data settings with "
        f"a {LARGE_CROP}² crop (data.py renders square crops only; the layers' size scales with the crop, "
        "the motions do not). Networks in float32. EPE: mean over all pixels (as the training's validation); "
        "in brackets, over the visible pixels only (unoccluded in the target, inside it, away from soft layer "
        "edges). Reduction: relative to the initial flow. *Fine-tuned*: the final, shipped weights; the *small "
        "motion* sets use `DataConfig.small_motion()` (flows and initial errors of propagated bursts).",
        "",
    ]
    baseline = results.get("baseline")
    columns = ["pretrained", "final"] + (["baseline"] if baseline else [])
    header = "| set | pairs | size px | initial EPE px | pre-trained only px | reduction | fine-tuned px | reduction |"
    if baseline:
        header += f" {baseline['label']} px | reduction |"
    lines += [header, "|" + "---|" * (4 + 2 * len(columns))]

    def set_cells(name: str, row: dict) -> list[str]:
        return [name.replace("_", " "), str(row["pairs"]), f"{row['width']}x{row['height']}",
                f"{_fmt(row['initial']['all_px'])} ({_fmt(row['initial']['visible_px'])})"]

    def epe_cells(r: dict) -> list[str]:
        return [f"{_fmt(r['all_px'])} ({_fmt(r['visible_px'])})",
                f"{_fmt(r['reduction_pct']['all_px'], 1)} % ({_fmt(r['reduction_pct']['visible_px'], 1)} %)"]

    for name, row in epe.items():
        cells = set_cells(name, row) + [cell for weights in columns for cell in epe_cells(row[weights])]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "**Beyond** the paper: the same weights run coarse to fine (`nets.model.refine_flow_pyramid`): the network "
        "corrects the flow at every level of an image pyramid (area-averaged halvings, "
        f"`pyramid_levels`: while the shorter side stays ≥ {PYRAMID_COARSEST_PX} px, at most {PYRAMID_MOST_LEVELS} "
        "levels), from the coarsest up, each level's correction upsampled into the next. The level rule was "
        "chosen on a development seed (9100), not on these sets.",
        "",
        "| set | pairs | size px | initial EPE px | levels | pre-trained only, pyramid px | reduction | "
        "fine-tuned, pyramid px | reduction |",
        "|" + "---|" * 9,
    ]
    for name, row in epe.items():
        cells = set_cells(name, row) + [str(row["pyramid_levels"])]
        cells += [cell for weights in ("pretrained_pyramid", "final_pyramid") for cell in epe_cells(row[weights])]
        lines.append("| " + " | ".join(cells) + " |")
    if baseline:
        lines += ["", f"*{baseline['label']}*: `{baseline['path']}` ({baseline['stage']}, {baseline['steps']} steps, "
                  f"input normalisation {baseline['input_normalisation']}), {baseline['note']}"]
    target = results["targets"]
    bracketed = epe["bracketed"]
    carried = results.get("carried_over")
    timed_on = carried["machine"] if carried else machine  # where the bfloat16 check and the timing ran
    carried_note = (f"Carried over from the run of {carried['date']} on {timed_on['cpu']}, {timed_on['cores']} cores "
                    f"(`{carried['path']}`, `--carry-over`: not measured again). " if carried else "")
    pairs_measured = (f"that run's held-out pairs (the same {carried['validation']['crop']}² pairs as above, "
                      f"{carried['validation']['large_pairs']} per {carried['validation']['large_crop']}² set)"
                      if carried else "the held-out pairs above")
    lines += [
        "",
        f"Target: on bracketed pairs, EPE after the network at least {TARGET_REDUCTION_PCT:.0f} % below the "
        f"initial flow's. Measured: {_fmt(bracketed['final']['reduction_pct']['all_px'], 1)} % — "
        f"**{'met' if target['bracketed_reduction_met'] else 'not met'}**. As a pyramid, on every bracketed set: "
        + "; ".join(f"{name.replace('_', ' ')} {_fmt(row['final_pyramid']['reduction_pct']['all_px'], 1)} %"
                    f" ({'met' if row['final_pyramid']['reduction_pct']['all_px'] >= TARGET_REDUCTION_PCT else 'not met'})"
                    for name, row in epe.items() if name.startswith("bracketed")) + ".",
        "",
        "On the small-motion sets (the flows of the pipeline's bursts), the pyramid against one pass: "
        + "; ".join(f"{name.replace('_', ' ')} {_fmt(row['final_pyramid']['reduction_pct']['all_px'], 1)} % against "
                    f"{_fmt(row['final']['reduction_pct']['all_px'], 1)} %"
                    for name, row in epe.items() if name.endswith("small_motion"))
        + " (fine-tuned weights). The pipeline (`depth.refine`) runs the network once at full size.",
        "",
        f"Without fine-tuning (the paper's Fig. 2e ablation): on bracketed pairs the pre-trained-only network "
        f"gives {_fmt(bracketed['pretrained']['all_px'])} px ({_fmt(bracketed['pretrained']['reduction_pct']['all_px'], 1)} % "
        f"reduction) against {_fmt(bracketed['final']['all_px'])} px "
        f"({_fmt(bracketed['final']['reduction_pct']['all_px'], 1)} %) after fine-tuning; on constant-exposure "
        f"pairs {_fmt(epe['constant']['pretrained']['all_px'])} px against {_fmt(epe['constant']['final']['all_px'])} px.",
        "",
        *_remaining_error_section(epe),
        "## bfloat16 fast path",
        "",
        carried_note + f"`ResidualFlowPredictor(net, bfloat16=True)` (bfloat16 channels-last, ReLUs fused into oneDNN's "
        "convolutions, every layer in bfloat16 with float32 accumulation, the residual rounded to bfloat16) against "
        f"the float32 network, final weights, on all {bf16['pixels']} pixels of {pairs_measured}: "
        f"the refined flows differ by {_fmt(bf16['mean_px'], 4)} px on average, {_fmt(bf16['p99_px'], 4)} px at the "
        f"{BF16_PERCENTILE:.0f}th percentile and {_fmt(bf16['max_px'], 4)} px at most (end-point distance). EPE on "
        "the bracketed set: " + f"{_fmt(bracketed['final_bf16']['all_px'], 4)} px in bfloat16 against "
        f"{_fmt(bracketed['final']['all_px'], 4)} px in float32; constant set: "
        f"{_fmt(epe['constant']['final_bf16']['all_px'], 4)} against {_fmt(epe['constant']['final']['all_px'], 4)} px.",
        f"On {'that' if carried else 'this'} machine the default predictor "
        f"{'uses' if timed_on['bfloat16_fast'] else 'does not use'} "
        "bfloat16 (it does where the CPU has AMX).",
        "",
        "## Inference time",
        "",
        carried_note + f"One {timing['width']}x{timing['height']} pair, torch threads = {timed_on['torch_threads']}, median of "
        f"{timing['repeats']} runs after {WARMUP_RUNS} warm-up runs. *Per pair*: from the pipeline's numpy arrays "
        "(`input_from_numpy`, i.e. the warp of the target, plus the network); *network*: the network call alone. "
        "Timings are only meaningful on an otherwise idle machine.",
        "",
        "| path | per pair s | network s |",
        "|---|---|---|",
        f"| float32, default layout | {_fmt(timing['float32']['pair_s'])} | {_fmt(timing['float32']['network_s'])} |",
        f"| fast path (`ResidualFlowPredictor`, {'bfloat16' if timing['fast_path_bfloat16'] else 'float32'} "
        f"channels-last) | {_fmt(timing['fast_path']['pair_s'])} | {_fmt(timing['fast_path']['network_s'])} |",
        "",
        f"Target: ≤ {TARGET_TIME_S} s per 640x480 pair on 2 cores. Measured (fast path, per pair, "
        f"{timed_on['torch_threads']} thread{'s' if timed_on['torch_threads'] != 1 else ''}): "
        f"{_fmt(timing['fast_path']['pair_s'])} s — "
        f"**{'met' if target['time_met'] else 'not met'}**"
        + ("" if timed_on["torch_threads"] == 2 else " (not measured with 2 threads: rerun with `--threads 2`)") + ".",
        "",
    ]
    pyramid = results["pyramid_timing"]
    lines += [
        f"The pyramid on the same {pyramid['width']}x{pyramid['height']} pair, measured on this benchmark's machine "
        f"({machine['cpu']}, fast path {'in bfloat16' if pyramid['bfloat16'] else 'in float32: no AMX'}), median "
        f"of {pyramid['repeats']} runs: one pass {_fmt(pyramid['one_pass_s'])} s, {pyramid['levels']} levels "
        f"{_fmt(pyramid['pyramid_s'])} s ({pyramid['pyramid_s'] / pyramid['one_pass_s']:.2f} times).",
        "",
    ]
    if curves:
        lines += ["## Training curves", "",
                  "Train EPE (running mean over each log interval) and the run's own validation EPEs against the "
                  "step; the dashed vertical line is the end of pre-training.", "",
                  "![training curves](training_curves.png)", ""]
    lines += _data_section(DataConfig(**results["data"]), train)
    return "\n".join(lines)


def _remaining_error_section(epe: dict) -> list[str]:
    """Report lines: the bracketed sets' EPE on visible and on hidden pixels, and what the target asks of each.

    The all-pixel EPE is the pixel-weighted mean of the two, so with one part as the pyramid leaves it,
    the target fixes the EPE the other part needs.
    """
    lines = [
        "### Where the remaining error is",
        "",
        "Bracketed sets, fine-tuned weights. *Hidden*: the pixels that are not visible (occluded in the target, "
        "outside it, or at a soft layer edge), where the target holds no evidence of the flow; EPE px, reduction "
        "in brackets. *Needs*: the EPE of one part that, with the other part as the pyramid leaves it, would "
        f"bring the all-pixel EPE to {TARGET_REDUCTION_PCT:.0f} % below the initial flow's (*none would do*: "
        "not even a perfect flow there).",
        "",
        "| set | hidden pixels | initial visible / hidden | one pass visible / hidden | pyramid visible / hidden | "
        "hidden share of the pyramid's error | the target needs, hidden | the target needs, visible |",
        "|" + "---|" * 8,
    ]

    def split(r: dict) -> str:
        reduction = r.get("reduction_pct")
        if reduction is None:
            return f"{_fmt(r['visible_px'])} / {_fmt(r['hidden_px'])}"
        return (f"{_fmt(r['visible_px'])} ({_fmt(reduction['visible_px'], 1)} %) / "
                f"{_fmt(r['hidden_px'])} ({_fmt(reduction['hidden_px'], 1)} %)")

    for name, row in epe.items():
        if not name.startswith("bracketed"):
            continue
        hidden, initial, pyramid = row["hidden_pixel_pct"] / 100.0, row["initial"], row["final_pyramid"]
        share = {"hidden_px": hidden, "visible_px": 1.0 - hidden}  # all_px = the share-weighted sum of the two
        allowed_all = (1.0 - TARGET_REDUCTION_PCT / 100.0) * initial["all_px"]
        needs = ["met"] * 2
        if pyramid["all_px"] > allowed_all:
            needs = []
            for part, other in (("hidden_px", "visible_px"), ("visible_px", "hidden_px")):
                allowed = (allowed_all - share[other] * pyramid[other]) / share[part]
                needs.append("none would do" if allowed <= 0 else
                             f"{_fmt(allowed)} ({_fmt(_reduction_pct(initial[part], allowed), 1)} %)")
        lines.append(f"| {name.replace('_', ' ')} | {_fmt(100.0 * hidden, 1)} % | {split(initial)} | "
                     f"{split(row['final'])} | {split(pyramid)} | "
                     f"{_fmt(100.0 * hidden * pyramid['hidden_px'] / pyramid['all_px'], 1)} % | {' | '.join(needs)} |")
    return lines + [""]


# --------------------------------------------------------------------------------------------- main


def _read_carried(path: Path) -> dict:
    """An earlier run's training_results.json, checked for what --carry-over takes from it."""
    try:
        carried = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise SystemExit(f"bench_net: cannot read {path}: {error}") from error
    missing = [key for key in ("date", "machine", "validation", "epe", "bf16", "inference") if key not in carried]
    if missing:
        raise SystemExit(f"bench_net: {path} lacks {', '.join(missing)}: not a results file of this script")
    return carried


def _same_set(earlier: dict | None, row: dict) -> bool:
    """Whether an earlier run's row is of the same held-out pairs (same size, count and initial flow)."""
    return (earlier is not None and "final_bf16" in earlier
            and all(earlier[key] == row[key] for key in ("pairs", "height", "width"))
            and all(np.isclose(earlier["initial"][key], row["initial"][key], rtol=1e-6)
                    for key in ("all_px", "visible_px")))


def shown_path(path: Path) -> str:
    """A path as the report shows it: relative to the repository when inside it."""
    resolved = path.resolve()
    return str(resolved.relative_to(REPO)) if resolved.is_relative_to(REPO) else str(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights-dir", type=Path, default=WEIGHTS_DIR,
                        help=f"folder with {FINAL_WEIGHTS} and {PRETRAINED_WEIGHTS} (default: the shipped weights)")
    parser.add_argument("--log", type=Path, help="the training run's log.csv, for its figures and curves")
    parser.add_argument("--further-log", type=Path,
                        help="log.csv of a further fine-tuning run (train --init-weights) that made the final weights")
    parser.add_argument("--command", default=DEFAULT_COMMAND, help="the training command(s), as reported")
    parser.add_argument("--baseline-weights", type=Path,
                        help="a further weights file to compare on every set (e.g. an earlier training run's)")
    parser.add_argument("--baseline-label", default="baseline", help="its column's name")
    parser.add_argument("--baseline-note", default="", help="where it comes from, as reported")
    parser.add_argument("--docs", type=Path, default=DOCS, help="output folder (default: the repository's docs/)")
    parser.add_argument("--seed", type=int, default=VALIDATION_SEED, help="seed of the held-out sets")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (the target is for 2 cores)")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per path (median reported, at least 5)")
    parser.add_argument("--carry-over", type=Path,
                        help="an earlier training_results.json: take its bfloat16 check, inference timing and "
                             "training-log figures instead of measuring them (when its machine or logs are gone)")
    parser.add_argument("--quick", action="store_true",
                        help=f"{QUICK_PAIRS} + {QUICK_LARGE_PAIRS} pairs per set instead of {PAIRS} + {LARGE_PAIRS}")
    args = parser.parse_args()
    if args.repeats < 5:
        parser.error("--repeats must be at least 5")
    torch.set_num_threads(args.threads)
    print(f"torch threads: {args.threads}. The timings are only meaningful on an otherwise idle machine.", flush=True)

    try:
        final, final_meta = read_weights(args.weights_dir / FINAL_WEIGHTS)
        pretrained, pretrained_meta = read_weights(args.weights_dir / PRETRAINED_WEIGHTS)
    except WeightsError as error:
        raise SystemExit(f"bench_net: {error}") from error
    train_config = pretrained_meta["config"]  # the run that trained from scratch
    further_config = final_meta["config"] if final_meta["config"].get("init_weights") else None
    data = DataConfig(**train_config["data"])
    if args.seed in (train_config["seed"], train_config["validation_seed"]):
        parser.error(f"--seed {args.seed} is the training seed or the training's validation seed; pick another")

    pairs, large_pairs = (QUICK_PAIRS, QUICK_LARGE_PAIRS) if args.quick else (PAIRS, LARGE_PAIRS)
    large = dataclasses.replace(data, crop=LARGE_CROP)
    sets = {name: (data, pairs, mode) for name, mode in MODES.items()}
    sets.update({f"{name}_{LARGE_CROP}": (large, large_pairs, mode) for name, mode in MODES.items()})
    small = DataConfig.small_motion()
    sets.update({f"{name}_small_motion": (small, pairs, mode) for name, mode in MODES.items()})
    nets = {"pretrained": pretrained, "final": final}
    baseline = None
    if args.baseline_weights is not None:
        try:
            nets["baseline"], baseline_meta = read_weights(args.baseline_weights)
        except WeightsError as error:
            raise SystemExit(f"bench_net: {error}") from error
        baseline = {"label": args.baseline_label, "note": args.baseline_note, "path": shown_path(args.baseline_weights),
                    "stage": baseline_meta["stage"], "steps": baseline_meta["steps"],
                    "input_normalisation": nets["baseline"].input_normalisation}
    carried = _read_carried(args.carry_over) if args.carry_over is not None else None
    fast = None if carried else ResidualFlowPredictor(read_weights(args.weights_dir / FINAL_WEIGHTS)[0], bfloat16=True)
    epe, differences = {}, []
    for name, (config, size, mode) in sets.items():
        started = time.perf_counter()
        row, difference = evaluate_set(validation_set(config, args.seed, size, mode), nets, PYRAMID_NETS, fast)
        epe[name] = row
        if difference is not None:
            differences.append(difference)
        elif _same_set(carried["epe"].get(name), row):  # the earlier run's bfloat16 EPE of the very same pairs
            row["final_bf16"] = carried["epe"][name]["final_bf16"]
        print(f"{name}: {size} pairs of {config.crop}² px, initial EPE {row['initial']['all_px']:.3f} px, "
              f"pre-trained {row['pretrained']['all_px']:.3f} px ({row['pretrained']['reduction_pct']['all_px']:.1f} %), "
              f"fine-tuned {row['final']['all_px']:.3f} px ({row['final']['reduction_pct']['all_px']:.1f} %), "
              f"as a {row['pyramid_levels']}-level pyramid {row['final_pyramid']['all_px']:.3f} px "
              f"({row['final_pyramid']['reduction_pct']['all_px']:.1f} %) "
              f"[{time.perf_counter() - started:.0f} s]", flush=True)
    if carried is not None and not all("final_bf16" in epe[name] for name in MODES):
        raise SystemExit(f"bench_net: {args.carry_over} has other held-out sets (seed, pairs or crop) than this run")
    bf16 = carried["bf16"] if carried else _bf16_summary(differences)
    print(f"bfloat16 - float32: mean {bf16['mean_px']:.4f} px, p99 {bf16['p99_px']:.4f} px, "
          f"max {bf16['max_px']:.4f} px", flush=True)
    inference = carried["inference"] if carried else time_inference(args.weights_dir / FINAL_WEIGHTS, args.repeats)
    print(f"640x480 pair: float32 {inference['float32']['pair_s']:.3f} s, fast path "
          f"{inference['fast_path']['pair_s']:.3f} s (network {inference['fast_path']['network_s']:.3f} s)", flush=True)

    pyramid_timing = time_pyramid(args.weights_dir / FINAL_WEIGHTS, args.repeats)
    print(f"640x480 pair, fast path: one pass {pyramid_timing['one_pass_s']:.3f} s, {pyramid_timing['levels']}-level "
          f"pyramid {pyramid_timing['pyramid_s']:.3f} s", flush=True)

    results = {
        "date": date.today().isoformat(),
        "machine": _machine(args.threads),
        "weights": {
            "final": {"path": shown_path(args.weights_dir / FINAL_WEIGHTS), "stage": final_meta["stage"],
                      "steps": final_meta["steps"], "input_normalisation": final.input_normalisation},
            "pretrained": {"path": shown_path(args.weights_dir / PRETRAINED_WEIGHTS), "stage": pretrained_meta["stage"],
                           "steps": pretrained_meta["steps"]},
        },
        "baseline": baseline,
        "train_config": {key: value for key, value in train_config.items() if key != "data"},
        "further_config": further_config,
        "data": dataclasses.asdict(data),
        "validation": {"seed": args.seed, "pairs": pairs, "crop": data.crop, "large_pairs": large_pairs,
                       "large_crop": LARGE_CROP},
        "epe": epe,
        "bf16": bf16,
        "inference": inference,
        "pyramid_timing": pyramid_timing,
        "targets": {
            "bracketed_reduction_pct": TARGET_REDUCTION_PCT,
            "bracketed_reduction_met": epe["bracketed"]["final"]["reduction_pct"]["all_px"] >= TARGET_REDUCTION_PCT,
            "time_s": TARGET_TIME_S,
            "time_met": inference["fast_path"]["pair_s"] <= TARGET_TIME_S,
        },
    }
    if carried is not None:
        # where the carried figures were measured: a file that carried them over itself names their origin
        results["carried_over"] = carried.get("carried_over") or {
            "path": shown_path(args.carry_over), "date": carried["date"], "machine": carried["machine"],
            "validation": carried["validation"]}
        for key in ("training_log", "further_log"):
            if key in carried:
                results[key] = carried[key]
    args.docs.mkdir(parents=True, exist_ok=True)
    curves = carried is not None and "training_log" in carried and (args.docs / "training_curves.png").is_file()
    plotted = False
    if args.log is not None:
        rows = read_log(args.log)
        results["training_log"] = {"path": str(args.log), **log_summary(rows)}
        plot_curves(rows, args.docs / "training_curves.png")
        curves = plotted = True
    if args.further_log is not None:
        results["further_log"] = {"path": str(args.further_log), **log_summary(read_log(args.further_log))}
    bench_command = "python benchmarks/bench_net.py" + ("" if len(sys.argv) == 1 else " " + shlex.join(sys.argv[1:]))
    (args.docs / "training_results.json").write_text(json.dumps(results, indent=2) + "\n")
    (args.docs / "training.md").write_text(write_report(results, args.command, bench_command, curves))
    print(f"wrote {args.docs / 'training.md'}, {args.docs / 'training_results.json'}"
          + (f", {args.docs / 'training_curves.png'}" if plotted else ""))


if __name__ == "__main__":
    main()
