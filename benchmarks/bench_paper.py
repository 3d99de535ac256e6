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
``burstdepth.synth.simulate_capture``, the Kinect depth as the truth), each at
signal-dependent noise sigma 0, 0.02, 0.05, with constant and bracketed
exposure. The ablations change one thing of ours: the paper's constant-vector
transform, the paper's capture order, the weights without fine-tuning.

Each burst runs in its own worker, two at once, one thread each: the seconds
are single-threaded. Rows are cached in out/bench_paper_rows.jsonl, so an
interrupted run resumes (``--fresh`` starts over).

    python benchmarks/bench_paper.py     # writes docs/results.md, docs/results.png, docs/results.json
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before NumPy loads its BLAS: one thread per worker

import argparse
import json
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import date
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
CACHE = ROOT / "out" / "bench_paper_rows.jsonl"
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
    import torch

    torch.set_num_threads(1)


def method_config(method: str, labels: int | None, scale: float | None, bracketed: bool):
    """The PipelineConfig of one METHODS entry: equalised input for the baselines on brackets, the sweep's setting."""
    from burstdepth.pipeline import PipelineConfig
    from burstdepth.depth.baselines.plane_sweep import PlaneSweepConfig

    sweep = PlaneSweepConfig() if labels is None else PlaneSweepConfig(labels=labels, scale=scale)
    return PipelineConfig(equalize_input=bracketed and method != "dmvs", plane_sweep=sweep)


def run_case(case) -> dict:
    """Errors and seconds of every method and ablation on one burst."""
    from bench_depth import PRETRAINED, kitchen_burst
    from burstdepth.evaluation import depth_errors
    from burstdepth.nets import load_weights
    from burstdepth.nets.loading import SHIPPED_WEIGHTS
    from burstdepth.outputs import depth_from_inverse_depth
    from burstdepth.pipeline import estimate_depth
    from burstdepth.depth.derotate import derotate
    from burstdepth.depth.refine import RefineConfig, refine
    from burstdepth.synth import generate_burst

    source, seed, sigma, bracketed = case
    if source == "generated":
        synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
        burst, truth, valid = synthetic.to_burst(), synthetic.depth, None
    else:
        burst, truth, valid = kitchen_burst(sigma, bracketed)

    def errors(inverse_depth: np.ndarray) -> dict:
        measured = depth_errors(depth_from_inverse_depth(np.where(inverse_depth > 0, inverse_depth, 0.0)), truth, valid)
        return {"bad_pixel_rate": measured.bad_pixel_rate, "rmse": measured.rmse}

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
    from burstdepth.outputs import inverse_depth_preview
    from burstdepth.pipeline import estimate_depth
    from burstdepth.synth import generate_burst

    _, seed, sigma, bracketed = case
    synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
    burst, true_w = synthetic.to_burst(), 1.0 / synthetic.depth
    low, high = np.percentile(true_w, [2, 98])

    def tile(w):
        return inverse_depth_preview(np.clip(w, low, high), np.ones(w.shape, bool))

    tiles = [cv2.cvtColor(np.round(255 * burst.images[0]).astype(np.uint8), cv2.COLOR_RGB2BGR), tile(true_w)]
    for method, labels, scale in METHODS.values():
        w = estimate_depth(burst, method_config(method, labels, scale, bracketed), method).inverse_depth
        known = w > 0
        tiles.append(tile(w * np.median(true_w[known] / w[known])))
    cv2.imwrite(str(path), np.hstack([cv2.resize(t, (320, 240), interpolation=cv2.INTER_AREA) for t in tiles]))


def _mean(rows: list[dict], method: str, metric: str) -> float:
    return float(np.mean([row[method][metric] for row in rows]))


def _cell_rows(rows, source, sigma, bracketed):
    return [r for r in rows if r["source"] == source and r["sigma"] == sigma and r["bracketed"] == bracketed]


def _conditions(rows):
    """(source, sigma, bracketed) of the table's cells, in order."""
    return [(source, sigma, bracketed) for source in ("generated", "kitchen") for bracketed in (False, True)
            for sigma in SIGMAS if _cell_rows(rows, source, sigma, bracketed)]


