"""The paper's evaluation (Sec. 3.1, Fig. 6): ours against propagation and plane sweep over noise and exposure.

Methods, all after the same structure from small motion:

- ours: ``--method dmvs`` with the shipped weights;
- propagation: ``--method propagation`` (the Im et al. 2015 baseline, with this
  project's grid samples and constants, stronger than the paper's version);
- plane sweep: ``--method planesweep`` (the Ha et al. 2016 baseline) with its
  code's default (64 labels at scale 0.5) and its paper's setting (256 labels
  at scale 1).

On bracketed bursts both baselines get histogram-equalised frames
(``--equalize-input``), as the paper fed them (Sec. 3.2); ours gets the frames
as they are. Bursts: 10 generated scenes of 28 frames at 640x480 and the 14
real kitchen frames of ../shared/data/kitchen-7scenes (re-exposed with
``burstdepth.synth.simulate_capture``, the Kinect depth registered to the colour
camera as the truth: benchmarks/kinect.py), each at signal-dependent noise
sigma 0, 0.02, 0.05, with constant and bracketed exposure. The ablations change
one thing of ours: the paper's constant-vector transform, the paper's capture
order, the weights without fine-tuning.

Each burst runs in its own worker, two at once, one thread each: the seconds
are single-threaded. Rows are cached in out/bench_paper_rows.jsonl (``--cache``),
so an interrupted run resumes (``--fresh`` starts over).

    python -m benchmarks.bench_paper     # writes docs/paper.md, docs/paper_results.json, docs/paper*.png
"""

import os

# before anything imports NumPy (and its BLAS) or torch, which read it once: one thread per worker process
os.environ.setdefault("OMP_NUM_THREADS", "1")

import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import torch

from burstdepth.depth.baselines.plane_sweep import (
    COST_WINDOW_PX,
    DISCARD_SHARE,
    GRADIENT_WEIGHT,
    REFINEMENT,
    PlaneSweepConfig,
)
from burstdepth.depth.derotate import derotate
from burstdepth.depth.refine import RefineConfig, refine
from burstdepth.nets import load_weights
from burstdepth.nets.loading import SHIPPED_WEIGHTS
from burstdepth.outputs import inverse_depth_preview
from burstdepth.pipeline import PipelineConfig, estimate_depth

from . import report
from .common import OUT, PRETRAINED, GeneratedBurst, argument_parser, error_row, run_info
from .kinect import kitchen_burst
from .plotting import nice_ticks, picture_row

CACHE = OUT / "bench_paper_rows.jsonl"
SCENES = tuple(range(100, 110))  # seeds of the generated scenes (not used by any other benchmark or for tuning)
SIGMAS = (0.0, 0.02, 0.05)
METHODS = {  # name: (pipeline method, plane-sweep labels, scale)
    "ours": ("dmvs", None, None),
    "propagation": ("propagation", None, None),
    "plane sweep 64 @ 0.5": ("planesweep", 64, 0.5),
    "plane sweep 256 @ 1": ("planesweep", 256, 1.0),
}
PICTURE_CASE = ("generated", SCENES[0], 0.02, True)
ABLATIONS = ("paper transform", "capture order", "no fine-tuning")
METRICS = {"bad_pixel_rate": 100.0, "rmse": 1.0}  # metric: the scale its table shows it in (% or the truth's units)
COLOURS = {"ours": (40, 40, 220), "propagation": (200, 120, 30), "plane sweep 64 @ 0.5": (60, 160, 60),
           "plane sweep 256 @ 1": (150, 60, 150)}  # BGR


def _cases(quick: bool) -> list[tuple[str, int, float, bool]]:
    """(source, seed, sigma, bracketed) of every burst; source "generated" or "kitchen"."""
    scenes = SCENES[:1] if quick else SCENES
    sigmas = SIGMAS[1:2] if quick else SIGMAS
    cases = [("generated", seed, sigma, bracketed) for bracketed in (False, True) for sigma in sigmas for seed in scenes]
    return cases + [("kitchen", 0, sigma, bracketed) for bracketed in (False, True) for sigma in sigmas]


