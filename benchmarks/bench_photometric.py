"""Dense photometric depth (issue 35): the pipeline's method "photometric" and the designs it was chosen from,
against the propagated depth, with the pipeline's cameras and with the true ones.

For each generated burst of docs/depth.md (28 frames, 640x480), ``estimate_depth(method="propagation")``
gives the cameras and the propagated depth; then each design of benchmarks/experiments/photometric.py starts
from that depth:

- Gauss-Newton: dense Gauss-Newton on w with the colour-guided smoothness (scales 0.5 and 1);
- sweep: 64 fronto-parallel labels, guided-filter aggregation, winner takes all (scale 0.5);
- candidates: the propagated depth shifted by 2 to 16 px in 8 directions, chosen per pixel by the aggregated
  cost (scale 0.5);
- semi-global: 64 labels from infinity, semi-global aggregation along 8 directions, winner takes all (scale 0.5);
- photometric: the pipeline's method (burstdepth.depth.photometric): the sparse points and the semi-global
  depth propagated together and median-filtered, at full resolution; also its RMSE against the propagation's,
  its confidence and the bad pixels among the confident ones.

Gauss-Newton, the sweep and the semi-global design are run a second time with the generator's true cameras (metres; the propagated
depth brought to their scale by the median ratio): what the design reaches where the cameras are not the
problem. Bad pixels as docs/depth.md (the paper's metric, at the design's resolution, against the truth at
the nearest pixel centre). Also the photometric cost (burstdepth.depth.photometric.pixel_cost at full
resolution) with the true cameras of the propagated depth, of the true depth and of the Gauss-Newton result:
a result of lower cost than the truth means the cost has its optimum away from the truth.

    python -m benchmarks.bench_photometric           # docs/photometric.md and docs/photometric_results.json
    python -m benchmarks.bench_photometric --photo   # docs/photometric_photo.md: photo-textured families
    python -m benchmarks.bench_photometric --quick   # two bursts

``--photo``: the first burst of each family of benchmarks/photo_textures.py instead (generated scenes textured
with crops of the real captures in ../shared/data, or weakly textured walls, thin poles and clutter, through
a lens blur of 0.6 px).
"""

import time
from dataclasses import replace

import cv2
import numpy as np

from burstdepth.depth.photometric import photometric_depth, pixel_cost, with_noise_levels, working_frames
from burstdepth.evaluation import bad_pixel_mask, depth_errors
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import estimate_depth

from . import report
from .common import CONFIDENT, DEPTH_BURSTS, TARGETS, argument_parser, run_info
from .experiments.photometric import candidate_depth, gauss_newton_depth, semi_global_depth, swept_depth
from .photo_textures import LENS_BLUR_PX, PHOTO_BURSTS


def bad_pixel_rate(inverse_depth: np.ndarray, true_depth: np.ndarray) -> float:
    """The paper's bad-pixel rate of an (h, w) inverse depth against the (H, W) truth at the nearest pixels."""
    truth = cv2.resize(true_depth, inverse_depth.shape[::-1], interpolation=cv2.INTER_NEAREST)
    return depth_errors(depth_from_inverse_depth(inverse_depth), truth).bad_pixel_rate


def timed(function, *args):
    """(function(*args), seconds)."""
    start = time.perf_counter()
    result = function(*args)
    return result, time.perf_counter() - start