def _results_table(rows: list[dict], metric: str, scale: float, digits: int) -> tuple[list[str], list[str]]:
    """Markdown table of the mean ``metric`` per condition and method (best in bold); the cells ours does not win."""
    lines = ["| burst set | exposure | σ | n | " + " | ".join(METHODS) + " |",
             "|---|---|---|---|" + "---|" * len(METHODS)]
    lost = []
    for source, sigma, bracketed in _conditions(rows):
        cell = _cell_rows(rows, source, sigma, bracketed)
        means = {method: scale * _mean(cell, method, metric) for method in METHODS}
        best = min(means.values())
        values = [f"**{v:.{digits}f}**" if v == best else f"{v:.{digits}f}" for v in means.values()]
        exposure = "bracketed" if bracketed else "constant"
        lines.append(f"| {source} | {exposure} | {sigma} | {len(cell)} | " + " | ".join(values) + " |")
        if means["ours"] > best:
            winner = min(means, key=means.get)
            lost.append(f"{source}, {exposure}, σ={sigma}: ours {means['ours']:.{digits}f}, "
                        f"{winner} {best:.{digits}f}")
    return lines, lost


def plot(rows: list[dict], path: Path) -> None:
    """Bad-pixel rate and RMSE against sigma, one line per method, constant and bracketed (generated bursts)."""
    from plotting import nice_ticks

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


