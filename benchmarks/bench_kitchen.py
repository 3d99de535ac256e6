"""Where the kitchen frames' depth error comes from: a diagnosis of the propagated depth.

docs/depth.md measures a third of the kitchen's pixels bad, several times the
generated bursts' rate. This script changes one thing at a time on the real
7-Scenes frames of ../shared/data (Kinect depth as the truth) and reports the
propagated depth's bad pixels (the dmvs refinement changes them by about a
point, docs/depth.md):

- the truth: the Kinect depth registered to the colour camera (benchmarks/kinect.py,
  fitted on the images alone) with the colour camera's fitted focal length, as
  docs/depth.md now uses it, against the depth map as recorded with 7-Scenes'
  default 585 px (the depth camera's), as it did before;
- the capture: the frames as recorded, or with simulated noise and bracketing;
- the intrinsics: other focal lengths, the self-calibrated focal length and lens;
- a radial distortion taken out of the frames before the pipeline;
- whether the Kinect depth explains the colour frames' tracks: per frame, the
  pose that best projects the tracks' 3-D points (cv2.solvePnP) from our
  inverse depths, and from the Kinect depth at the same pixels;
- an oracle: our depth corrected by the low-order map (affine in inverse
  depth, and a tilt across the image) that best fits the Kinect depth;
- the sparse points: how far their inverse depths are from the Kinect depth,
  and the propagation of the Kinect depth's own values from the same pixels
  (an oracle for the points, the propagation unchanged);
- the poses: the dataset's own (KinectFusion's, moved to the colour camera)
  in place of the bundle adjustment's.

    python -m benchmarks.bench_kitchen     # writes docs/kitchen.md and docs/kitchen_results.json
"""

import dataclasses
import json

import cv2
import numpy as np

from burstdepth.depth.initial import sparse_points
from burstdepth.evaluation import depth_errors
from burstdepth.geometry.camera import intrinsics_matrix, pixel_rays, project
from burstdepth.geometry.distortion import distort_pixels, undistort_frames
from burstdepth.geometry.rotation import rotation_angle
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import DepthResult, PipelineConfig, estimate_depth
from burstdepth.types import Burst, SparseDepth

from . import kinect, report
from .common import KITCHEN, argument_parser, error_row, propagated_depth, run_info, shown_path
from .kinect import colour_files, kitchen_burst, kitchen_registration, pose_files

SMOOTH_WINDOW_PX = 9  # tracks whose Kinect depth varies by more than SMOOTH_STEP in this window are left out
SMOOTH_STEP = 0.05  # relative
ORACLE_GRID_PX = 6  # spacing of the Kinect-depth grid propagated as the densest oracle
DEPTH_BINS = 5  # the sparse points' errors are reported per quantile bin of the Kinect depth


