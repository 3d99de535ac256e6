"""How good must the residual-flow network be for the dmvs targets? The refinement with emulated networks.

On the generated bursts of docs/depth.md, each burst's cameras and propagated
depth come from the pipeline; then the dmvs refinement (depth.refine) runs with
the network replaced by an *emulated network* that knows the truth. Its target
is the *true-depth flow*: the flow that the true inverse depth, brought into the
reconstruction's gauge (median ratio), gives with the pipeline's own cameras:
the best any network could hand the refinement, whose cameras are fixed. Two
kinds of emulated network, given the predicted flow v' of a frame:

- *error e px*: the true-depth flow plus a smooth random error (Gaussian noise
  blurred over ``NOISE_BLUR_PX``, scaled to a mean end-point error of e),
  drawn afresh for every frame;
- *keeps a share k*: v' + (1 - k)(v_true - v'), a network that removes the
  share 1 - k of the predicted flow's error everywhere (k = 0.5 is issue 4's
  target of a 50 % lower end-point error).

An emulated network knows the truth even where the frames hold no trace of it,
and errs alike at every pixel (error e: unbiased and independent between frames;
keeps k: the same share everywhere), so what it reaches is a best case for a
network of that accuracy. Alongside, measured on the same
frames: how the shipped network moves the propagated flow (against the
true-depth flow, at the propagated depth's good and bad pixels), and whether
the frames' colours fit the true depth better than the propagated one at the
bad pixels (what a real network has to go by).

    python benchmarks/bench_refine_oracle.py    # writes docs/refine_oracle.md and docs/refine_oracle_results.json
"""

import argparse
import json
from dataclasses import replace
from datetime import date
from pathlib import Path

import cv2
import numpy as np
import torch

from bench_depth import BURSTS, TARGETS, error_row
from timing import machine_description

from burstdepth.evaluation import bad_pixel_mask
from burstdepth.geometry.flow_depth import flow_basis, flow_from_inverse_depth
from burstdepth.nets import input_from_numpy, load_default
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth
from burstdepth.depth.derotate import derotate
from burstdepth.depth.refine import RefineConfig, frame_baselines, refine, visiting_order
from burstdepth.synth import generate_burst

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
NOISE_BLUR_PX = 3.0  # standard deviation of the Gaussian that makes the emulated error smooth, px
ERRORS_PX = (0.05, 0.1, 0.2)
KEPT_SHARES = (0.5, 0.75)
EVIDENCE_BOXES_PX = (1, 5, 15)  # box sides of the colour residual in the robustness check of frames_evidence
SETTINGS = {  # name: the refinement's settings besides the network
    "4 frames, prior 8 px": RefineConfig(),
    "4 frames, prior 1 px": RefineConfig(prior_baseline_px=1.0),
    "all frames, prior 8 px": RefineConfig(max_frames=None),
    "all frames, prior 1 px": RefineConfig(max_frames=None, prior_baseline_px=1.0),
}


class EmulatedNetwork:
    """A stand-in for the residual-flow network that knows each frame's true-depth flow.

    refine() calls it once per frame, in the order ``frames``; the call returns the
    residual (1, 2, H, W) that takes the input's flow channels v' to
    ``v' + (1 - kept_share)(v_true - v') + noise``, with noise a smooth random
    field of mean end-point error ``error_px`` (fresh for every call).
    """

    def __init__(self, true_flows: dict[int, np.ndarray], frames: tuple[int, ...], error_px: float = 0.0,
                 kept_share: float = 0.0, seed: int = 0):
        self.true_flows, self.frames = true_flows, list(frames)
        self.error_px, self.kept_share = error_px, kept_share
        self.rng = np.random.default_rng(seed)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        predicted = x[0, 6:8].numpy().transpose(1, 2, 0)  # (H, W, 2) px
        residual = (1.0 - self.kept_share) * (self.true_flows[self.frames.pop(0)] - predicted)
        if self.error_px > 0:
            noise = self.rng.standard_normal(predicted.shape).astype(np.float32)
            noise = cv2.GaussianBlur(noise, (0, 0), NOISE_BLUR_PX)
            noise /= noise.std(axis=(0, 1))  # unit standard deviation per axis
            residual = residual + noise * np.float32(self.error_px / np.sqrt(np.pi / 2))  # mean |noise| = error_px
        return torch.from_numpy(np.ascontiguousarray(residual.transpose(2, 0, 1)))[None]


