"""Dense initial depth on generated bursts: the flow-depth transform, de-rotation and propagation.

For each generated burst (28 frames, 640x480; the bursts of bench_sfsm.py):
structure from small motion once, then the propagated depth nine ways

- ``samples``: tracks + triangulated grid samples, the default constants and weighted median
  (what ``--method propagation`` does);
- ``no median``: the same points, propagated without the colour-guided weighted median afterwards;
- ``all points kept``: the same points without dropping those that the propagation of the others contradicts;
- ``centred windows``: the same samples without re-following those beside depth steps with shifted windows;
- ``no offset``: the same samples fitted without their reference offset;
- ``isotropic fit``: the same samples fitted without the structure-tensor weighting and its tests;
- ``edge samples kept``: the same samples without dropping those beside depth edges;
- ``tracks``: the bundle-adjusted tracks alone, the default constants;
- ``paper``: the tracks alone with the paper's constants c1 = 1, c2 = 10, sigma_c = 0.2, no median.

A diagnosis of the samples' errors against the truth (an oracle, not a method):
the share of samples off by more than 10 % in inverse depth, how many of those
lie near a true depth edge (within half a KLT window and a pixel), and the
propagated depth with those wrong samples replaced by their true inverse
depths: the ones near edges, the others, all of them. Then what the frames say
at the propagated depth's bad pixels: the frames that the refinement uses,
warped onto the reference by the flow of our depth and by that of the true
depth, and how often the truth matches the reference clearly better.

Depth errors follow the paper: bad pixels are those with |s z - z_true| above
10 % of the maximum true depth, s the median ratio (burstdepth.evaluation).
The flow-depth transform is checked against the generator's exact
correspondences with the true depth and poses: the exact form and the paper's
constant-vector form. Times are wall-clock medians of ``--repeats`` runs.

    python benchmarks/bench_init_depth.py      # writes docs/init_depth.md, docs/init_depth_results.json, docs/init_depth.png
"""

import argparse
import json
from datetime import date
from pathlib import Path

import cv2
import numpy as np

from timing import machine_description, median_time

from burstdepth.evaluation import bad_pixel_mask, depth_errors
from burstdepth.geometry.camera import pixel_rays, project
from burstdepth.geometry.flow_depth import derotated_translation, flow_from_inverse_depth
from burstdepth.outputs import depth_from_inverse_depth, inverse_depth_preview
from burstdepth.pipeline import structure_from_small_motion
from burstdepth.depth.derotate import derotate
from burstdepth.depth.initial import (InitialDepthConfig, PropagationConfig, SampleConfig, dense_inverse_depth,
                                          propagate, sparse_points)
from burstdepth.depth.median_filter import MedianConfig, weighted_median
from burstdepth.depth.refine import RefineConfig, _photometric_residual, frame_baselines, visiting_order
from burstdepth.synth import generate_burst, project_reference_points

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
BURSTS = [(seed, 0.02, True) for seed in (0, 1, 2)] + [(seed, 0.05, True) for seed in (3, 4, 5)] + [
    (seed, 0.02, False) for seed in (6, 7, 8)
]
VARIANTS = {
    "samples": InitialDepthConfig(),
    "no median": InitialDepthConfig(median=MedianConfig(iterations=0)),
    "all points kept": InitialDepthConfig(max_disagreement=0.0),
    "centred windows": InitialDepthConfig(samples=SampleConfig(shifted_windows=False)),
    "no offset": InitialDepthConfig(samples=SampleConfig(reference_offset=False)),
    "isotropic fit": InitialDepthConfig(samples=SampleConfig(structure_weighting=False, max_relative_error=0.0)),
    "edge samples kept": InitialDepthConfig(samples=SampleConfig(edge_radius_px=0.0)),
    "tracks": InitialDepthConfig(use_samples=False),
    "paper": InitialDepthConfig(use_samples=False, propagation=PropagationConfig.paper(),
                                median=MedianConfig(iterations=0)),
}
DEFAULT = PropagationConfig()
MEDIAN = MedianConfig()
TARGETS = {"bad_pixel_median": 0.10, "propagate_s": 0.5, "derotate_s": 0.2}
WRONG_SAMPLE = 0.1  # a sample is wrong when its inverse depth is off by more than this share (after the median scale)
DEPTH_EDGE = 0.05  # neighbouring pixels whose true inverse depths differ by more than this share straddle an edge
CLEARLY_BETTER = 0.9  # the true depth matches clearly better where its residual is below this share of ours
STEP_DISTANCE_PX = 8.0  # bad pixels this close to a true depth edge count as beside a step