def _bad_pct(inverse_depth: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> float:
    """Bad pixels of an (H, W) inverse depth against the (H, W) Kinect depth where ``valid``, percent."""
    return 100.0 * error_row(inverse_depth, truth, valid)["bad_pixel_rate"]


def _propagated(burst: Burst, config: PipelineConfig = PipelineConfig()) -> DepthResult:
    return estimate_depth(burst, config, "propagation")


def protocols(burst: Burst, truth: np.ndarray, valid: np.ndarray, given: DepthResult) -> list[dict]:
    """Propagated bad pixels and RMSE against the depth map as recorded and against the registered truth;
    ``given``: the run on ``burst`` (bracketed σ 0.02, registered), whose ``truth`` and ``valid`` it is."""
    recorded_burst, recorded_truth, recorded_valid = kitchen_burst(0.02, True, registered=False)
    runs = [(False, recorded_burst, recorded_truth, recorded_valid, _propagated(recorded_burst)),
            (True, burst, truth, valid, given)]
    rows = []
    for registered, run_burst, run_truth, run_valid, result in runs:
        errors = depth_errors(depth_from_inverse_depth(result.inverse_depth), run_truth, run_valid)
        rows.append({"registered": registered, "focal_px": float(run_burst.K[0, 0]),
                     "valid_share": float(run_valid.mean()), "bad_pct": 100.0 * errors.bad_pixel_rate,
                     "rmse_m": errors.rmse})
    return rows


def captures(given: DepthResult) -> list[dict]:
    """Propagated bad pixels of the frames as recorded and with simulated noise and bracketing; ``given``: the
    run on the bracketed σ 0.02 frames."""
    rows = []
    for sigma, bracketed in [(0.0, False), (0.02, False), (0.0, True), (0.02, True)]:
        burst, truth, valid = kitchen_burst(sigma, bracketed)
        result = given if (sigma, bracketed) == (0.02, True) else _propagated(burst)
        rows.append({"sigma": sigma, "bracketed": bracketed, "bad_pct": _bad_pct(result.inverse_depth, truth, valid),
                     "reprojection_rms_px": result.motion.reconstruction.reprojection_rms_px})
    return rows


def intrinsics(burst: Burst, truth: np.ndarray, valid: np.ndarray, given: DepthResult) -> list[dict]:
    """Propagated bad pixels with other focal lengths and with self-calibration; ``given``: the run with the
    burst's own intrinsics."""
    rows = []
    given_focal = float(burst.K[0, 0])
    for focal in (500.0, given_focal, 550.0, 585.0):
        K = intrinsics_matrix(focal, focal, *kinect.PRINCIPAL_POINT)
        result = given if focal == given_focal else _propagated(dataclasses.replace(burst, K=K))
        rows.append({"calibrate": "none", "focal_px": focal, "given": focal == given_focal,
                     "bad_pct": _bad_pct(result.inverse_depth, truth, valid)})
    for calibrate in ("focal", "focal+distortion"):
        result = _propagated(burst, PipelineConfig(calibrate=calibrate))
        k1, k2 = result.motion.distortion
        rows.append({"calibrate": calibrate, "focal_px": float(result.motion.K[0, 0]), "given": False, "k1": k1,
                     "k2": k2, "bad_pct": _bad_pct(result.inverse_depth, truth, valid)})
    return rows


def distortions(burst: Burst, truth: np.ndarray, valid: np.ndarray) -> list[dict]:
    """Propagated bad pixels after undistorting the frames with a given k1 (truth resampled alike)."""
    K = burst.K
    height, width = truth.shape
    grid = np.stack(np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)), axis=-1)
    rows = []
    for k1 in (-0.2, -0.1, 0.0, 0.1, 0.2):
        source = np.nan_to_num(distort_pixels(K, (k1, 0.0), grid), nan=-1.0).astype(np.float32)

        def resample(image: np.ndarray) -> np.ndarray:
            return cv2.remap(image, source[..., 0], source[..., 1], cv2.INTER_NEAREST, borderValue=0)

        undistorted = dataclasses.replace(burst, images=undistort_frames(burst.as_float().images, K, (k1, 0.0)))
        result = _propagated(undistorted)
        rows.append({"k1": k1, "bad_pct": _bad_pct(result.inverse_depth, resample(truth),
                                                    resample(valid.astype(np.uint8)) > 0)})
    return rows


def _smooth_truth(truth: np.ndarray, valid: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kinect depth (P,) at the pixels xy (P, 2) and whether it is valid and smooth around them (P,)."""
    kernel = np.ones((SMOOTH_WINDOW_PX, SMOOTH_WINDOW_PX), np.uint8)
    highest = cv2.dilate(np.where(valid, truth, 0.0).astype(np.float32), kernel)
    lowest = -cv2.dilate(-np.where(valid, truth, 1e6).astype(np.float32), kernel)
    cols, rows = np.clip(np.round(xy).astype(int), 0, [truth.shape[1] - 1, truth.shape[0] - 1]).T
    depth = truth[rows, cols]
    usable = valid[rows, cols] & (depth > 0) & (highest[rows, cols] - lowest[rows, cols] < SMOOTH_STEP * depth)
    return depth, usable


def _pose_fit_rms_px(motion, inverse_depth: np.ndarray, usable: np.ndarray) -> float:
    """RMS reprojection error (px) of the tracks' points with ``inverse_depth`` (P,), best pose per frame."""
    reconstruction, tracks, K = motion.reconstruction, motion.tracks, motion.K
    points = pixel_rays(K, reconstruction.reference_xy) / inverse_depth[:, None]
    errors = []
    for frame in range(tracks.xy.shape[0]):
        if frame == reconstruction.reference:
            continue
        used = usable & reconstruction.inliers[frame]
        observed = tracks.xy[frame, reconstruction.track_indices[used]]
        rotation, _ = cv2.Rodrigues(reconstruction.cam_from_world_R[frame])
        translation = reconstruction.cam_from_world_t[frame].reshape(3, 1).copy()
        _, rotation, translation = cv2.solvePnP(points[used], observed, K, None, rotation, translation,
                                                useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        projected, _ = cv2.projectPoints(points[used], rotation, translation, K, None)
        errors.append(np.linalg.norm(projected.reshape(-1, 2) - observed, axis=1))
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))


