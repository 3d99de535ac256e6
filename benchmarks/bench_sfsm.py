"""Structure from small motion on generated bursts: accuracy against ground truth, and speed.

For each burst (28 frames, 640x480): track once, then bundle-adjust with the
exact rotation model and with the paper's first-order model. Errors are
measured after aligning the unknown scale (see burstdepth.evaluation); the
translation direction is scale-free. Times are wall-clock medians of
``--repeats`` runs on this machine (tracking images already in memory).

    python benchmarks/bench_sfsm.py            # writes docs/sfsm.md and docs/sfsm_results.json
"""

import argparse
import json
from datetime import date
from pathlib import Path

import numpy as np

import kinect
from bench_depth import kitchen_registration
from timing import machine_description, median_time

from burstdepth.evaluation import motion_errors, pose_errors
from burstdepth.geometry.camera import intrinsics_matrix, project
from burstdepth.geometry.rotation import rotation_angle
from burstdepth.io import load_burst
from burstdepth.motion.bundle_adjust import BundleAdjustConfig, bundle_adjust
from burstdepth.motion.track import track
from burstdepth.synth import generate_burst, project_reference_points

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
KITCHEN = ROOT.parent / "shared" / "data" / "kitchen-7scenes"  # real Kinect frames with poses (optional)
# (seed, sigma, bracketed): bracketed at sigma 0.02 and 0.05, constant exposure at 0.02.
BURSTS = [(seed, 0.02, True) for seed in (0, 1, 2)] + [(seed, 0.05, True) for seed in (3, 4, 5)] + [
    (seed, 0.02, False) for seed in (6, 7, 8)
]
TARGETS = {"rms_px": 0.3, "rotation_deg": 0.02, "translation_deg": 3.0, "inverse_depth_pct": 3.0, "tracks": 500, "time_s": 1.0}



def _true_parallax_px(synthetic, points: np.ndarray) -> float:
    """The largest per-frame median parallax of the tracked points under the true motion, pixels.

    Parallax: the image motion due to translation alone, |pi(R X + t) - pi(R X)|.
    """
    rotated = np.einsum("fij,pj->fpi", synthetic.cam_from_world_R, points)
    moved = rotated + synthetic.cam_from_world_t[:, None]
    parallax = np.linalg.norm(project(synthetic.K, moved) - project(synthetic.K, rotated), axis=-1)
    return float(np.max(np.median(parallax, axis=1)))