def network_errors(network, derotated, K, initial, true_flows, frames, bad, inner) -> dict:
    """How the shipped network moves the propagated flow, against the true-depth flow, mean over ``frames``.

    Over the pixels of ``inner`` (H, W) bool, split by ``bad`` (H, W) bool (the propagated depth's bad pixels):
    the mean end-point error (px) of the propagated flow and of the network's refined flow, and at the bad pixels
    the share of the needed correction along a_i that the network makes (the least-squares slope of its correction
    on the needed one; 1 for a perfect network, 0 for one that changes nothing). The propagated flow and the
    true-depth flow both lie along a_i (same cameras), so its error is all along a_i.
    """
    masks = {"good": inner & ~bad, "bad": inner & bad}
    sums = {f"{name}_{part}": 0.0 for name in ("initial", "network") for part in masks} | {"slope_bad": 0.0}
    reference = derotated.images[derotated.reference]
    for frame in frames:
        translation = derotated.translations[frame]
        predicted = flow_from_inverse_depth(initial, K, translation)
        residual = network(input_from_numpy(reference, derotated.images[frame], predicted))[0].float().numpy()
        refined = predicted + residual.transpose(1, 2, 0)
        for part, mask in masks.items():
            for name, flow in (("initial", predicted), ("network", refined)):
                sums[f"{name}_{part}"] += float(np.linalg.norm(flow - true_flows[frame], axis=-1)[mask].mean())
        a = flow_basis(K, translation, initial.shape)
        direction = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
        needed = np.einsum("hwk,hwk->hw", true_flows[frame] - predicted, direction)[masks["bad"]]
        made = np.einsum("hwk,hwk->hw", refined - predicted, direction)[masks["bad"]]
        sums["slope_bad"] += float((needed * made).sum() / max((needed**2).sum(), 1e-12))
    return {name: total / len(frames) for name, total in sums.items()}