def transform_errors_px(synthetic) -> dict[str, float]:
    """Largest and median |predicted - true| flow over all pixels and frames, for both transforms, pixels."""
    height, width = synthetic.depth.shape
    grid = np.stack(np.meshgrid(np.arange(width), np.arange(height)), axis=-1).reshape(-1, 2).astype(float)
    _, xy = project_reference_points(synthetic, grid)
    errors: dict[str, list[np.ndarray]] = {"exact": [], "paper": []}
    for frame in range(1, synthetic.n_frames):
        R, t = synthetic.cam_from_world_R[frame], synthetic.cam_from_world_t[frame]
        true_flow = (project(synthetic.K, pixel_rays(synthetic.K, xy[frame]) @ R) - grid).reshape(height, width, 2)
        for transform in errors:
            predicted = flow_from_inverse_depth(
                1.0 / synthetic.depth, synthetic.K, derotated_translation(R, t, transform), transform
            )
            errors[transform].append(np.linalg.norm(predicted - true_flow, axis=-1))
    return {f"{transform}_{stat}_px": float(function(np.stack(values)))
            for transform, values in errors.items() for stat, function in (("max", np.max), ("median", np.median))}


def near_depth_edges(true_depth: np.ndarray, xy: np.ndarray, distance_px: float) -> np.ndarray:
    """(P,) bool: whether each reference pixel position (P, 2) lies within ``distance_px`` of a true depth edge."""
    inverse_depth = 1.0 / true_depth
    edge = np.zeros(true_depth.shape, bool)
    farther_x = np.minimum(inverse_depth[:, 1:], inverse_depth[:, :-1])
    farther_y = np.minimum(inverse_depth[1:], inverse_depth[:-1])
    across_x = np.abs(np.diff(inverse_depth, axis=1)) > DEPTH_EDGE * farther_x
    across_y = np.abs(np.diff(inverse_depth, axis=0)) > DEPTH_EDGE * farther_y
    edge[:, 1:] |= across_x
    edge[:, :-1] |= across_x
    edge[1:] |= across_y
    edge[:-1] |= across_y
    distance = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)
    height, width = true_depth.shape
    columns = np.clip(np.round(xy[:, 0]).astype(int), 0, width - 1)
    rows = np.clip(np.round(xy[:, 1]).astype(int), 0, height - 1)
    return distance[rows, columns] < distance_px


def sample_diagnosis(synthetic, burst, points, n_tracks: int, config: InitialDepthConfig) -> dict:
    """Where the grid samples' errors are and what they cost the propagated depth (an oracle, see the docstring)."""
    samples = slice(n_tracks, None)
    xy, estimate = points.xy[samples], points.inverse_depth[samples]
    true_points, _ = project_reference_points(synthetic, xy)
    truth = 1.0 / true_points[:, 2]
    truth *= np.median(estimate / truth)  # into the reconstruction's gauge
    wrong = np.abs(estimate / truth - 1.0) > WRONG_SAMPLE
    near_edge = near_depth_edges(synthetic.depth, xy, config.samples.window_px / 2 + 1)

    def bad_pixels_with_truth_at(replaced: np.ndarray) -> float:
        inverse_depth = points.inverse_depth.copy()
        inverse_depth[samples] = np.where(replaced, truth, estimate)
        dense = dense_inverse_depth(burst.images[burst.reference], points.xy, inverse_depth, config)
        return depth_errors(depth_from_inverse_depth(dense), synthetic.depth).bad_pixel_rate

    return {"samples": int(len(xy)), "wrong_share": float(wrong.mean()),
            "wrong_near_edges_share": float((wrong & near_edge).sum() / max(wrong.sum(), 1)),
            "too_near_share": float((wrong & near_edge & (estimate > truth)).sum() / max((wrong & near_edge).sum(), 1)),
            "bad_pixel_rate_near_edge_fixed": bad_pixels_with_truth_at(wrong & near_edge),
            "bad_pixel_rate_elsewhere_fixed": bad_pixels_with_truth_at(wrong & ~near_edge),
            "bad_pixel_rate_all_fixed": bad_pixels_with_truth_at(wrong)}