def measure(seed: int, sigma: float, bracketed: bool, repeats: int) -> dict:
    synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
    burst = synthetic.to_burst()
    tracks, track_s = median_time(lambda: track(burst), repeats)
    points, _ = project_reference_points(synthetic, tracks.xy[tracks.reference])
    row = {
        "seed": seed, "sigma": sigma, "bracketed": bracketed, "tracks": tracks.n_points, "track_s": track_s,
        "baseline_mm": 1000.0 * float(np.linalg.norm(synthetic.camera_centres, axis=1).max()),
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
    files = sorted(KITCHEN.glob("frame-*.color.jpg"))
    focal = kitchen_registration().colour_focal_px  # the colour camera's (benchmarks/kinect.py)
    burst = load_burst(files, intrinsics_matrix(focal, focal, *kinect.PRINCIPAL_POINT))
    tracks, track_s = median_time(lambda: track(burst), repeats)
    R_true, t_true = kinect.depth_cam_from_reference([str(f).replace(".color.jpg", ".pose.txt") for f in files], 0)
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


def _kind(row: dict) -> str:
    return f"{'bracketed' if row['bracketed'] else 'constant'} σ={row['sigma']}"


def write_report(rows: list[dict], kitchen: dict | None, command: str) -> str:
    lines = [
        "# Structure from small motion: accuracy and speed",
        "",
        f"Generated bursts of 28 frames at 640x480 (`burstdepth.synth`), {date.today().isoformat()}, "
        f"{machine_description()}. Reproduce with `{command}`.",
        "",
        "Errors are medians over the frames (rotation: angle of R_true^T R; translation: angle between the "
        "true and estimated t) and over the sparse points (inverse depth: |s w - w_true| / w_true with s the "
        "median ratio), against the generator's exact ground truth. Times are wall-clock medians of repeated "
        "runs; frames already decoded in memory. *Baseline*: the largest distance of a camera centre from the "
        "reference's; *parallax*: the largest per-frame median image motion of the tracked points due to "
        "translation alone (true motion) — the signal that depth and translation are measured from.",
        "",
        f"Targets: reprojection RMS ≤ {TARGETS['rms_px']} px, rotation ≤ {TARGETS['rotation_deg']}°, "
        f"translation direction ≤ {TARGETS['translation_deg']}°, inverse depth ≤ {TARGETS['inverse_depth_pct']} %, "
        f"≥ {TARGETS['tracks']} tracks, tracking + bundle adjustment ≤ {TARGETS['time_s']} s.",
        "",
        "## Exact rotation model (the default)",
        "",
        "| burst | seed | baseline mm | parallax px | tracks | points | RMS px | rotation ° | translation ° | "
        "inv. depth % | track s | BA s | total s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        e = row["exact"]
        lines.append(
            f"| {_kind(row)} | {row['seed']} | {row['baseline_mm']:.1f} | {row['parallax_px']:.2f} | "
            f"{row['tracks']} | {e['points']} | {e['rms_px']:.3f} | "
            f"{e['rotation_deg']:.4f} | {e['translation_deg']:.2f} | {e['inverse_depth_pct']:.2f} | "
            f"{row['track_s']:.3f} | {e['bundle_adjust_s']:.3f} | {row['track_s'] + e['bundle_adjust_s']:.3f} |"
        )
    lines += [
        "",
        "## The paper's first-order rotation model against the exact one (same tracks)",
        "",
        "| burst | seed | RMS px exact / first-order | rotation ° exact / first-order | "
        "translation ° exact / first-order | inv. depth % exact / first-order |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        e, f = row["exact"], row["first_order"]
        lines.append(
            f"| {_kind(row)} | {row['seed']} | {e['rms_px']:.3f} / {f['rms_px']:.3f} | "
            f"{e['rotation_deg']:.4f} / {f['rotation_deg']:.4f} | {e['translation_deg']:.2f} / {f['translation_deg']:.2f} | "
            f"{e['inverse_depth_pct']:.2f} / {f['inverse_depth_pct']:.2f} |"
        )

    def worst(key, model="exact", reduce=max):
        return reduce(row[model][key] for row in rows)

    totals = [row["track_s"] + row["exact"]["bundle_adjust_s"] for row in rows]
    lines += [
        "",
        "## Summary (exact model, over all bursts)",
        "",
        f"- worst reprojection RMS {worst('rms_px'):.3f} px; worst per-burst median rotation error "
        f"{worst('rotation_deg'):.4f}°; worst translation-direction error {worst('translation_deg'):.2f}°; "
        f"worst inverse-depth error {worst('inverse_depth_pct'):.2f} %",
        "- pooled over all bursts: median rotation error "
        f"{np.median(np.concatenate([r['exact']['rotation_deg_per_frame'] for r in rows])):.4f}°, median "
        f"translation-direction error {np.median(np.concatenate([r['exact']['translation_deg_per_frame'] for r in rows])):.2f}°, "
        f"median inverse-depth error {np.median(np.concatenate([r['exact']['inverse_depth_pct_per_point'] for r in rows])):.2f} %",
        f"- fewest tracks {min(row['tracks'] for row in rows)}; tracking + bundle adjustment median "
        f"{np.median(totals):.3f} s, worst {max(totals):.3f} s "
        f"(tracking median {np.median([r['track_s'] for r in rows]):.3f} s, "
        f"bundle adjustment median {np.median([r['exact']['bundle_adjust_s'] for r in rows]):.3f} s)",
        "",
    ]
    focal = f"{kitchen['focal_px']:.0f} px" if kitchen else "-"
    lines += [f"## Real frames: 7-Scenes kitchen (14 frames, Kinect v1, 640x480, fx = fy = {focal})", ""]
    if kitchen is None:
        lines += [f"Skipped: {KITCHEN} not found.", ""]
    else:
        multi, zero = kitchen["multistart"], kitchen["zero_start"]
        lines += [
            f"{kitchen['tracks']} tracks. Default (multi-start): {multi['points']} points, reprojection RMS "
            f"{multi['rms_px']:.3f} px, {kitchen['track_s']:.2f} + {multi['bundle_adjust_s']:.2f} s. The paper's "
            f"single zero-motion start: {zero['points']} points, RMS {zero['rms_px']:.3f} px. Errors against the "
            "dataset's poses (KinectFusion, of the depth camera; the colour camera sits a few centimetres away, "
            "and its focal length was fitted with the registration of the depth to the colour images, "
            "benchmarks/kinect.py; before 2026-12-17 this benchmark used 7-Scenes' 585 px, the depth camera's):",
            "",
            "| frame | true rotation ° | rotation error ° multi-start / zero start | "
            "translation direction error ° multi-start / zero start |",
            "|---|---|---|---|",
        ]
        for i, true in enumerate(kitchen["true_rotation_deg"]):
            lines.append(
                f"| {i + 1} | {true:.2f} | {multi['rotation_error_deg'][i]:.2f} / {zero['rotation_error_deg'][i]:.2f} | "
                f"{multi['translation_error_deg'][i]:.1f} / {zero['translation_error_deg'][i]:.1f} |"
            )
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per stage (median reported)")
    parser.add_argument("--quick", action="store_true", help="first burst of each kind only")
    args = parser.parse_args()
    bursts = [BURSTS[0], BURSTS[3], BURSTS[6]] if args.quick else BURSTS
    rows = []
    for seed, sigma, bracketed in bursts:
        rows.append(measure(seed, sigma, bracketed, args.repeats))
        e = rows[-1]["exact"]
        print(f"{_kind(rows[-1])} seed {seed}: {rows[-1]['tracks']} tracks, RMS {e['rms_px']:.3f} px, "
              f"rot {e['rotation_deg']:.4f}°, trans {e['translation_deg']:.2f}°, w {e['inverse_depth_pct']:.2f} %, "
              f"{rows[-1]['track_s']:.2f} + {e['bundle_adjust_s']:.2f} s", flush=True)
    kitchen = measure_kitchen(args.repeats)
    command = "python benchmarks/bench_sfsm.py" + (" --quick" if args.quick else "")
    DOCS.mkdir(exist_ok=True)
    (DOCS / "sfsm_results.json").write_text(json.dumps({"synthetic": rows, "kitchen": kitchen}, indent=2))
    (DOCS / "sfsm.md").write_text(write_report(rows, kitchen, command))
    print(f"wrote {DOCS / 'sfsm.md'}")


if __name__ == "__main__":
    main()
