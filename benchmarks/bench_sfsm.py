"""Structure from small motion on generated bursts: accuracy against ground truth, and speed.

For each burst (28 frames, 640x480): track once, then bundle-adjust with the
exact rotation model and with the paper's first-order model. Errors are
measured after aligning the unknown scale (see burstdepth.evaluation); the
translation direction is scale-free. Times are wall-clock medians of
``--repeats`` runs on this machine (tracking images already in memory).
Then the real kitchen frames of ../shared/data against 7-Scenes' poses, with
the default multi-start and the paper's single zero-motion start.

    python -m benchmarks.bench_sfsm            # writes docs/sfsm.md and docs/sfsm_results.json
"""

import numpy as np

from burstdepth.evaluation import motion_errors, pose_errors
from burstdepth.geometry.camera import intrinsics_matrix, project
from burstdepth.geometry.rotation import rotation_angle
from burstdepth.io import load_burst
from burstdepth.motion.bundle_adjust import BundleAdjustConfig, bundle_adjust
from burstdepth.motion.track import track
from burstdepth.synth import project_reference_points

from . import kinect, report
from .common import KITCHEN, SFSM_BURSTS, TARGETS, GeneratedBurst, argument_parser, median_time, run_info, shown_path


def _true_parallax_px(synthetic, points: np.ndarray) -> float:
    """The largest per-frame median parallax of the tracked points under the true motion, pixels.

    Parallax: the image motion due to translation alone, |pi(R X + t) - pi(R X)|.
    """
    rotated = np.einsum("fij,pj->fpi", synthetic.cam_from_world_R, points)
    moved = rotated + synthetic.cam_from_world_t[:, None]
    parallax = np.linalg.norm(project(synthetic.K, moved) - project(synthetic.K, rotated), axis=-1)
    return float(np.max(np.median(parallax, axis=1)))


def measure(spec: GeneratedBurst, repeats: int) -> dict:
    synthetic = spec.generate()
    burst = synthetic.to_burst()
    tracks, track_s = median_time(lambda: track(burst), repeats)
    points, _ = project_reference_points(synthetic, tracks.xy[tracks.reference])
    row = {
        "seed": spec.seed, "sigma": spec.sigma, "bracketed": spec.bracketed, "tracks": tracks.n_points,
        "track_s": track_s, "baseline_mm": 1000.0 * float(np.linalg.norm(synthetic.camera_centres, axis=1).max()),
        "parallax_px": _true_parallax_px(synthetic, points),
    }
    for model in ("exact", "first_order"):
        config = BundleAdjustConfig(rotation_model=model)
        reconstruction, ba_s = median_time(lambda: bundle_adjust(tracks, burst.K, config), repeats)
        # the truth along each point's (refined) reference ray
        true_points, _ = project_reference_points(synthetic, reconstruction.reference_xy)
        all_errors = motion_errors(
            reconstruction, synthetic.cam_from_world_R, synthetic.cam_from_world_t, 1.0 / true_points[:, 2]
        )
        errors = all_errors.summary()
        row[model] = {
            "translation_deg_per_frame": all_errors.translation_direction_deg.tolist(),
            "inverse_depth_pct_per_point": (100.0 * all_errors.inverse_depth_relative).tolist(),
            "rotation_deg_per_frame": all_errors.rotation_deg.tolist(),
            "points": reconstruction.n_points,
            "rms_px": reconstruction.reprojection_rms_px,
            "rotation_deg": errors["rotation_median_deg"],
            "translation_deg": errors["translation_direction_median_deg"],
            "inverse_depth_pct": errors["inverse_depth_median_rel_pct"],
            "bundle_adjust_s": ba_s,
        }
    return row


def measure_kitchen(repeats: int) -> dict | None:
    """SfSM on the 14 real kitchen frames against the 7-Scenes poses (camera-to-world files),
    with the default multi-start and with the paper's single zero-motion start."""
    if not KITCHEN.is_dir():
        return None
    files = kinect.colour_files()
    focal = kinect.kitchen_registration().colour_focal_px  # the colour camera's (benchmarks/kinect.py)
    burst = load_burst(files, intrinsics_matrix(focal, focal, *kinect.PRINCIPAL_POINT))
    tracks, track_s = median_time(lambda: track(burst), repeats)
    R_true, t_true = kinect.depth_cam_from_reference(kinect.pose_files(files), 0)
    result = {"frames": len(files), "focal_px": focal, "tracks": tracks.n_points, "track_s": track_s,
              "true_rotation_deg": [float(a) for a in np.degrees(rotation_angle(R_true[1:]))]}
    for name, multistart in (("multistart", True), ("zero_start", False)):
        config = BundleAdjustConfig(multistart=multistart)
        reconstruction, ba_s = median_time(lambda: bundle_adjust(tracks, burst.K, config), repeats)
        rotation_deg, translation_deg = pose_errors(reconstruction, R_true, t_true)
        result[name] = {
            "points": reconstruction.n_points, "rms_px": reconstruction.reprojection_rms_px,
            "rotation_error_deg": rotation_deg.tolist(),
            "translation_error_deg": translation_deg.tolist(),
            "bundle_adjust_s": ba_s,
        }
    return result


def summarise(rows: list[dict]) -> dict:
    """Worst and pooled figures of the exact model over the bursts, and the times."""
    exact = [row["exact"] for row in rows]
    totals = [row["track_s"] + e["bundle_adjust_s"] for row, e in zip(rows, exact)]
    return {
        "worst": {key: max(e[key] for e in exact) for key in ("rms_px", "rotation_deg", "translation_deg",
                                                              "inverse_depth_pct")},
        "pooled_median": {key: float(np.median(np.concatenate([e[f"{key}_per_{unit}"] for e in exact])))
                          for key, unit in (("rotation_deg", "frame"), ("translation_deg", "frame"),
                                            ("inverse_depth_pct", "point"))},
        "fewest_tracks": min(row["tracks"] for row in rows),
        "total_s_median": float(np.median(totals)), "total_s_worst": max(totals),
        "track_s_median": float(np.median([row["track_s"] for row in rows])),
        "bundle_adjust_s_median": float(np.median([e["bundle_adjust_s"] for e in exact])),
    }


def main() -> None:
    parser = argument_parser(__doc__, "first burst of each kind only")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per stage (median reported)")
    args = parser.parse_args()
    bursts = [SFSM_BURSTS[0], SFSM_BURSTS[3], SFSM_BURSTS[6]] if args.quick else SFSM_BURSTS
    rows = []
    for spec in bursts:
        rows.append(measure(spec, args.repeats))
        e = rows[-1]["exact"]
        print(f"{spec.name}: {rows[-1]['tracks']} tracks, RMS {e['rms_px']:.3f} px, rot {e['rotation_deg']:.4f}°, "
              f"trans {e['translation_deg']:.2f}°, w {e['inverse_depth_pct']:.2f} %, "
              f"{rows[-1]['track_s']:.2f} + {e['bundle_adjust_s']:.2f} s", flush=True)
    results = {"run": run_info(__name__), "settings": {"kitchen": shown_path(KITCHEN)}, "targets": TARGETS["sfsm"],
               "synthetic": rows, "kitchen": measure_kitchen(args.repeats), "summary": summarise(rows)}
    report.write("sfsm", results, args.docs)


if __name__ == "__main__":
    main()
