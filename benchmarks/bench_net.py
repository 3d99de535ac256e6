"""The residual-flow network on held-out generated pairs: accuracy against the initial flow, and speed.

Two held-out validation sets from :func:`burstdepth.nets.data.validation_set`
with a seed that neither training nor its own validation uses: bracketed pairs
(FINETUNE: independent exposure, gamma, jitter and noise per image) and
constant-exposure pairs (PRETRAIN: one shared jitter), at the training crop
size, plus a few larger pairs. On each: the end-point error (EPE) of the
initial flow, after the pre-trained-only weights (the paper's "without
fine-tuning" ablation, Fig. 2e) and after the final weights, in float32, each
as one pass and as a coarse-to-fine pyramid (benchmarks/experiments/flow_pyramid.py).
Then the bfloat16 fast path against float32, and the wall time per 640x480
pair (one pass and pyramid).
The figures of the training run come from its log.csv.

Timings are only meaningful on an otherwise idle machine.

    python -m benchmarks.bench_net --log out/residual_flow_train/log.csv
    # writes docs/training.md, docs/training_results.json and docs/training_curves.png
"""

import csv
import dataclasses
import json
import os
import platform
import time
from collections.abc import Callable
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
from burstdepth.nets.model import FLOW_SCALE_PX, bfloat16_is_fast
from burstdepth.nets.train import FINAL_WEIGHTS, PRETRAINED_WEIGHTS
from burstdepth.types import GAMMA

from . import report
from .common import TARGETS, VALIDATION_SEED, WEIGHTS_DIR, argument_parser, cpu_name, median_time, run_info, shown_path
from .experiments.flow_pyramid import PYRAMID_COARSEST_PX, PYRAMID_MOST_LEVELS, pyramid_levels, refine_flow_pyramid
from .plotting import dashed_line, nice_ticks

DEFAULT_COMMAND = ("burstdepth train --out out/residual_flow_train_per_image --pretrain-steps 16000 "
                   "--finetune-steps 8000 --seed 0")
PAIRS, QUICK_PAIRS = 256, 32  # pairs per validation set (bracketed, constant) at the training crop
LARGE_CROP = 320  # px, side of the larger pairs (data.py renders square crops only)
LARGE_PAIRS, QUICK_LARGE_PAIRS = 32, 2  # larger pairs per set (8 were too few to be stable: docs/findings.md)
CHUNK = 16  # pairs per network call during evaluation
TIMING_SIZE = (480, 640)  # (H, W) px of the timed pair
TIMING_FLOW_PX = (1.5, -0.75)  # (dx, dy) px, the constant initial flow of the timed pair
WARMUP_RUNS = 2  # untimed calls before the timed ones (oneDNN builds its kernels on the first)
PYRAMID_NETS = ("pretrained", "final")  # also evaluated as a pyramid (experiments.flow_pyramid.refine_flow_pyramid)
MODES = {"bracketed": FINETUNE, "constant": PRETRAIN}  # set name -> generation mode
BF16_PERCENTILE = 99.0
# DataConfig.propagated() before it was removed (docs/findings.md): names the data of weights trained on it
PROPAGATED_DATA = dataclasses.replace(DataConfig.small_motion(), init_scale_sigma=0.03, init_bias_px=0.02,
                                      init_noise_px=0.05)
DATA_NAMES = {"small_motion": DataConfig.small_motion(), "propagated": PROPAGATED_DATA, "default": DataConfig()}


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


