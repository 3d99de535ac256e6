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

    python -m benchmarks.bench_refine_oracle    # writes docs/refine_oracle.md and docs/refine_oracle_results.json
"""

import json
from dataclasses import replace

import cv2
import numpy as np
import torch

from burstdepth.depth.derotate import derotate
from burstdepth.depth.refine import BORDER_PX, RefineConfig, frame_baselines, refine, visiting_order
from burstdepth.evaluation import bad_pixel_mask
from burstdepth.geometry.flow_depth import flow_basis, flow_from_inverse_depth
from burstdepth.nets import input_from_numpy, load_default
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth

from . import report
from .common import DEPTH_BURSTS, TARGETS, GeneratedBurst, argument_parser, error_row, run_info

NOISE_BLUR_PX = 3.0  # standard deviation of the Gaussian that makes the emulated error smooth, px
ERRORS_PX = (0.05, 0.1, 0.2)
KEPT_SHARES = (0.5, 0.75)
EVIDENCE_BOX_PX = 5  # box side of the colour residual in frames_evidence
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

    For the frames ``four`` and for all the frames, with colour_residuals over an EVIDENCE_BOX_PX box summed over the
    frames:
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
        fit_ours = _boxed(ours[selected], EVIDENCE_BOX_PX, mask).sum(axis=0)
        fit_true = _boxed(true[selected], EVIDENCE_BOX_PX, mask).sum(axis=0)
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


def evaluate_burst(spec: GeneratedBurst, network) -> dict:
    """Every measurement of this benchmark on one generated burst: a row of the report."""
    synthetic = spec.generate()
    burst, truth = synthetic.to_burst(), synthetic.depth
    result = estimate_depth(burst, PipelineConfig(), "dmvs", predictor=network)
    initial = result.initial.inverse_depth
    derotated = derotate(replace(burst.as_float(), K=result.motion.K), result.motion.reconstruction)
    K = result.motion.K
    gauge = float(np.median(initial * truth))  # the reconstruction's scale: median ratio of w to 1 / z_true
    true_inverse_depth = (gauge / truth).astype(np.float32)
    true_flows = {i: flow_from_inverse_depth(true_inverse_depth, K, derotated.translations[i])
                  for i in range(burst.n_frames) if i != derotated.reference}
    row = {"name": spec.name,
           "propagation": error_row(initial, truth), "dmvs": error_row(result.inverse_depth, truth)}
    baselines = frame_baselines(derotated, K, initial)
    row["largest_baselines_px"] = sorted(baselines)[-4:]
    four = visiting_order(baselines, derotated.reference, RefineConfig())
    bad = bad_pixel_mask(depth_from_inverse_depth(initial), truth)
    inner = np.zeros(bad.shape, bool)  # away from the border, where the frames give the refinement nothing
    inner[BORDER_PX:-BORDER_PX, BORDER_PX:-BORDER_PX] = True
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
            emulated = EmulatedNetwork(true_flows, order, seed=spec.seed, **emulation)
            refined = refine(derotated, K, initial, emulated, config)
            row[f"{name} | {setting}"] = error_row(refined.inverse_depth, truth)
    print(json.dumps(row), flush=True)
    return row


def summarise(rows: list[dict], targets: dict) -> dict:
    """The figures the report derives from the bursts' rows: the shipped network's mean end-point errors, each
    network's median and worst bad pixels and whether they meet ``targets``, and the burst whose colours leave
    the most bad pixels unexplained."""
    networks = [("none (propagation)", "–", "propagation"),
                ("the shipped network (dmvs)", "4 frames, prior 8 px", "dmvs")]  # (network, settings, row key)
    networks += [(*key.split(" | "), key) for key in rows[0] if " | " in key]
    emulations = []
    for name, setting, key in networks:
        values = [row[key]["bad_pixel_rate"] for row in rows]
        median, worst = float(np.median(values)), max(values)
        emulations.append({"network": name, "setting": setting, "key": key, "median": median, "worst": worst,
                           "meets": bool(median <= targets["bad_median"] and worst <= targets["bad_worst"])})
    hardest = max(rows, key=lambda row: row["evidence"]["all frames"]["least_not_better_share"])
    least = hardest["evidence"]["all frames"]["least_not_better_share"]
    return {"network_epe_mean": {key: float(np.mean([row["network_epe"][key] for row in rows]))
                                 for key in rows[0]["network_epe"]},
            "emulations": emulations,
            "hardest": {"name": hardest["name"], "least_not_better_share": least,
                        "above_worst_target": bool(least > targets["bad_worst"])}}


def main() -> None:
    args = argument_parser(__doc__, "two bursts (a smoke run)").parse_args()
    network = load_default()
    rows = [evaluate_burst(spec, network) for spec in (DEPTH_BURSTS[:2] if args.quick else DEPTH_BURSTS)]
    targets = {name: TARGETS["depth"][name] for name in ("bad_median", "bad_worst")}  # the generated bursts'
    default = RefineConfig()
    results = {
        "run": run_info(__name__),
        "settings": {"noise_blur_px": NOISE_BLUR_PX, "evidence_box_px": EVIDENCE_BOX_PX,
                     "evidence_boxes_px": list(EVIDENCE_BOXES_PX), "border_px": BORDER_PX,
                     "refine_frames": default.max_frames, "prior_baseline_px": default.prior_baseline_px},
        "targets": targets,
        "bursts": rows,
        "summary": summarise(rows, targets),
    }
    report.write("refine_oracle", results, args.docs)


if __name__ == "__main__":
    main()