def _case_name(case) -> str:
    source, seed, sigma, bracketed = case
    scene = f"scene {seed}" if source == "generated" else "kitchen"
    return f"{scene}, {'bracketed' if bracketed else 'constant'}, σ={sigma}"


def _worker_init() -> None:
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def method_config(method: str, labels: int | None, scale: float | None, bracketed: bool) -> PipelineConfig:
    """The PipelineConfig of one METHODS entry: equalised input for the baselines on brackets, the sweep's setting."""
    sweep = PlaneSweepConfig() if labels is None else PlaneSweepConfig(labels=labels, scale=scale)
    return PipelineConfig(equalize_input=bracketed and method != "dmvs", plane_sweep=sweep)


def run_case(case) -> dict:
    """Errors and seconds of every method and ablation on one burst (runs in a worker process)."""
    source, seed, sigma, bracketed = case
    if source == "generated":
        synthetic = GeneratedBurst(seed, sigma, bracketed).generate()
        burst, truth, valid = synthetic.to_burst(), synthetic.depth, None
    else:
        burst, truth, valid = kitchen_burst(sigma, bracketed)

    def errors(inverse_depth: np.ndarray) -> dict:
        return error_row(np.where(inverse_depth > 0, inverse_depth, 0.0), truth, valid)

    row = {"name": _case_name(case), "source": source, "seed": seed, "sigma": sigma, "bracketed": bracketed}
    shipped = load_weights(SHIPPED_WEIGHTS)
    for name, (method, labels, scale) in METHODS.items():
        config = method_config(method, labels, scale, bracketed)
        start = time.perf_counter()
        result = estimate_depth(burst, config, method, predictor=shipped if method == "dmvs" else None)
        row[name] = {**errors(result.inverse_depth), "seconds": time.perf_counter() - start,
                     "stages_s": result.timings_s}
        if method == "dmvs":
            ours = result
    derotated = derotate(burst, ours.motion.reconstruction)
    changes = {"paper transform": (RefineConfig(transform="paper"), shipped),
               "capture order": (RefineConfig(order="capture"), shipped),
               "no fine-tuning": (RefineConfig(), load_weights(PRETRAINED))}
    for name in ABLATIONS:
        config, predictor = changes[name]
        frames = derotate(burst, ours.motion.reconstruction, "paper") if config.transform == "paper" else derotated
        refined = refine(frames, burst.K, ours.initial.inverse_depth, predictor, config)
        row[name] = errors(refined.inverse_depth)
    return row


def picture(case, path: Path) -> None:
    """One row of tiles for one generated burst: reference, true inverse depth, then every method's (one colour scale)."""
    _, seed, sigma, bracketed = case
    synthetic = GeneratedBurst(seed, sigma, bracketed).generate()
    burst, true_w = synthetic.to_burst(), 1.0 / synthetic.depth
    low, high = np.percentile(true_w, [2, 98])

    def tile(w):
        return inverse_depth_preview(np.clip(w, low, high), np.ones(w.shape, bool))

    tiles = [cv2.cvtColor(np.round(255 * burst.images[0]).astype(np.uint8), cv2.COLOR_RGB2BGR), tile(true_w)]
    for method, labels, scale in METHODS.values():
        w = estimate_depth(burst, method_config(method, labels, scale, bracketed), method).inverse_depth
        known = w > 0
        tiles.append(tile(w * np.median(true_w[known] / w[known])))
    cv2.imwrite(str(path), picture_row(tiles))


def _mean(rows: list[dict], method: str, metric: str) -> float:
    return float(np.mean([row[method][metric] for row in rows]))


def _cell_rows(rows, source, sigma, bracketed):
    return [r for r in rows if r["source"] == source and r["sigma"] == sigma and r["bracketed"] == bracketed]