def _warm_median_s(function: Callable[[], object], repeats: int) -> float:
    """Median wall seconds of ``repeats`` calls after WARMUP_RUNS untimed ones."""
    for _ in range(WARMUP_RUNS):
        function()
    return median_time(function, repeats)[1]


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
            "pair_s": _warm_median_s(lambda: model(input_from_numpy(reference, target, initial_flow)), repeats),
            "network_s": _warm_median_s(lambda: model(x), repeats),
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
            "one_pass_s": _warm_median_s(lambda: initial_flow + fast(stack_input(reference, target, initial_flow)),
                                       repeats),
            "pyramid_s": _warm_median_s(lambda: refine_flow_pyramid(fast, reference, target, initial_flow, levels),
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


# --------------------------------------------------------------------------------------------- results


def _machine(threads: int) -> dict:
    """Where the benchmark ran."""
    return {"platform": platform.platform(), "cpu": cpu_name(), "cores": os.cpu_count(), "torch_threads": threads,
            "python": platform.python_version(), "torch": torch.__version__,
            "bfloat16_fast": bfloat16_is_fast(torch.device("cpu"))}


def _data_name(data: dict) -> str:
    """Which DATA_NAMES entry a run's training data is (a DataConfig as the weights' JSON metadata holds it), or
    "own"."""
    for name, config in DATA_NAMES.items():
        if json.loads(json.dumps(dataclasses.asdict(config))) == json.loads(json.dumps(data)):
            return name
    return "own"


def _remaining_error(row: dict, target_pct: float) -> dict:
    """A bracketed set's remaining error as the pyramid leaves it: the hidden pixels' share of it, and the EPE (px)
    each part (hidden, visible) would need for the target with the other part as it is (None: not even 0 px).

    The all-pixel EPE is the pixel-weighted mean of the two parts, so the target fixes the one from the other.
    """
    hidden, initial, pyramid = row["hidden_pixel_pct"] / 100.0, row["initial"], row["final_pyramid"]
    share = {"hidden_px": hidden, "visible_px": 1.0 - hidden}  # all_px = the share-weighted sum of the two
    allowed_all = (1.0 - target_pct / 100.0) * initial["all_px"]
    needs = {}
    if pyramid["all_px"] > allowed_all:
        for part, other in (("hidden_px", "visible_px"), ("visible_px", "hidden_px")):
            allowed = (allowed_all - share[other] * pyramid[other]) / share[part]
            needs[part] = None if allowed <= 0 else {"epe_px": allowed,
                                                     "reduction_pct": _reduction_pct(initial[part], allowed)}
    return {"hidden_error_share_pct": 100.0 * hidden * pyramid["hidden_px"] / pyramid["all_px"],
            "met": not needs, "needs": needs}


def summarise(epe: dict, inference: dict, weights: dict, further_config: dict | None,
              training_log: dict | None) -> dict:
    """The figures the report states against the targets, and how it names the further run's data."""
    target = TARGETS["training"]
    bracketed = {name: row for name, row in epe.items() if name.startswith("bracketed")}
    return {
        "bracketed_reduction_met": epe["bracketed"]["final"]["reduction_pct"]["all_px"]
        >= target["bracketed_reduction_pct"],
        "pyramid_met": {name: row["final_pyramid"]["reduction_pct"]["all_px"] >= target["bracketed_reduction_pct"]
                        for name, row in bracketed.items()},
        "time_met": inference["fast_path"]["pair_s"] <= target["time_s"],
        "remaining_error": {name: _remaining_error(row, target["bracketed_reduction_pct"])
                            for name, row in bracketed.items()},
        "further_data": None if further_config is None else _data_name(further_config["data"]),
        # a log of one run that ends elsewhere than the final weights: they may come from different runs
        "log_mismatch": (training_log is not None and further_config is None
                         and training_log["steps"] != weights["final"]["steps"]),
    }


# --------------------------------------------------------------------------------------------- main


def _read_carried(path: Path) -> dict:
    """An earlier run's training_results.json, checked for what --carry-over takes from it."""
    try:
        carried = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise SystemExit(f"bench_net: cannot read {path}: {error}") from error
    missing = [key for key in ("run", "machine", "validation", "epe", "bf16", "inference") if key not in carried]
    if missing:
        raise SystemExit(f"bench_net: {path} lacks {', '.join(missing)}: not a results file of this benchmark")
    return carried


def _same_set(earlier: dict | None, row: dict) -> bool:
    """Whether an earlier run's row is of the same held-out pairs (same size, count and initial flow)."""
    return (earlier is not None and "final_bf16" in earlier
            and all(earlier[key] == row[key] for key in ("pairs", "height", "width"))
            and all(np.isclose(earlier["initial"][key], row["initial"][key], rtol=1e-6)
                    for key in ("all_px", "visible_px")))


def main() -> None:
    parser = argument_parser(__doc__, f"{QUICK_PAIRS} + {QUICK_LARGE_PAIRS} pairs per set instead of "
                                      f"{PAIRS} + {LARGE_PAIRS}")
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
    parser.add_argument("--seed", type=int, default=VALIDATION_SEED, help="seed of the held-out sets")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (the target is for 2 cores)")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs per path (median reported, at least 5)")
    parser.add_argument("--carry-over", type=Path,
                        help="an earlier training_results.json: take its bfloat16 check, inference timing and "
                             "training-log figures instead of measuring them (when its machine or logs are gone)")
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

    carried_over = training_log = further_log = None
    if carried is not None:
        # where the carried figures were measured: a file that carried them over itself names their origin
        carried_over = carried.get("carried_over") or {
            "path": shown_path(args.carry_over), "date": carried["run"]["date"], "machine": carried["machine"],
            "validation": carried["validation"]}
        training_log, further_log = carried.get("training_log"), carried.get("further_log")
    args.docs.mkdir(parents=True, exist_ok=True)
    curves_path = args.docs / "training_curves.png"
    curves = training_log is not None and curves_path.is_file()  # the carried log's curves, drawn before
    if args.log is not None:
        rows = read_log(args.log)
        training_log = {"path": str(args.log), **log_summary(rows)}
        plot_curves(rows, curves_path)
        curves = True
        print(f"wrote {curves_path}", flush=True)
    if args.further_log is not None:
        further_log = {"path": str(args.further_log), **log_summary(read_log(args.further_log))}
    weights = {
        "final": {"path": shown_path(args.weights_dir / FINAL_WEIGHTS), "stage": final_meta["stage"],
                  "steps": final_meta["steps"], "input_normalisation": final.input_normalisation},
        "pretrained": {"path": shown_path(args.weights_dir / PRETRAINED_WEIGHTS), "stage": pretrained_meta["stage"],
                       "steps": pretrained_meta["steps"]},
    }
    results = {
        "run": run_info(__name__),
        "settings": {"command": args.command, "curves": curves, "warmup_runs": WARMUP_RUNS,
                     "bf16_percentile": BF16_PERCENTILE, "pyramid_coarsest_px": PYRAMID_COARSEST_PX,
                     "pyramid_most_levels": PYRAMID_MOST_LEVELS, "gamma": GAMMA, "flow_scale_px": FLOW_SCALE_PX},
        "targets": TARGETS["training"],
        "machine": _machine(args.threads),
        "weights": weights,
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
        "carried_over": carried_over,
        "training_log": training_log,
        "further_log": further_log,
        "summary": summarise(epe, inference, weights, further_config, training_log),
    }
    report.write("training", results, args.docs)


if __name__ == "__main__":
    main()