def colour_residuals(derotated, K, inverse_depth: np.ndarray, frames) -> np.ndarray:
    """(len(frames), H, W) float32 squared colour residual per frame, summed over the channels: each frame warped
    onto the reference by the flow of ``inverse_depth`` (H, W), after its exposure gain (the median ratio of the
    unclipped samples on a 4 px grid)."""
    reference = derotated.images[derotated.reference]
    height, width = inverse_depth.shape
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    residuals = np.empty((len(frames), height, width), np.float32)
    for index, frame in enumerate(frames):
        flow = flow_from_inverse_depth(inverse_depth, K, derotated.translations[frame])
        warped = cv2.remap(derotated.images[frame], xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        ref, sample = reference[::4, ::4], warped[::4, ::4]
        unclipped = (ref > 0.02) & (ref < 0.98) & (sample > 0.02) & (sample < 0.98)
        gain = np.median(ref[unclipped] / sample[unclipped]) if unclipped.sum() > 64 else 1.0
        residuals[index] = ((reference - gain * warped) ** 2).sum(axis=-1)
    return residuals


def _boxed(residuals: np.ndarray, box_px: int, mask: np.ndarray) -> np.ndarray:
    """(F, N): each frame's residual (F, H, W) box-filtered over box_px, at the N pixels of ``mask`` (H, W)."""
    return np.stack([(cv2.blur(residual, (box_px, box_px)) if box_px > 1 else residual)[mask]
                     for residual in residuals])


def frames_evidence(derotated, K, initial, true_inverse_depth, mask, four: tuple[int, ...]) -> dict:
    """Whether the frames' colours fit the true depth better than the propagated one at the pixels of ``mask``
    (H, W) bool: the propagated depth's bad pixels away from the border.

    For the frames ``four`` and for all the frames, with colour_residuals over a 5 px box summed over the frames:
    the share of those pixels where the truth's sum is lower, and lower by 5 % ((ours - true) / (ours + true) >
    0.025); and the share of all the image's pixels that are such pixels where it is not lower
    (``not_better_share``). For all the frames, ``least_not_better_share``: the least such share over the costs of
    a robustness check (boxes of EVIDENCE_BOXES_PX; the sum over the frames, or per pixel over the better half of
    them, which leaves out the frames where the pixel is occluded).
    """
    others = [i for i in range(len(derotated.images)) if i != derotated.reference]
    ours = colour_residuals(derotated, K, initial, others)
    true = colour_residuals(derotated, K, true_inverse_depth, others)
    rows = {"4 frames": [others.index(frame) for frame in four], "all frames": slice(None)}
    evidence = {}
    for name, selected in rows.items():
        fit_ours = _boxed(ours[selected], 5, mask).sum(axis=0)
        fit_true = _boxed(true[selected], 5, mask).sum(axis=0)
        relative = (fit_ours - fit_true) / np.maximum(fit_ours + fit_true, 1e-12)
        evidence[name] = {"better": float(np.mean(relative > 0)), "better_by_5": float(np.mean(relative > 0.025)),
                          "not_better_share": float(np.sum(relative <= 0) / mask.size)}
    half = len(others) // 2
    shares = []
    for box in EVIDENCE_BOXES_PX:
        boxed_ours, boxed_true = _boxed(ours, box, mask), _boxed(true, box, mask)
        better_half_ours, better_half_true = (np.sort(fit, axis=0)[:half].sum(axis=0)
                                              for fit in (boxed_ours, boxed_true))
        for fit_ours, fit_true in ((boxed_ours.sum(axis=0), boxed_true.sum(axis=0)),
                                   (better_half_ours, better_half_true)):
            shares.append(float(np.sum(fit_true >= fit_ours) / mask.size))
    evidence["all frames"]["least_not_better_share"] = min(shares)
    return evidence


def evaluate_burst(seed: int, sigma: float, bracketed: bool, network) -> dict:
    """Every measurement of this benchmark on one generated burst: a row of the report."""
    synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
    burst, truth = synthetic.to_burst(), synthetic.depth
    result = estimate_depth(burst, PipelineConfig(), "dmvs", predictor=network)
    initial = result.initial.inverse_depth
    derotated = derotate(replace(burst.as_float(), K=result.motion.K), result.motion.reconstruction)
    K = result.motion.K
    gauge = float(np.median(initial * truth))  # the reconstruction's scale: median ratio of w to 1 / z_true
    true_inverse_depth = (gauge / truth).astype(np.float32)
    true_flows = {i: flow_from_inverse_depth(true_inverse_depth, K, derotated.translations[i])
                  for i in range(burst.n_frames) if i != derotated.reference}
    row = {"name": f"{'bracketed' if bracketed else 'constant'} σ={sigma} seed {seed}",
           "propagation": error_row(initial, truth), "dmvs": error_row(result.inverse_depth, truth)}
    baselines = frame_baselines(derotated, K, initial)
    row["largest_baselines_px"] = sorted(baselines)[-4:]
    four = visiting_order(baselines, derotated.reference, RefineConfig())
    bad = bad_pixel_mask(depth_from_inverse_depth(initial), truth)
    border = RefineConfig().border_px  # where the frames give the refinement nothing
    inner = np.zeros(bad.shape, bool)
    inner[border:-border, border:-border] = True
    row["network_epe"] = network_errors(network, derotated, K, initial, true_flows, four, bad, inner)
    row["evidence"] = frames_evidence(derotated, K, initial, true_inverse_depth, bad & inner, four)
    emulations = {"perfect": {}} | {f"error {e} px": {"error_px": e} for e in ERRORS_PX} | {
        f"keeps {k:.0%}": {"kept_share": k} for k in KEPT_SHARES}
    for setting, config in SETTINGS.items():
        order = visiting_order(baselines, derotated.reference, config)
        if setting != "4 frames, prior 8 px":  # that one is the pipeline's dmvs, above
            row[f"the shipped network | {setting}"] = error_row(
                refine(derotated, K, initial, network, config).inverse_depth, truth)
        for name, emulation in emulations.items():
            if name == "perfect" and setting != "4 frames, prior 1 px":
                continue  # one sanity row: with no error at all the depth is the truth's, up to the cameras
            emulated = EmulatedNetwork(true_flows, order, seed=seed, **emulation)
            refined = refine(derotated, K, initial, emulated, config)
            row[f"{name} | {setting}"] = error_row(refined.inverse_depth, truth)
    print(json.dumps(row), flush=True)
    return row


def write_report(rows: list[dict], docs: Path, command: str) -> None:
    columns = [key for key in rows[0] if " | " in key]
    lines = [
        "# How good must the network be? The refinement with emulated networks",
        "",
        f"{date.today().isoformat()}, {machine_description()}. Reproduce with `{command}`.",
        "",
        "The generated bursts of docs/depth.md (28 frames, 640x480), the pipeline's cameras and propagated depth; "
        "then the dmvs refinement with the network replaced by an emulated one that knows the *true-depth flow* "
        "(the true inverse depth in the reconstruction's gauge, through the pipeline's own cameras). "
        f"*error e px*: the true-depth flow plus a smooth random error (noise blurred over {NOISE_BLUR_PX:g} px) of "
        "mean end-point error e, fresh for every frame. *keeps k*: the predicted flow's error times k (a network "
        "that removes the share 1 - k of it; keeps 50 % is issue 4's target). *prior*: RefineConfig.prior_baseline_px "
        "(the propagated depth weighs like a frame of that baseline; 8 px is the default). Bad pixels as in "
        "docs/depth.md "
        "(the paper's metric). An emulated network knows the truth even where the frames hold no trace of it, and errs "
        "alike at every pixel: what it reaches is a best case for a network of that accuracy (the last table shows "
        "what the frames hold). The module docstring of `benchmarks/bench_refine_oracle.py` has the details.",
        "",
        "## The shipped network on these frames",
        "",
        "The 4 frames the refinement uses (largest baseline), at least 16 px from the border: mean end-point error "
        "against the true-depth flow of the propagated flow and of the network's refined flow (one pass, from the "
        "propagated depth), at the propagated depth's good and bad pixels; *correction made*: the share of the needed "
        "correction along a_i that the network makes at the bad pixels (1: all of it).",
        "",
        "| burst | largest baselines px | good pixels: propagated / network px | bad pixels: propagated / network px "
        "| correction made at bad pixels |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        epe = row["network_epe"]
        lines.append(f"| {row['name']} | {', '.join(f'{b:.2f}' for b in row['largest_baselines_px'])} | "
                     f"{epe['initial_good']:.3f} / {epe['network_good']:.3f} | "
                     f"{epe['initial_bad']:.3f} / {epe['network_bad']:.3f} | {epe['slope_bad']:.2f} |")
    mean = {key: np.mean([row["network_epe"][key] for row in rows]) for key in rows[0]["network_epe"]}
    lines += [
        "",
        f"Mean: at good pixels {mean['initial_good']:.3f} px propagated, {mean['network_good']:.3f} px after the "
        f"network; at bad pixels {mean['initial_bad']:.3f} -> {mean['network_bad']:.3f} px, "
        f"{mean['slope_bad']:.0%} of the needed correction made.",
        "",
        "## Bad pixels with emulated networks",
        "",
        "| emulated network | settings | " + " | ".join(row["name"] for row in rows) + " | median | worst |",
        "|---|---|" + "---|" * (len(rows) + 2),
    ]

    meeting = []

    def add(label: str, setting: str, values: list[float]) -> None:
        if np.median(values) <= TARGETS["bad_median"] and max(values) <= TARGETS["bad_worst"]:
            meeting.append(f"{label} ({setting})")
        lines.append(f"| {label} | {setting} | " + " | ".join(f"{100 * v:.1f}" for v in values)
                     + f" | {100 * np.median(values):.1f} | {100 * max(values):.1f} |")

    add("none (propagation)", "–", [row["propagation"]["bad_pixel_rate"] for row in rows])
    add("the shipped network (dmvs)", "4 frames, prior 8 px", [row["dmvs"]["bad_pixel_rate"] for row in rows])
    for column in columns:
        name, setting = column.split(" | ")
        add(name, setting, [row[column]["bad_pixel_rate"] for row in rows])
    lines += [
        "",
        f"Targets (issue 5): median ≤ {100 * TARGETS['bad_median']:.1f} %, "
        f"worst ≤ {100 * TARGETS['bad_worst']:.0f} %. Meeting both: {'; '.join(meeting) or 'none'}.",
        "",
        "## What the frames say at the bad pixels",
        "",
        "At the propagated depth's bad pixels (at least 16 px from the border): the share where the frames' colours "
        "fit the true depth better than the propagated one: the squared colour residual after warping each frame "
        "onto the reference (after its exposure gain), box-filtered over 5 px and summed over the frames, lower at "
        "the truth, and lower by 5 % or more. An emulated network knows the truth; a real one has only these colours.",
        "",
        "*no better*: the share of all the image's pixels that are bad and where the colours of all the frames fit "
        "the truth no better than the propagated depth: there a refinement that reads the depth from these colours "
        "has nothing to go on. *least*: the least such share over the costs of a robustness check (boxes of "
        f"{', '.join(map(str, EVIDENCE_BOXES_PX))} px; the sum over the frames, or per pixel over the better half "
        "of them, which leaves out the frames where the pixel is occluded). Where the colours are flat, noise "
        "decides either way, so some of the *better* pixels are chance.",
        "",
        "| burst | propagation bad % | 4 frames: better / by 5 % | all frames: better / by 5 % "
        "| no better % (least) |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        four, every = row["evidence"]["4 frames"], row["evidence"]["all frames"]
        lines.append(f"| {row['name']} | {100 * row['propagation']['bad_pixel_rate']:.1f} | "
                     f"{100 * four['better']:.0f} / "
                     f"{100 * four['better_by_5']:.0f} % | {100 * every['better']:.0f} / "
                     f"{100 * every['better_by_5']:.0f} % | {100 * every['not_better_share']:.1f} "
                     f"({100 * every['least_not_better_share']:.1f}) |")
    hardest = max(rows, key=lambda row: row["evidence"]["all frames"]["least_not_better_share"])
    least = hardest["evidence"]["all frames"]["least_not_better_share"]
    verdict = "above" if least > TARGETS["bad_worst"] else "within"
    lines += ["", f"On {hardest['name']}, {100 * least:.1f} % of the image (the least over the costs tried) is bad "
              "pixels where the colours of all the frames fit the true depth no better than the propagated one: "
              f"{verdict} the worst-burst target of {100 * TARGETS['bad_worst']:.0f} %. A refinement that reads the "
              "depth from these colours has no reason to move those pixels to the truth.", ""]
    (docs / "refine_oracle.md").write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--quick", action="store_true", help="two bursts (a smoke run)")
    args = parser.parse_args()
    args.docs.mkdir(parents=True, exist_ok=True)
    network = load_default()
    rows = [evaluate_burst(*burst, network) for burst in (BURSTS[:2] if args.quick else BURSTS)]
    (args.docs / "refine_oracle_results.json").write_text(json.dumps(rows, indent=2))
    write_report(rows, args.docs, "python benchmarks/bench_refine_oracle.py" + (" --quick" if args.quick else ""))


if __name__ == "__main__":
    main()