def _conditions(rows):
    """(source, sigma, bracketed) of the tables' cells, in order."""
    return [(source, sigma, bracketed) for source in ("generated", "kitchen") for bracketed in (False, True)
            for sigma in SIGMAS if _cell_rows(rows, source, sigma, bracketed)]


def plot(rows: list[dict], path: Path) -> None:
    """Bad-pixel rate and RMSE against sigma, one line per method, constant and bracketed (generated bursts)."""
    sigmas = sorted({row["sigma"] for row in rows})
    sigma_high = max(sigmas[-1], 1e-9)
    panel_w, panel_h, margin = 460, 300, 70
    font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)
    image = np.full((2 * (panel_h + margin) + 40, 2 * (panel_w + margin) + 30, 3), 255, np.uint8)
    for col, bracketed in enumerate((False, True)):
        for line, (metric, label, scale) in enumerate((("bad_pixel_rate", "bad pixels %", 100.0),
                                                       ("rmse", "RMSE", 1.0))):
            left, top = margin + col * (panel_w + margin), 30 + line * (panel_h + margin)
            series = {m: [scale * _mean(_cell_rows(rows, "generated", s, bracketed), m, metric) for s in sigmas]
                      for m in METHODS}
            high = max(max(v) for v in series.values()) * 1.1
            for tick in nice_ticks(0.0, high):
                y = int(round(top + panel_h - tick / high * panel_h))
                cv2.line(image, (left, y), (left + panel_w, y), (230, 230, 230), 1)
                cv2.putText(image, f"{tick:g}", (left - 45, y + 5), font, 0.45, black, 1, cv2.LINE_AA)
            for sigma in sigmas:
                x = int(round(left + sigma / sigma_high * panel_w))
                cv2.putText(image, f"{sigma:g}", (x - 12, top + panel_h + 20), font, 0.45, black, 1, cv2.LINE_AA)
            cv2.rectangle(image, (left, top), (left + panel_w, top + panel_h), black, 1)
            title = f"{label}, {'bracketed' if bracketed else 'constant exposure'} (noise sigma)"
            cv2.putText(image, title, (left, top - 10), font, 0.5, black, 1, cv2.LINE_AA)
            for method, values in series.items():
                points = np.array([[left + s / sigma_high * panel_w, top + panel_h - v / high * panel_h]
                                   for s, v in zip(sigmas, values)])
                cv2.polylines(image, [np.round(points * 16).astype(np.int32)], False, COLOURS[method], 2,
                              cv2.LINE_AA, 4)
                for p in points:
                    cv2.circle(image, tuple(int(v) for v in np.round(p)), 4, COLOURS[method], -1, cv2.LINE_AA)
    x = margin
    for method, colour in COLOURS.items():
        y = image.shape[0] - 15
        cv2.line(image, (x, y - 4), (x + 30, y - 4), colour, 2, cv2.LINE_AA)
        cv2.putText(image, method, (x + 36, y), font, 0.5, black, 1, cv2.LINE_AA)
        x += 60 + cv2.getTextSize(method, font, 0.5, 1)[0][0]
    cv2.imwrite(str(path), image)


