"""Dense initial depth on generated bursts: the flow-depth transform, de-rotation and propagation.

For each generated burst (28 frames, 640x480; the bursts of bench_sfsm):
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

    python -m benchmarks.bench_init_depth      # writes docs/init_depth.md, docs/init_depth_results.json, docs/init_depth.png
"""

import json
from pathlib import Path

import cv2
import numpy as np

from burstdepth.depth.derotate import derotate
from burstdepth.depth.initial import InitialDepthConfig, sparse_points
from burstdepth.depth.median_filter import RADIUS_SHARE, MedianConfig, weighted_median
from burstdepth.depth.propagation import PropagationConfig, propagate
from burstdepth.depth.refine import (
    BORDER_PX,
    PHOTOMETRIC_WINDOW_PX,
    RefineConfig,
    frame_baselines,
    photometric_residual,
    visiting_order,
)
from burstdepth.depth.samples import EDGE_STEP, KLT_WINDOW_PX, SAMPLE_SPACING_PX, SampleConfig
from burstdepth.evaluation import bad_pixel_mask, depth_errors
from burstdepth.geometry.camera import pixel_rays, project
from burstdepth.geometry.flow_depth import derotated_translation, flow_from_inverse_depth
from burstdepth.outputs import depth_from_inverse_depth, inverse_depth_preview
from burstdepth.pipeline import structure_from_small_motion
from burstdepth.synth import project_reference_points

from . import report
from .common import SFSM_BURSTS, TARGETS, GeneratedBurst, argument_parser, median_time, propagated_depth, run_info
from .plotting import picture_row

VARIANTS = {  # name: the initial depth's settings, and the page's column title
    "samples": (InitialDepthConfig(), "samples"),
    "no median": (InitialDepthConfig(median=MedianConfig(iterations=0)), "no median"),
    "all points kept": (InitialDepthConfig(max_disagreement=0.0), "all points kept"),
    "centred windows": (InitialDepthConfig(samples=SampleConfig(shifted_windows=False)), "centred windows"),
    "no offset": (InitialDepthConfig(samples=SampleConfig(reference_offset=False)), "no reference offset"),
    "isotropic fit": (InitialDepthConfig(samples=SampleConfig(structure_weighting=False, max_relative_error=0.0)),
                      "isotropic fit"),
    "edge samples kept": (InitialDepthConfig(samples=SampleConfig(edge_radius_px=0.0)), "edge samples kept"),
    "tracks": (InitialDepthConfig(use_samples=False), "tracks only"),
    "paper": (InitialDepthConfig(use_samples=False, propagation=PropagationConfig.paper(),
                                 median=MedianConfig(iterations=0)), "paper constants"),
}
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
    near_edge = near_depth_edges(synthetic.depth, xy, KLT_WINDOW_PX / 2 + 1)

    def bad_pixels_with_truth_at(replaced: np.ndarray) -> float:
        inverse_depth = points.inverse_depth.copy()
        inverse_depth[samples] = np.where(replaced, truth, estimate)
        dense = propagated_depth(burst.images[burst.reference], points.xy, inverse_depth, config)
        return depth_errors(depth_from_inverse_depth(dense), synthetic.depth).bad_pixel_rate

    return {"samples": int(len(xy)), "wrong_share": float(wrong.mean()),
            "wrong_near_edges_share": float((wrong & near_edge).sum() / max(wrong.sum(), 1)),
            "too_near_share": float((wrong & near_edge & (estimate > truth)).sum() / max((wrong & near_edge).sum(), 1)),
            "bad_pixel_rate_near_edge_fixed": bad_pixels_with_truth_at(wrong & near_edge),
            "bad_pixel_rate_elsewhere_fixed": bad_pixels_with_truth_at(wrong & ~near_edge),
            "bad_pixel_rate_all_fixed": bad_pixels_with_truth_at(wrong)}