def consistency_and_oracle(result: DepthResult, truth: np.ndarray, valid: np.ndarray) -> dict:
    """Pose-fit RMS of the tracks of a propagated ``result`` with our and with the Kinect depth; oracle
    low-order corrections."""
    reconstruction = result.motion.reconstruction
    w = reconstruction.inverse_depth
    kinect_z, usable = _smooth_truth(truth, valid, reconstruction.reference_xy)
    usable &= w > 0
    kinect_w = np.where(usable, 1.0 / np.where(kinect_z > 0, kinect_z, 1.0), 1.0)
    out = {"tracks_used": int(usable.sum()), "tracks": int(len(w)),
           "pose_fit_rms_px": {"ours": _pose_fit_rms_px(result.motion, w, usable),
                               "kinect": _pose_fit_rms_px(result.motion, kinect_w, usable)},
           "propagated_bad_pct": _bad_pct(result.inverse_depth, truth, valid), "oracle_bad_pct": {}}
    height, width = truth.shape
    x, y = reconstruction.reference_xy[:, 0] / width - 0.5, reconstruction.reference_xy[:, 1] / height - 0.5
    gx, gy = np.meshgrid(np.arange(width) / width - 0.5, np.arange(height) / height - 0.5)
    dense = result.inverse_depth.astype(np.float64)
    models = {"affine in inverse depth": ([w, np.ones_like(w)], [dense, 1.0]),
              "affine and a tilt across the image": ([w, np.ones_like(w), x, y], [dense, 1.0, gx, gy])}
    for name, (sparse_terms, dense_terms) in models.items():
        A = np.stack(sparse_terms, axis=1)[usable]
        coefficients = np.linalg.lstsq(A, kinect_w[usable], rcond=None)[0]
        for _ in range(3):  # refit without the worst tracks
            residual = np.abs(A @ coefficients - kinect_w[usable])
            inliers = residual < 3.0 * np.median(residual)
            coefficients = np.linalg.lstsq(A[inliers], kinect_w[usable][inliers], rcond=None)[0]
        corrected = sum(c * term for c, term in zip(coefficients, dense_terms))
        out["oracle_bad_pct"][name] = _bad_pct(corrected, truth, valid)
    return out


def point_accuracy(points: SparseDepth, truth: np.ndarray, valid: np.ndarray,
                   bin_edges_m: np.ndarray | None = None) -> dict:
    """How far sparse inverse depths are from the Kinect depth, at the points where it is valid and smooth.

    The ratio is ours over the Kinect's, divided by its median (the gauge); reported overall and per bin of
    the Kinect depth (median ratio and its interquartile range). Bins: ``bin_edges_m`` (DEPTH_BINS + 1,) m,
    or the quantiles of these points' Kinect depths; a point outside them joins the nearest bin.
    """
    kinect_depth, usable = _smooth_truth(truth, valid, points.xy)
    usable &= points.inverse_depth > 0
    ratio = points.inverse_depth[usable] * kinect_depth[usable]
    ratio /= np.median(ratio)
    depth = kinect_depth[usable]
    edges = np.quantile(depth, np.linspace(0.0, 1.0, DEPTH_BINS + 1)) if bin_edges_m is None else bin_edges_m
    which = np.clip(np.searchsorted(edges, depth, side="right") - 1, 0, DEPTH_BINS - 1)
    bins = []
    for index, (near, far) in enumerate(zip(edges[:-1], edges[1:])):
        inside = which == index
        quartiles = np.percentile(ratio[inside], [25, 75])
        bins.append({"near_m": float(near), "far_m": float(far), "median_ratio": float(np.median(ratio[inside])),
                     "iqr": float(quartiles[1] - quartiles[0])})
    return {"points": int(len(points.xy)), "compared": int(usable.sum()),
            "median_error_pct": 100.0 * float(np.median(np.abs(ratio - 1.0))),
            "over_10pct_share": float(np.mean(np.abs(ratio - 1.0) > 0.1)), "by_depth": bins}