def write_report(rows: list[dict], docs: Path, command: str) -> list[str]:
    """docs/results.md; returns the cells ours does not win (both metrics)."""
    bad_lines, bad_lost = _results_table(rows, "bad_pixel_rate", 100.0, 1)
    rmse_lines, rmse_lost = _results_table(rows, "rmse", 1.0, 3)
    won = {m: sum(all(r["ours"][k] <= r[m][k] for k in ("bad_pixel_rate", "rmse")) for r in rows)
           for m in METHODS if m != "ours"}
    ablation_lines = ["| burst set | exposure | σ | ours | " + " | ".join(ABLATIONS) + " |",
                      "|---|---|---|---|" + "---|" * len(ABLATIONS)]
    for source, sigma, bracketed in _conditions(rows):
        cell = _cell_rows(rows, source, sigma, bracketed)
        values = [f"{100 * _mean(cell, m, 'bad_pixel_rate'):.1f}" for m in ("ours", *ABLATIONS)]
        ablation_lines.append(f"| {source} | {'bracketed' if bracketed else 'constant'} | {sigma} | "
                              + " | ".join(values) + " |")
    time_lines = ["| method | mean s per burst (generated) | slowest stage (mean s) |", "|---|---|---|"]
    generated = [r for r in rows if r["source"] == "generated"]
    for method in METHODS:
        stages = {k: np.mean([r[method]["stages_s"].get(k, 0.0) for r in generated])
                  for k in generated[0][method]["stages_s"]}
        slowest = max(stages, key=stages.get)
        time_lines.append(f"| {method} | {_mean(generated, method, 'seconds'):.1f} | {slowest} {stages[slowest]:.1f} |")
    lost = [f"bad pixels, {c}" for c in bad_lost] + [f"RMSE, {c}" for c in rmse_lost]
    lines = [
        "# Results: the paper's evaluation, reproduced",
        "",
        f"{date.today().isoformat()}, {platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}. "
        f"Reproduce with `{command}`; the methods' seconds summed over all bursts come to "
        f"{sum(r[m]['seconds'] for r in rows for m in METHODS) / 60:.0f} min here (the ablations add to that; two "
        "bursts run at a time).",
        "",
        "Protocol (paper Sec. 3.1): 28-frame 640x480 generated bursts (10 scenes, `burstdepth.synth`, seeds "
        f"{SCENES[0]}–{SCENES[-1]}) and the 14 real 7-Scenes kitchen frames re-exposed with simulated noise and "
        "bracketing (Kinect depth as the truth; pixels without Kinect depth are left out), at signal-dependent noise "
        "σ ∈ {0, 0.02, 0.05}, constant exposure and bracketed (7 levels, ±1.5 EV). Bad pixels: |s z − z_true| above "
        "10 % of the maximum true depth after the median scale s; RMSE in the truth's units (generated depths 1–4, "
        "kitchen metres). Means over the bursts of each cell; the best of each row in bold.",
        "",
        "Methods: **ours** = `burstdepth run --method dmvs` (shipped weights); **propagation** = `--method "
        "propagation` (the Im et al. 2015 baseline, here with this project's triangulated grid samples and "
        "constants, i.e. stronger than the paper's version); **plane sweep** = `--method planesweep` (the Ha et al. "
        "2016 baseline, `burstdepth/depth/baselines/plane_sweep.py`) with its code's default 64 labels at scale 0.5 and its "
        "paper's 256 labels at full scale. **On bracketed bursts both baselines get histogram-equalised frames** "
        "(`--equalize-input`), as the paper fed them; ours gets the frames as captured.",
        "",
        "The plane sweep follows the DfUSMC code (cost = RGB variance over all frames + 3 × gradient variance, 3×3 "
        "box filter, winner takes all, the 10 % least confident pixels by its `1 − Σ Var/Mean` confidence "
        "removed, an edge-aware refinement). Where it differs, it is to keep it as good as its description allows: "
        "the planes span the tracks' inverse-depth range (±10 %) instead of infinity to 1.1 × the nearest track, "
        "samples outside a frame take its border's value instead of black, and the refinement is this project's "
        "colour-guided solve in a smoothing setting (data weight 0.1, smoothness 10, colour scale 0.1; the best of "
        "five settings on a burst outside this benchmark) in place of Yang's tree filter.",
        "",
        "## Bad-pixel rate (%)",
        "",
        *bad_lines,
        "",
        "## RMSE",
        "",
        *rmse_lines,
        "",
        "![bad pixels and RMSE against the noise level](results.png)",
        "",
        "Generated bursts: mean bad-pixel rate and RMSE against σ (the paper's Fig. 6), constant exposure (left) "
        "and bracketed (right).",
        "",
        "![depth maps of one burst](results_depths.png)",
        "",
        f"{_case_name(PICTURE_CASE)}: reference, true inverse depth, then " + ", ".join(METHODS)
        + " (each scale-aligned to the truth by its median ratio; one colour scale).",
        "",
        "## Where ours is not best",
        "",
        *([f"- {c}" for c in lost] or ["- nowhere: ours has the lowest mean bad-pixel rate and RMSE in every cell."]),
        "",
        f"Per burst ({len(rows)} bursts), ours is at least as good on both metrics as "
        + ", ".join(f"{m} on {n}" for m, n in won.items()) + ".",
        "",
        "## Ablations of ours (bad-pixel rate %, mean)",
        "",
        "Each column changes one thing of ours on the same cameras and initial depth: the paper's constant-vector "
        "flow–depth transform, the paper's capture order (pass the flow on, keep the last frame), the weights "
        "before any fine-tuning.",
        "",
        *ablation_lines,
        "",
        "## Wall time",
        "",
        "Seconds per 28-frame VGA burst including structure from small motion, one thread per burst (two bursts ran "
        "at once on the two cores, and other work shared the machine at times: indicative, not a timing benchmark; "
        "`burstdepth run` itself uses both cores, see docs/depth.md).",
        "",
        *time_lines,
        "",
    ]
    (docs / "results.md").write_text("\n".join(lines))
    return lost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--quick", action="store_true", help="one scene at sigma 0.02 and the kitchen (a smoke run)")
    parser.add_argument("--fresh", action="store_true", help=f"ignore the rows cached in {CACHE}")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    cases = _cases(args.quick)
    cache = {}
    if CACHE.is_file() and not args.fresh:
        cache = {row["name"]: row for row in map(json.loads, CACHE.read_text().splitlines())}
    CACHE.parent.mkdir(parents=True, exist_ok=True)
    todo = [case for case in cases if _case_name(case) not in cache]
    with ProcessPoolExecutor(args.workers, initializer=_worker_init) as pool, CACHE.open("a") as log:
        for row in pool.map(run_case, todo):
            cache[row["name"]] = row
            log.write(json.dumps(row) + "\n")
            log.flush()
            print(row["name"], {m: round(100 * row[m]["bad_pixel_rate"], 1) for m in (*METHODS, *ABLATIONS)},
                  flush=True)
    rows = [cache[_case_name(case)] for case in cases]
    args.docs.mkdir(parents=True, exist_ok=True)
    (args.docs / "results.json").write_text(json.dumps(rows, indent=1))
    plot(rows, args.docs / "results.png")
    picture(PICTURE_CASE, args.docs / "results_depths.png")
    command = "python benchmarks/bench_paper.py" + (" --quick" if args.quick else "")
    lost = write_report(rows, args.docs, command)
    print("cells where ours is not best:", lost or "none")


if __name__ == "__main__":
    main()