def measure(generated) -> dict:
    """Every design on one generated burst, with the pipeline's cameras and with the true ones."""
    synthetic = generated.generate()
    result = estimate_depth(synthetic.to_burst(), method="propagation")
    burst = replace(synthetic.to_burst().select(result.motion.frames), K=result.motion.K).as_float()
    cameras = result.motion.reconstruction
    initial = result.initial.inverse_depth
    truth = synthetic.depth
    row = {"burst": generated.name, "propagation": bad_pixel_rate(initial, truth)}
    (gauss_newton, _, _), row["gauss_newton_s"] = timed(gauss_newton_depth, burst, cameras, initial)
    row["gauss_newton"] = bad_pixel_rate(gauss_newton, truth)
    swept, row["sweep_s"] = timed(swept_depth, burst, cameras, initial, result.initial.points.inverse_depth)
    row["sweep"] = bad_pixel_rate(swept, truth)
    candidates, row["candidates_s"] = timed(candidate_depth, burst, cameras, initial)
    row["candidates"] = bad_pixel_rate(candidates, truth)
    points = result.initial.points.inverse_depth
    semi_global, row["semi_global_s"] = timed(semi_global_depth, burst, cameras, initial, points)
    row["semi_global"] = bad_pixel_rate(semi_global, truth)
    photometric, row["photometric_s"] = timed(photometric_depth, burst, cameras, result.initial.points.xy, points,
                                              initial)
    row["photometric"] = bad_pixel_rate(photometric.inverse_depth, truth)
    row["photometric_kept_propagation"] = photometric.note is not None
    row["rmse_ratio"] = (depth_errors(depth_from_inverse_depth(photometric.inverse_depth), truth).rmse
                         / depth_errors(depth_from_inverse_depth(initial), truth).rmse)
    if photometric.confidence is not None:
        confident = photometric.confidence >= CONFIDENT
        bad = bad_pixel_mask(depth_from_inverse_depth(photometric.inverse_depth), truth)
        row["confidence_mean"] = float(photometric.confidence.mean())
        row["confident_share"] = float(confident.mean())
        row["bad_among_confident"] = float(bad[confident].mean()) if confident.any() else 0.0
        row["bad_among_unconfident"] = float(bad[~confident].mean()) if not confident.all() else 0.0

    true_burst = replace(burst, K=synthetic.K)
    true_cameras = synthetic.true_reconstruction()
    true_cameras = replace(true_cameras, cam_from_world_R=true_cameras.cam_from_world_R[list(result.motion.frames)],
                           cam_from_world_t=true_cameras.cam_from_world_t[list(result.motion.frames)])
    true_inverse_depth = (1.0 / truth).astype(np.float32)
    metric_initial = (initial * np.median(true_inverse_depth / initial)).astype(np.float32)
    true_gauss_newton, _, _ = gauss_newton_depth(true_burst, true_cameras, metric_initial)
    row["gauss_newton_true_cameras"] = bad_pixel_rate(true_gauss_newton, truth)
    metric_points = points * float(np.median(true_inverse_depth / initial))
    row["sweep_true_cameras"] = bad_pixel_rate(swept_depth(true_burst, true_cameras, metric_initial, metric_points),
                                               truth)
    row["semi_global_true_cameras"] = bad_pixel_rate(
        semi_global_depth(true_burst, true_cameras, metric_initial, metric_points), truth)
    frames = with_noise_levels(working_frames(true_burst, true_cameras, 1.0), metric_initial)
    row["cost_true_cameras"] = {name: float(pixel_cost(frames, w).mean()) for name, w in (
        ("propagation", metric_initial), ("truth", true_inverse_depth), ("gauss_newton", true_gauss_newton))}
    return row


def main() -> None:
    parser = argument_parser(__doc__, "two bursts")
    parser.add_argument("--photo", action="store_true", help="the photo-textured families (one burst each)")
    args = parser.parse_args()
    if args.photo:
        families = list(dict.fromkeys(burst.kind for burst in PHOTO_BURSTS))
        bursts = [next(burst for burst in PHOTO_BURSTS if burst.kind == family) for family in families]
        description = ("the first burst of each family of benchmarks/photo_textures.py (28 frames, 640x480, lens blur "
                       f"{LENS_BLUR_PX} px; textured with crops of the real captures in ../shared/data where the "
                       "family says photo)")
    else:
        bursts = DEPTH_BURSTS
        description = "the generated bursts of docs/depth.md (28 frames, 640x480)"
    bursts = bursts[:2] if args.quick else bursts
    rows = []
    for generated in bursts:
        rows.append(measure(generated))
        print({key: value for key, value in rows[-1].items() if key != "cost_true_cameras"}, flush=True)
    designs = ("propagation", "gauss_newton", "sweep", "candidates", "semi_global", "photometric",
               "gauss_newton_true_cameras", "sweep_true_cameras", "semi_global_true_cameras")
    summary = {design: {"median": float(np.median([row[design] for row in rows])),
                        "worst": float(np.max([row[design] for row in rows]))} for design in designs}
    summary["better_than_propagation"] = {design: sum(row[design] < row["propagation"] for row in rows)
                                          for design in designs[1:]}
    summary["rmse_ratio_worst"] = float(max(row["rmse_ratio"] for row in rows))
    summary["rmse_ratio_median"] = float(np.median([row["rmse_ratio"] for row in rows]))
    summary["photometric_s_median"] = float(np.median([row["photometric_s"] for row in rows]))
    summary["gauss_newton_below_truth_cost"] = sum(
        row["cost_true_cameras"]["gauss_newton"] < row["cost_true_cameras"]["truth"] for row in rows)
    results = {"run": run_info(__name__), "targets": TARGETS["depth"], "rows": rows, "summary": summary,
               "n_bursts": len(rows), "bursts": description, "confident": CONFIDENT}
    report.write("photometric_photo" if args.photo else "photometric", results, args.docs)


if __name__ == "__main__":
    main()