def photometric_evidence(burst, derotated, K: np.ndarray, dense: np.ndarray, true_depth: np.ndarray) -> dict:
    """How often the frames favour the true depth over the propagated one at its bad pixels (an oracle).

    The refinement's frames (depth.refine.visiting_order: the RefineConfig.max_frames of largest baseline) are warped onto the reference by the
    flow of each depth; per frame the box-averaged colour residual after the exposure gain (the photometric
    term of the refinement's confidence) over its median, then the median over the frames. Pixels within the refinement's
    border are left out.
    """
    refine_config = RefineConfig()
    truth = 1.0 / true_depth
    truth *= np.median(dense / truth)  # into the reconstruction's gauge
    frames = visiting_order(frame_baselines(derotated, K, dense), derotated.reference, refine_config)
    height, width = dense.shape
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    reference = derotated.images[derotated.reference]

    def residual(inverse_depth: np.ndarray) -> np.ndarray:
        per_frame = []
        for frame in frames:
            flow = flow_from_inverse_depth(inverse_depth.astype(np.float32), K, derotated.translations[frame])
            warped = cv2.remap(derotated.images[frame], xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
            measurable = derotated.valid[frame]
            value = _photometric_residual(reference, warped, measurable, refine_config.photometric_window_px)
            per_frame.append(value / max(float(np.median(value[measurable])), 1e-6))
        return np.median(per_frame, axis=0)

    ours, true = residual(dense), residual(truth)
    border = refine_config.border_px
    inner = np.zeros((height, width), bool)
    inner[border:height - border, border:width - border] = True
    bad = inner & bad_pixel_mask(depth_from_inverse_depth(dense), true_depth)
    beside_step = near_depth_edges(true_depth, np.stack([xs[bad], ys[bad]], axis=1), STEP_DISTANCE_PX)
    favoured = true[bad] < CLEARLY_BETTER * ours[bad]
    return {"bad_pixels": int(bad.sum()), "beside_step_share": float(beside_step.mean()),
            "favoured_share": float(favoured.mean()),
            "favoured_beside_step_share": float(favoured[beside_step].mean()) if beside_step.any() else 0.0,
            "favoured_elsewhere_share": float(favoured[~beside_step].mean()) if (~beside_step).any() else 0.0,
            "residual_ours": float(ours[bad].mean()), "residual_true": float(true[bad].mean()),
            "residual_good": float(ours[inner & ~bad].mean())}


def measure(seed: int, sigma: float, bracketed: bool, repeats: int) -> tuple[dict, dict]:
    synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
    burst = synthetic.to_burst()
    reconstruction = structure_from_small_motion(burst).reconstruction
    row = {"seed": seed, "sigma": sigma, "bracketed": bracketed, "n_tracks": reconstruction.n_points}
    row.update(transform_errors_px(synthetic))
    derotated, row["derotate_s"] = median_time(lambda: derotate(burst, reconstruction), repeats)
    maps = {}
    for name, config in VARIANTS.items():
        (points, n_tracks), sample_s = median_time(lambda: sparse_points(burst, reconstruction, config), repeats)
        propagated, propagate_s = median_time(
            lambda: propagate(burst.images[burst.reference], points.xy, points.inverse_depth, config.propagation), repeats
        )
        dense, median_s = median_time(
            lambda: weighted_median(propagated, burst.images[burst.reference], config.median), repeats)
        errors = depth_errors(depth_from_inverse_depth(dense), synthetic.depth)
        row[name] = {"points": len(points.xy), "bad_pixel_rate": errors.bad_pixel_rate, "rmse": errors.rmse,
                     "sample_s": sample_s, "propagate_s": propagate_s, "median_s": median_s}
        maps[name] = dense / errors.scale  # inverse depth in the truth's scale, for the picture
        if name == "samples":
            row["diagnosis"] = sample_diagnosis(synthetic, burst, points, n_tracks, config)
            row["evidence"] = photometric_evidence(burst, derotated, burst.K, dense, synthetic.depth)
    return row, {"reference": burst.images[burst.reference], "truth": 1.0 / synthetic.depth, **maps}


def picture(maps: dict, path: Path) -> None:
    """Reference, true inverse depth and each variant's inverse depth, one row, shared colour scale."""
    truth = maps["truth"]
    low, high = np.percentile(truth, [2, 98])

    def colour(inverse_depth):
        clipped = np.clip(inverse_depth, low, high)  # the truth's range for all, so colours compare
        return inverse_depth_preview(np.where(inverse_depth > 0, clipped, 0), np.ones(truth.shape, bool))

    reference = cv2.cvtColor((255 * maps["reference"]).astype(np.uint8), cv2.COLOR_RGB2BGR)
    tiles = [reference, colour(truth)] + [colour(maps[name]) for name in VARIANTS]
    row = np.hstack([cv2.resize(tile, (320, 240), interpolation=cv2.INTER_AREA) for tile in tiles])
    cv2.imwrite(str(path), row)


_SAMPLE_COLUMNS = {"samples": "samples", "no median": "no median", "all points kept": "all points kept",
                   "centred windows": "centred windows", "no offset": "no reference offset",
                   "isotropic fit": "isotropic fit", "edge samples kept": "edge samples kept"}
_TRACK_COLUMNS = {"tracks": "tracks only", "paper": "paper constants"}


def _table(rows: list[dict]) -> list[str]:
    header = ([f"{title}: points / bad % / RMSE" for title in _SAMPLE_COLUMNS.values()]
              + [f"{title}: bad % / RMSE" for title in _TRACK_COLUMNS.values()])
    lines = ["| burst | seed | tracks | " + " | ".join(header) + " | sample s | propagate s | median s |",
             "|---" * (len(header) + 6) + "|"]
    for row in rows:
        kind = f"{'bracketed' if row['bracketed'] else 'constant'} σ={row['sigma']}"
        cells = [f"{row[name]['points']} / {100 * row[name]['bad_pixel_rate']:.1f} / {row[name]['rmse']:.3f}"
                 for name in _SAMPLE_COLUMNS]
        cells += [f"{100 * row[name]['bad_pixel_rate']:.1f} / {row[name]['rmse']:.3f}" for name in _TRACK_COLUMNS]
        lines.append(f"| {kind} | {row['seed']} | {row['n_tracks']} | " + " | ".join(cells)
                     + f" | {row['samples']['sample_s']:.3f} | {row['samples']['propagate_s']:.3f}"
                     + f" | {row['samples']['median_s']:.3f} |")
    return lines


def write_report(rows: list[dict], docs: Path, command: str) -> None:
    group = [r for r in rows if r["bracketed"] and r["sigma"] == 0.02]
    median_bad = {name: float(np.median([r[name]["bad_pixel_rate"] for r in group])) for name in VARIANTS}
    propagate_s = max(r["samples"]["propagate_s"] for r in rows)
    derotate_s = max(r["derotate_s"] for r in rows)
    lines = [
        "# Dense initial depth: flow-depth transform, de-rotation, propagation",
        "",
        f"Generated bursts of 28 frames at 640x480 (`burstdepth.synth`), {date.today().isoformat()}, "
        f"{machine_description()}. Reproduce with `{command}`.",
        "",
        "Depth errors as in the paper: a pixel is bad when |s z - z_true| exceeds 10 % of the maximum true depth, "
        "with s the median ratio z_true / z (the depth is known up to scale); RMSE in the truth's units "
        "(true depths about 1.1 to 3.9). Cameras from our structure from small motion (docs/sfsm.md).",
        "",
        "- **samples** (the default, `burstdepth run --method propagation`): the bundle-adjusted tracks plus a 6 px grid "
        "of reference pixels followed by KLT into every frame and triangulated with the bundle-adjusted poses "
        f"(beyond the paper); constants c1 = {DEFAULT.data_weight:g}, c2 = {DEFAULT.smoothness_weight:g}, "
        f"σc = {DEFAULT.colour_sigma:g}. Each sample's fit includes its reference offset (the shift that the "
        "reference's noise gives its KLT match in every frame alike; `SampleConfig.reference_offset`), and the "
        "samples beside depth steps are followed again with KLT windows shifted by half a window, the best-matching "
        "window giving the sample its depth (`SampleConfig.shifted_windows`). Then every point (track or sample) "
        "whose inverse depth differs by more than "
        f"{100 * VARIANTS['samples'].max_disagreement:.0f} % from what the propagation of the others gives at its "
        "pixel is dropped (four folds; `InitialDepthConfig.max_disagreement`, "
        "`burstdepth.depth.initial.agree_with_neighbours`). Last, the propagated depth's colour-guided weighted "
        f"median ({MEDIAN.iterations} passes, window radius {MEDIAN.radius_share:g} of the long side, "
        f"{round(MEDIAN.radius_share * 640)} px here; `burstdepth.depth.median_filter`) moves "
        "its steps onto the reference's colour edges.",
        "- **no median**: the same points, propagated without the weighted median (the default before the median "
        "was added).",
        "- **all points kept**: the same points without that cross-check (the default before 2026-12-18).",
        "- **centred windows**: the same samples without the shifted windows (the default before 2026-12-17).",
        "- **no reference offset**: the same samples fitted with the inverse depth alone (the default before 2026-12-12).",
        "- **isotropic fit**: the same samples fitted in plain pixels, without weighting the residuals by the patch's structure tensor and without its tests (edges along the epipolar lines, the standard error of w); the default before 2026-12-17 (`SampleConfig.structure_weighting`, `max_relative_error`).",
        f"- **edge samples kept**: the same samples without dropping the nearer ones beside depth edges (a sample is "
        f"dropped when one within {VARIANTS['samples'].samples.edge_radius_px:g} px is farther by more than "
        f"{100 * VARIANTS['samples'].samples.edge_step:.0f} % in inverse depth; the default since 2026-12-16; "
        "`SampleConfig.edge_radius_px`).",
        "- **tracks only**: the bundle-adjusted tracks alone, same constants (no cross-check: the tracks are too "
        "sparse to predict one another).",
        "- **paper constants**: the tracks alone with the paper's c1 = 1, c2 = 10, σc = 0.2 (the Im et al. 2015 setting), no median.",
        "",
        f"Targets: bad pixels ≤ {100 * TARGETS['bad_pixel_median']:.0f} % median over the bracketed σ = 0.02 bursts; "
        f"propagation ≤ {TARGETS['propagate_s']} s at 640x480; de-rotation of 27 frames ≤ {TARGETS['derotate_s']} s.",
        "",
        "## Propagated depth",
        "",
        *_table(rows),
        "",
        "Median bad-pixel rate over the bracketed σ = 0.02 bursts: "
        + ", ".join(f"{name} {100 * value:.1f} %" for name, value in median_bad.items())
        + f" (target ≤ {100 * TARGETS['bad_pixel_median']:.0f} %: "
        + ("met" if median_bad["samples"] <= TARGETS["bad_pixel_median"] else "**not met**") + ").",
        "",
        f"Over all {len(rows)} bursts, mean bad-pixel rate: "
        + ", ".join(f"{name} {100 * np.mean([r[name]['bad_pixel_rate'] for r in rows]):.1f} %" for name in VARIANTS) + ".",
        "",
        f"Slowest propagation {propagate_s:.3f} s (target ≤ {TARGETS['propagate_s']} s); "
        f"grid sampling (KLT of the grid into 27 frames and the fits) {max(r['samples']['sample_s'] for r in rows):.3f} s at most; "
        f"weighted median {max(r['samples']['median_s'] for r in rows):.3f} s at most.",
        "",
        "![seed 0: reference, true inverse depth, "
        + ", ".join([*_SAMPLE_COLUMNS.values(), *_TRACK_COLUMNS.values()]) + "](init_depth.png)",
        "",
        f"Bracketed σ = 0.02, seed 0: reference, true inverse depth, then the {len(VARIANTS)} variants "
        "(same colour scale).",
        "",
        "## Where the samples' errors come from",
        "",
        f"The default samples against the truth (an oracle, not a method): *wrong*: off by more than "
        f"{100 * WRONG_SAMPLE:.0f} % in inverse depth after the median scale; *near edges*: within half a KLT "
        f"window and a pixel (the window is {VARIANTS['samples'].samples.window_px} px) of a pixel whose neighbour's true inverse depth "
        f"differs by more than {100 * DEPTH_EDGE:.0f} %. Then the propagated depth's bad pixels with the wrong "
        "samples replaced by their true inverse depths: only those near edges, only the others, all of them.",
        "",
        "| burst | seed | samples | wrong % | of them near edges % | of those too near % | bad %: as estimated "
        "| near-edge ones true | others true | all true |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *[f"| {'bracketed' if r['bracketed'] else 'constant'} σ={r['sigma']} | {r['seed']} | "
          f"{r['diagnosis']['samples']} | {100 * r['diagnosis']['wrong_share']:.1f} | "
          f"{100 * r['diagnosis']['wrong_near_edges_share']:.0f} | {100 * r['diagnosis']['too_near_share']:.0f} | "
          f"{100 * r['samples']['bad_pixel_rate']:.1f} | "
          f"{100 * r['diagnosis']['bad_pixel_rate_near_edge_fixed']:.1f} | "
          f"{100 * r['diagnosis']['bad_pixel_rate_elsewhere_fixed']:.1f} | "
          f"{100 * r['diagnosis']['bad_pixel_rate_all_fixed']:.1f} |" for r in rows],
        "",
        "Mean over the bursts, bad pixels: as estimated "
        f"{100 * np.mean([r['samples']['bad_pixel_rate'] for r in rows]):.1f} %, near-edge wrong samples true "
        f"{100 * np.mean([r['diagnosis']['bad_pixel_rate_near_edge_fixed'] for r in rows]):.1f} %, the other wrong "
        f"samples true {100 * np.mean([r['diagnosis']['bad_pixel_rate_elsewhere_fixed'] for r in rows]):.1f} %, all "
        f"true {100 * np.mean([r['diagnosis']['bad_pixel_rate_all_fixed'] for r in rows]):.1f} %. The wrong samples "
        f"near edges mostly come out too near ({100 * min(r['diagnosis']['too_near_share'] for r in rows):.0f} to "
        f"{100 * max(r['diagnosis']['too_near_share'] for r in rows):.0f} % of them): a KLT window that straddles "
        "a depth edge follows the nearer surface's occluding outline, so samples on the farther side take the "
        "nearer surface's depth, and "
        "propagation spreads them over the farther surface.",
        "",
        "## What the frames say at the bad pixels",
        "",
        f"The refinement's {RefineConfig().max_frames} frames of largest baseline, warped onto the reference by the "
        "flow of the propagated depth (*ours*) and by the flow of the true depth (*true*, in the same gauge); per "
        f"frame its photometric term (the colour residual after the exposure gain, averaged over a "
        f"{RefineConfig().photometric_window_px} px box, over the frame's median), the median over the frames. "
        f"At the propagated depth's bad pixels (away from the {RefineConfig().border_px} px border): the share "
        f"where the true depth's residual is below {CLEARLY_BETTER:g} times ours (*favour the truth*), beside a "
        f"step (within {STEP_DISTANCE_PX:g} px of a true depth edge) and elsewhere, and the mean residuals.",
        "",
        "| burst | seed | bad pixels | beside a step % | favour the truth % | beside a step | elsewhere | "
        "residual at bad pixels: ours / true | at good pixels: ours |",
        "|---|---|---|---|---|---|---|---|---|",
        *[f"| {'bracketed' if r['bracketed'] else 'constant'} σ={r['sigma']} | {r['seed']} | "
          f"{r['evidence']['bad_pixels']} | {100 * r['evidence']['beside_step_share']:.0f} | "
          f"{100 * r['evidence']['favoured_share']:.0f} | {100 * r['evidence']['favoured_beside_step_share']:.0f} | "
          f"{100 * r['evidence']['favoured_elsewhere_share']:.0f} | {r['evidence']['residual_ours']:.2f} / "
          f"{r['evidence']['residual_true']:.2f} | {r['evidence']['residual_good']:.2f} |" for r in rows],
        "",
        f"Over the bursts, the frames favour the truth at {100 * min(r['evidence']['favoured_share'] for r in rows):.0f}"
        f"-{100 * max(r['evidence']['favoured_share'] for r in rows):.0f} % of the bad pixels: at the rest, the "
        "true depth matches the reference no better than ours (in the colour residual that the refinement's "
        "confidence measures, over the frames its network reads): at that scale the frames hold nothing that would "
        "pull those pixels back to the truth.",
        "",
        "## De-rotation and the flow-depth transform",
        "",
        "Flow predicted from the true depth and poses against the generator's exact correspondences "
        "(all pixels, all 27 frames), and the time to de-rotate 27 frames (bicubic, with validity masks).",
        "",
        "| burst | seed | exact: max / median px | paper form: max / median px | de-rotate 27 frames s |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        kind = f"{'bracketed' if row['bracketed'] else 'constant'} σ={row['sigma']}"
        lines.append(f"| {kind} | {row['seed']} | {row['exact_max_px']:.1e} / {row['exact_median_px']:.1e} "
                     f"| {row['paper_max_px']:.3f} / {row['paper_median_px']:.4f} | {row['derotate_s']:.3f} |")
    lines += ["", f"Slowest de-rotation {derotate_s:.3f} s (target ≤ {TARGETS['derotate_s']} s). The exact transform "
              "reproduces the true flow to float32 rounding; the paper's constant-vector form is off by up to "
              f"{max(r['paper_max_px'] for r in rows):.2f} px (it drops the t'z terms).", ""]
    (docs / "init_depth.md").write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="two bursts, one repeat (a smoke run)")
    args = parser.parse_args()
    bursts = BURSTS[:2] if args.quick else BURSTS
    rows = []
    for seed, sigma, bracketed in bursts:
        row, maps = measure(seed, sigma, bracketed, 1 if args.quick else args.repeats)
        rows.append(row)
        if seed == 0:
            picture(maps, args.docs / "init_depth.png")
        print(json.dumps(row), flush=True)
    args.docs.mkdir(parents=True, exist_ok=True)
    (args.docs / "init_depth_results.json").write_text(json.dumps(rows, indent=2))
    write_report(rows, args.docs, "python benchmarks/bench_init_depth.py" + (" --quick" if args.quick else ""))


if __name__ == "__main__":
    main()