def point_oracles(burst: Burst, given: DepthResult, truth: np.ndarray, valid: np.ndarray) -> dict:
    """Bad pixels when the propagation gets the Kinect depth's values: at our points, and on a dense grid."""
    reference = burst.as_float().images[burst.reference]
    config = PipelineConfig().initial_depth
    height, width = truth.shape
    xy = given.initial.points.xy
    cols, rows = np.clip(np.round(xy).astype(int), 0, [width - 1, height - 1]).T
    known = valid[rows, cols] & (truth[rows, cols] > 0)
    at_points = propagated_depth(reference, xy[known], 1.0 / truth[rows[known], cols[known]].astype(np.float64), config)
    grid_rows, grid_cols = np.mgrid[ORACLE_GRID_PX // 2:height:ORACLE_GRID_PX, ORACLE_GRID_PX // 2:width:ORACLE_GRID_PX]
    known = valid[grid_rows, grid_cols] & (truth[grid_rows, grid_cols] > 0)
    grid_xy = np.stack([grid_cols[known], grid_rows[known]], axis=1).astype(np.float64)
    on_grid = propagated_depth(reference, grid_xy, 1.0 / truth[grid_rows, grid_cols][known].astype(np.float64), config)
    return {"ours_bad_pct": _bad_pct(given.inverse_depth, truth, valid),
            "kinect_at_our_points_bad_pct": _bad_pct(at_points, truth, valid),
            "kinect_grid_bad_pct": _bad_pct(on_grid, truth, valid), "grid_points": int(len(grid_xy))}


def _triangulated(motion, rotations: np.ndarray, translations: np.ndarray) -> tuple[np.ndarray, float]:
    """Inverse depths (P,) of the bundle-adjusted tracks with the given poses (linear least squares over their
    inlier observations) and the RMS reprojection error (px) they leave in the other frames."""
    reconstruction, tracks, K = motion.reconstruction, motion.tracks, motion.K
    rays = pixel_rays(K, reconstruction.reference_xy)  # (P, 3), z = 1
    normal, weight = np.zeros(len(rays)), np.zeros(len(rays))
    others = [f for f in range(len(rotations)) if f != reconstruction.reference]
    observed = tracks.xy[:, reconstruction.track_indices]  # (F, P, 2), NaN where a track was lost
    inliers = reconstruction.inliers & np.isfinite(observed).all(axis=-1)
    for frame in others:
        seen = pixel_rays(K, np.where(inliers[frame, :, None], observed[frame], 0.0))
        rotated = rays @ rotations[frame].T
        for axis in (0, 1):  # x = (R d + w t)_axis / (R d + w t)_z, linear in w after multiplying out
            slope = translations[frame][axis] - seen[:, axis] * translations[frame][2]
            offset = seen[:, axis] * rotated[:, 2] - rotated[:, axis]
            normal += inliers[frame] * slope * slope
            weight += inliers[frame] * slope * offset
    inverse_depth = weight / np.maximum(normal, 1e-30)
    errors = []
    for frame in others:
        moved = rays @ rotations[frame].T + inverse_depth[:, None] * translations[frame]
        errors.append(np.linalg.norm(project(K, moved) - observed[frame], axis=1)[inliers[frame]])
    return inverse_depth, float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))