def summarise(rows: list[dict]) -> dict:
    """The tables' figures: per cell (burst set, exposure, sigma) the methods' and ablations' means, the best
    method of each metric; the cells ours does not win; per-burst wins; the methods' mean seconds."""
    cells, lost = [], []
    for source, sigma, bracketed in _conditions(rows):
        cell = _cell_rows(rows, source, sigma, bracketed)
        entry = {"source": source, "exposure": "bracketed" if bracketed else "constant", "sigma": sigma,
                 "n": len(cell), "ablations": {m: _mean(cell, m, "bad_pixel_rate") for m in ("ours", *ABLATIONS)}}
        for metric, scale in METRICS.items():
            means = {method: _mean(cell, method, metric) for method in METHODS}
            shown = {method: scale * value for method, value in means.items()}  # compared as the table shows them
            best = min(shown.values())
            entry[metric] = {"means": means, "best": [method for method, value in shown.items() if value == best]}
            if shown["ours"] > best:
                winner = min(shown, key=shown.get)
                lost.append({"metric": metric, "source": source, "exposure": entry["exposure"], "sigma": sigma,
                             "ours": means["ours"], "winner": winner, "winner_mean": means[winner]})
        cells.append(entry)
    lost.sort(key=lambda cell: list(METRICS).index(cell["metric"]))  # bad pixels first, then RMSE
    won = {m: sum(all(r["ours"][k] <= r[m][k] for k in METRICS) for r in rows) for m in METHODS if m != "ours"}
    generated = [r for r in rows if r["source"] == "generated"]
    times = {}
    for method in METHODS:
        stages = {k: float(np.mean([r[method]["stages_s"].get(k, 0.0) for r in generated]))
                  for k in generated[0][method]["stages_s"]}
        slowest = max(stages, key=stages.get)
        times[method] = {"seconds": _mean(generated, method, "seconds"), "slowest_stage": slowest,
                         "slowest_stage_s": stages[slowest]}
    return {"cells": cells, "lost": lost, "won": won, "times": times,
            "methods_minutes": sum(r[m]["seconds"] for r in rows for m in METHODS) / 60}


def main() -> None:
    parser = argument_parser(__doc__, "one scene at sigma 0.02 and the kitchen (a smoke run)")
    parser.add_argument("--cache", type=Path, default=CACHE, help=f"rows cache, JSON lines (default {CACHE})")
    parser.add_argument("--fresh", action="store_true", help="ignore the rows cached in --cache")
    parser.add_argument("--workers", type=int, default=2, help="bursts run at once, one thread each")
    args = parser.parse_args()
    cases = _cases(args.quick)
    cache = {}
    if args.cache.is_file() and not args.fresh:
        cache = {row["name"]: row for row in map(json.loads, args.cache.read_text().splitlines())}
    args.cache.parent.mkdir(parents=True, exist_ok=True)
    todo = [case for case in cases if _case_name(case) not in cache]
    with ProcessPoolExecutor(args.workers, initializer=_worker_init) as pool, args.cache.open("a") as log:
        for row in pool.map(run_case, todo):
            cache[row["name"]] = row
            log.write(json.dumps(row) + "\n")
            log.flush()
            print(row["name"], {m: round(100 * row[m]["bad_pixel_rate"], 1) for m in (*METHODS, *ABLATIONS)},
                  flush=True)
    rows = [cache[_case_name(case)] for case in cases]
    args.docs.mkdir(parents=True, exist_ok=True)
    plot(rows, args.docs / "paper.png")
    picture(PICTURE_CASE, args.docs / "paper_depths.png")
    results = {
        "run": run_info(__name__),
        "settings": {"scenes": sorted({r["seed"] for r in rows if r["source"] == "generated"}),
                     "sigmas": sorted({r["sigma"] for r in rows}), "methods": list(METHODS),
                     "ablations": list(ABLATIONS), "picture": _case_name(PICTURE_CASE), "workers": args.workers,
                     "plane_sweep": {"gradient_weight": GRADIENT_WEIGHT, "cost_window_px": COST_WINDOW_PX,
                                     "discard_share": DISCARD_SHARE, "refinement": {
                                         "data_weight": REFINEMENT.data_weight,
                                         "smoothness_weight": REFINEMENT.smoothness_weight,
                                         "colour_sigma": REFINEMENT.colour_sigma}}},
        "targets": {},  # the paper's comparison, no targets of its own
        "bursts": rows,
        "summary": summarise(rows),
    }
    report.write("paper", results, args.docs)
    lost = [f"{cell['metric']}, {cell['source']}, {cell['exposure']}, σ={cell['sigma']}"
            for cell in results["summary"]["lost"]]
    print("cells where ours is not best:", lost or "none")


if __name__ == "__main__":
    main()