def photometric_evidence(burst, derotated, K: np.ndarray, dense: np.ndarray, true_depth: np.ndarray) -> dict:
    """How often the frames favour the true depth over the propagated one at its bad pixels (an oracle).

    The refinement's frames (depth.refine.visiting_order: the RefineConfig.max_frames of largest baseline) are
    warped onto the reference by the flow of each depth; per frame the box-averaged colour residual after the
    exposure gain (the photometric term of the refinement's confidence) over its median, then the median over
    the frames. Pixels within the refinement's border are left out.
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
            value = photometric_residual(reference, warped, measurable, PHOTOMETRIC_WINDOW_PX)
            per_frame.append(value / max(float(np.median(value[measurable])), 1e-6))
        return np.median(per_frame, axis=0)

    ours, true = residual(dense), residual(truth)
    border = BORDER_PX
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


def measure(spec: GeneratedBurst, repeats: int) -> tuple[dict, dict]:
    synthetic = spec.generate()
    burst = synthetic.to_burst()
    reconstruction = structure_from_small_motion(burst).reconstruction
    row = {"seed": spec.seed, "sigma": spec.sigma, "bracketed": spec.bracketed, "n_tracks": reconstruction.n_points}
    row.update(transform_errors_px(synthetic))
    derotated, row["derotate_s"] = median_time(lambda: derotate(burst, reconstruction), repeats)
    maps = {}
    for name, (config, _) in VARIANTS.items():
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
    row = picture_row(tiles)
    cv2.imwrite(str(path), row)


def settings() -> dict:
    """The defaults and thresholds the page states."""
    default = InitialDepthConfig()
    return {
        "variants": {name: title for name, (_, title) in VARIANTS.items()},
        "track_variants": ["tracks", "paper"],
        "propagation": {"data_weight": default.propagation.data_weight,
                        "smoothness_weight": default.propagation.smoothness_weight,
                        "colour_sigma": default.propagation.colour_sigma},
        "sample_spacing_px": SAMPLE_SPACING_PX, "max_disagreement": default.max_disagreement,
        "median_iterations": default.median.iterations, "median_radius_share": RADIUS_SHARE,
        "median_radius_px": round(RADIUS_SHARE * 640), "edge_radius_px": default.samples.edge_radius_px,
        "edge_step": EDGE_STEP, "klt_window_px": KLT_WINDOW_PX, "wrong_sample": WRONG_SAMPLE,
        "depth_edge": DEPTH_EDGE, "refine_frames": RefineConfig().max_frames,
        "photometric_window_px": PHOTOMETRIC_WINDOW_PX, "border_px": BORDER_PX, "clearly_better": CLEARLY_BETTER,
        "step_distance_px": STEP_DISTANCE_PX,
    }


def summarise(rows: list[dict]) -> dict:
    """The medians, means and extremes the page states."""
    group = [row for row in rows if row["bracketed"] and row["sigma"] == 0.02]

    def mean(key, part="diagnosis"):
        return float(np.mean([row[part][key] for row in rows]))

    return {
        "median_bad_bracketed_002": {name: float(np.median([row[name]["bad_pixel_rate"] for row in group]))
                                     for name in VARIANTS},
        "mean_bad": {name: float(np.mean([row[name]["bad_pixel_rate"] for row in rows])) for name in VARIANTS},
        "slowest": {key: max(row["samples"][key] for row in rows) for key in ("propagate_s", "sample_s", "median_s")},
        "slowest_derotate_s": max(row["derotate_s"] for row in rows),
        "mean_bad_as_estimated": mean("bad_pixel_rate", "samples"),
        "mean_bad_fixed": {key: mean(f"bad_pixel_rate_{key}_fixed") for key in ("near_edge", "elsewhere", "all")},
        "too_near": [min(row["diagnosis"]["too_near_share"] for row in rows),
                     max(row["diagnosis"]["too_near_share"] for row in rows)],
        "favoured": [min(row["evidence"]["favoured_share"] for row in rows),
                     max(row["evidence"]["favoured_share"] for row in rows)],
        "paper_max_px": max(row["paper_max_px"] for row in rows),
    }


def main() -> None:
    parser = argument_parser(__doc__, "two bursts, one repeat (a smoke run)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    args.docs.mkdir(parents=True, exist_ok=True)
    rows = []
    for spec in SFSM_BURSTS[:2] if args.quick else SFSM_BURSTS:
        row, maps = measure(spec, 1 if args.quick else args.repeats)
        rows.append(row)
        if spec.seed == 0:
            picture(maps, args.docs / "init_depth.png")
        print(json.dumps(row), flush=True)
    results = {"run": run_info(__name__), "settings": settings(), "targets": TARGETS["init_depth"], "bursts": rows,
               "summary": summarise(rows)}
    report.write("init_depth", results, args.docs)


if __name__ == "__main__":
    main()