def dataset_poses(burst: Burst, given: DepthResult, truth: np.ndarray, valid: np.ndarray) -> dict:
    """The propagated depth with 7-Scenes' poses (moved to the colour camera) in place of the bundle
    adjustment's: the tracks triangulated with them, then the grid samples and the propagation as usual."""
    rotations, translations = kinect.colour_cam_from_reference(pose_files(colour_files()), burst.reference,
                                                               kitchen_registration())
    ours = given.motion.reconstruction
    inverse_depth, rms_px = _triangulated(given.motion, rotations, translations)
    scale = float(np.median(1.0 / inverse_depth[inverse_depth > 0]))  # the gauge: median sparse depth 1
    reconstruction = dataclasses.replace(ours, cam_from_world_R=rotations, cam_from_world_t=translations / scale,
                                         inverse_depth=inverse_depth * scale, reprojection_rms_px=rms_px)
    config = PipelineConfig()
    floats = burst.as_float()
    points, _ = sparse_points(floats, reconstruction, config.initial_depth, config.track.equalization)
    dense = propagated_depth(floats.images[burst.reference], points.xy, points.inverse_depth, config.initial_depth)
    others = [f for f in range(burst.n_frames) if f != burst.reference]
    disagreement = rotation_angle(np.einsum("fji,fjk->fik", rotations[others], ours.cam_from_world_R[others]))
    our_points = point_accuracy(given.initial.points, truth, valid)
    edges = np.array([b["near_m"] for b in our_points["by_depth"]] + [our_points["by_depth"][-1]["far_m"]])
    return {"rotation_disagreement_deg": np.degrees(disagreement).tolist(),
            "ours": {"reprojection_rms_px": ours.reprojection_rms_px, "points": our_points,
                     "bad_pct": _bad_pct(given.inverse_depth, truth, valid)},
            "dataset": {"reprojection_rms_px": rms_px, "points": point_accuracy(points, truth, valid, edges),
                        "bad_pct": _bad_pct(dense, truth, valid)}}


def summarise(results: dict) -> dict:
    """The figures the report derives from the measurements: the registration's magnification and corner offset,
    the pose fits' ratio and difference, the oracle's best, the rotation disagreement's range."""
    focal = results["registration"]["colour_focal_px"]
    fits = results["consistency"]["pose_fit_rms_px"]
    oracle_best = min(results["consistency"]["oracle_bad_pct"].values())
    disagreement = results["poses"]["rotation_disagreement_deg"]
    return {"magnification": kinect.DEPTH_FOCAL_PX / focal,
            # a corner's distance from the principal point (400 px), times the focal lengths' relative difference
            "corner_offset_px": float(np.hypot(*kinect.PRINCIPAL_POINT)) * (1 - focal / kinect.DEPTH_FOCAL_PX),
            "pose_fit_ratio": fits["kinect"] / fits["ours"], "pose_fit_difference_px": fits["kinect"] - fits["ours"],
            "oracle_best_bad_pct": oracle_best,
            "oracle_gain_points": results["consistency"]["propagated_bad_pct"] - oracle_best,
            "rotation_disagreement_min_deg": min(disagreement), "rotation_disagreement_max_deg": max(disagreement)}


def main() -> None:
    args = argument_parser(__doc__).parse_args()  # no --quick: a full run takes minutes
    if not KITCHEN.is_dir():
        raise SystemExit(f"bench_kitchen: {KITCHEN} not found")
    burst, truth, valid = kitchen_burst(0.02, bracketed=True)
    given = _propagated(burst)
    measured = {"registration": dataclasses.asdict(kitchen_registration()),
                "protocols": protocols(burst, truth, valid, given), "captures": captures(given),
                "intrinsics": intrinsics(burst, truth, valid, given),
                "distortions": distortions(burst, truth, valid),
                "consistency": consistency_and_oracle(given, truth, valid),
                "point_oracles": point_oracles(burst, given, truth, valid),
                "poses": dataset_poses(burst, given, truth, valid)}
    print(json.dumps(measured, indent=2), flush=True)
    results = {
        "run": run_info(__name__),
        "settings": {"kitchen": shown_path(KITCHEN), "depth_focal_px": kinect.DEPTH_FOCAL_PX, "smooth_step": SMOOTH_STEP,
                     "smooth_window_px": SMOOTH_WINDOW_PX, "oracle_grid_px": ORACLE_GRID_PX, "depth_bins": DEPTH_BINS},
        "targets": {},  # a diagnosis: docs/depth.md states the kitchen's target
        **measured,
        "summary": summarise(measured),
    }
    report.write("kitchen", results, args.docs)


if __name__ == "__main__":
    main()
