"""The pipeline's method "photometric" against "propagation" on every generated and photo-textured burst (issue 35).

Each burst is one ``estimate_depth(method="photometric")`` run: its propagated depth (DepthResult.initial, what
``--method propagation`` returns) and its photometric depth share the cameras. Bursts: the 8 generated ones
of docs/depth.md (polygon textures) and the 15 of benchmarks/photo_textures.py, three per family (crops of
the real captures in ../shared/data as textures, or weakly textured walls, thin poles and clutter; a lens
blur of 0.6 px); apart from them, the real kitchen frames of docs/depth.md (simulated noise 0.02 and bracketing,
the Kinect depth registered to the colour camera as the truth: benchmarks/kinect.py). Bad pixels and RMSE as
docs/depth.md (burstdepth.evaluation.depth_errors); the shares of the pixels where the two depths part by more
than the reliability check allows and of those no tracked point comes near (burstdepth.pipeline.disagreeing_share,
untracked_pixels); the confidence split at 0.5; the photometric stage's
seconds from the pipeline's own timings; on the generated bursts, the bundle adjustment's and the photometrically
refined cameras' errors against the generator's (burstdepth.evaluation.pose_errors); and where an object moves
across two bursts of docs/merge.md, the confidence there.

    python -m benchmarks.bench_photometric_families          # docs/photometric_families.md and its JSON
    python -m benchmarks.bench_photometric_families --quick  # the first burst of each set
"""

import numpy as np

from burstdepth.evaluation import bad_pixel_mask, depth_errors, pose_errors
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import disagreeing_share, estimate_depth, untracked_pixels
from burstdepth.types import Burst

from . import report
from .bench_merge import MOVING_BURSTS
from .bench_photometric_confidence import CONFIDENT_LEVEL, band_counts, band_rows
from .common import CONFIDENT, DEPTH_BURSTS, TARGETS, argument_parser, run_info
from .kinect import kitchen_burst
from .photo_textures import PHOTO_BURSTS, with_moving_object


def camera_errors(reconstruction, true_R: np.ndarray, true_t: np.ndarray) -> dict:
    """Median and largest rotation and translation-direction errors of the frames, degrees."""
    rotation, direction = pose_errors(reconstruction, true_R, true_t)
    return {"rotation_median": float(np.median(rotation)), "rotation_max": float(rotation.max()),
            "direction_median": float(np.median(direction)), "direction_max": float(direction.max())}


def measure(name: str, family: str, burst: Burst, truth: np.ndarray, valid: np.ndarray | None = None,
            true_cameras: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Propagation and photometric depth of one burst, their errors against the (H, W) truth where ``valid``,
    the confidence split, the seconds, and with the (F, 3, 3) rotations and (F, 3) translations of
    ``true_cameras`` the bundle adjustment's and the refined cameras' errors."""
    result = estimate_depth(burst, method="photometric")
    propagation = depth_errors(depth_from_inverse_depth(result.initial.inverse_depth), truth, valid)
    photometric = depth_errors(depth_from_inverse_depth(result.inverse_depth), truth, valid)
    row = {"burst": name, "family": family, "propagation": propagation.bad_pixel_rate,
           "photometric": photometric.bad_pixel_rate, "rmse_ratio": photometric.rmse / propagation.rmse,
           "photometric_s": result.timings_s["photometric"],
           "cameras_s": result.timings_s.get("photometric_cameras", 0.0), "warnings": list(result.warnings),
           "disagreeing_share": disagreeing_share(result),
           "untracked_share": float(untracked_pixels(result).mean()),
           "confidence_mean": None, "confident_share": None, "bad_among_confident": None}
    motion = result.motion
    if true_cameras is not None and motion.frames == tuple(range(burst.n_frames)):
        row["cameras_refined"] = motion.cameras_refined
        adjusted = motion.reconstruction if motion.bundle_adjusted is None else motion.bundle_adjusted
        row["bundle_adjustment"] = camera_errors(adjusted, *true_cameras)
        row["refined"] = camera_errors(motion.reconstruction, *true_cameras)
    if result.confidence is not None:
        confident = result.confidence >= CONFIDENT
        bad = bad_pixel_mask(depth_from_inverse_depth(result.inverse_depth), truth, valid)
        evaluated = truth > 0 if valid is None else valid & (truth > 0)
        confident &= evaluated
        band_pixels, band_bad = band_counts(result.confidence[evaluated], bad[evaluated])
        row.update(confidence_mean=float(result.confidence.mean()), confident_share=float(confident.mean()),
                   bad_among_confident=float(bad[confident].mean()) if confident.any() else None,
                   band_pixels=band_pixels, band_bad=band_bad)
    return row


def confidence_bands(rows: list[dict], kitchen: dict) -> dict:
    """By confidence band, the share of the evaluated pixels in it and the share of those within the bad-pixel
    metric's tolerance: pooled over the bursts outside the far_wall family (where the wall fails, the metric's
    scale is the wall's and every pixel's error with it), over the far_wall bursts, and on the kitchen."""
    def pooled(members: list[dict]) -> list[dict]:
        return band_rows(*(np.sum([row[counts] for row in members], axis=0) for counts in ("band_pixels", "band_bad")))

    measured = [row for row in rows if "band_pixels" in row]
    groups = {"other families": [row for row in measured if "far_wall" not in row["family"]],
              "far_wall": [row for row in measured if "far_wall" in row["family"]],
              "kitchen": [kitchen] if "band_pixels" in kitchen else []}
    return {name: pooled(members) for name, members in groups.items() if members}


def camera_summary(rows: list[dict]) -> dict:
    """Over the bursts: the median of each burst's median errors, before and after the refinement (all bursts and
    those of σ 0.05), and how many bursts the refinement made worse."""
    def median_of(cameras: str, error: str, subset: list[dict]) -> float:
        return float(np.median([row[cameras][error] for row in subset]))

    noisy = [row for row in rows if "σ=0.05" in row["burst"]]
    return {
        **{f"{error}_{cameras}": median_of(cameras, error, rows) for cameras in ("bundle_adjustment", "refined")
           for error in ("rotation_median", "direction_median")},
        **{f"noisy_direction_{cameras}": median_of(cameras, "direction_median", noisy)
           for cameras in ("bundle_adjustment", "refined")},
        "n_noisy": len(noisy),
        **{f"worse_{error}": sum(row["refined"][error] > row["bundle_adjustment"][error] for row in rows)
           for error in ("rotation_median", "direction_median")},
        "cameras_s_median": float(np.median([row["cameras_s"] for row in rows])),
    }


def reliability_summary(rows: list[dict]) -> dict:
    """How many far_wall bursts and how many others the pipeline flagged, their bad pixels, and how far the two
    groups' shares of untracked and disagreeing pixels lie apart."""
    far_wall = [row for row in rows if "far_wall" in row["family"]]
    others = [row for row in rows if "far_wall" not in row["family"]]
    bad = sorted(100 * row["photometric"] for row in far_wall)
    return {"n_far_wall": len(far_wall), "flagged_far_wall": sum(bool(row["warnings"]) for row in far_wall),
            "far_wall_bad_range": f"{bad[0]:.1f}-{bad[-1]:.1f}" if bad else "-",
            "n_others": len(others), "flagged_others": sum(bool(row["warnings"]) for row in others),
            "others_bad_worst": max((row["photometric"] for row in others), default=float("nan")),
            "others_apart_worst": max((row["disagreeing_share"] for row in others), default=float("nan")),
            "far_wall_untracked_least": min((row["untracked_share"] for row in far_wall), default=float("nan")),
            "others_untracked_worst": max((row["untracked_share"] for row in others), default=float("nan"))}


def network_method_row(name: str, burst: Burst, truth: np.ndarray) -> dict:
    """``--method dmvs``'s bad pixels, confident share (confidence 0.3 or more, the reliability check's level) over
    the image and over its untracked pixels, and warnings on one burst."""
    result = estimate_depth(burst, method="dmvs")
    untracked = untracked_pixels(result)
    confident = result.confidence >= CONFIDENT_LEVEL
    return {"burst": name, "bad": depth_errors(depth_from_inverse_depth(result.inverse_depth), truth).bad_pixel_rate,
            "confident_share": float(confident.mean()), "untracked_share": float(untracked.mean()),
            "untracked_confident_share": float(confident[untracked].mean()) if untracked.any() else None,
            "warnings": list(result.warnings)}


def moving_object_confidence(spec) -> dict:
    """Where an object moves across the burst (benchmarks.photo_textures.with_moving_object): the photometric
    confidence in the pixels it covers in any frame and elsewhere, the share of those pixels of confidence at least
    CONFIDENT, and how many of these are bad against the static scene's depth (a pixel the object covers in some
    frames but not in the reference has the scene's depth there; where it covers the reference, no depth fits
    every frame)."""
    moving = with_moving_object(spec.generate(), spec.seed)
    result = estimate_depth(moving.burst.to_burst(), method="photometric")
    region, confidence = moving.region, result.confidence
    confident = confidence >= CONFIDENT
    bad = bad_pixel_mask(depth_from_inverse_depth(result.inverse_depth), moving.burst.depth)
    return {"burst": f"{spec.name} + moving object", "region_share": float(region.mean()),
            "region_confidence": float(confidence[region].mean()),
            "elsewhere_confidence": float(confidence[~region].mean()),
            "region_confident_share": float(confident[region].mean()),
            "region_bad_among_confident": float(bad[region & confident].mean()) if (region & confident).any() else None}


def main() -> None:
    args = argument_parser(__doc__, "the first burst of each set").parse_args()
    sets = [(burst, "generated (docs/depth.md)") for burst in DEPTH_BURSTS]
    sets += [(burst, burst.kind) for burst in PHOTO_BURSTS]
    if args.quick:
        sets = [sets[0], (PHOTO_BURSTS[0], PHOTO_BURSTS[0].kind)]
    rows, network_rows = [], []
    for generated, family in sets:
        synthetic = generated.generate()
        rows.append(measure(generated.name, family, synthetic.to_burst(), synthetic.depth,
                            true_cameras=(synthetic.cam_from_world_R, synthetic.cam_from_world_t)))
        print(rows[-1], flush=True)
        network_rows.append(network_method_row(generated.name, synthetic.to_burst(), synthetic.depth))
        rows[-1]["dmvs"] = network_rows[-1]["bad"]
        print(network_rows[-1], flush=True)
    kitchen = measure("kitchen, bracketed σ=0.02", "kitchen", *kitchen_burst(0.02, bracketed=True))
    print(kitchen, flush=True)
    moving = [moving_object_confidence(spec) for spec in MOVING_BURSTS]
    print(moving, flush=True)
    families = {}
    for row in rows:
        families.setdefault(row["family"], []).append(row)
    summary = {
        "families": [{"family": name, "propagation": float(np.median([r["propagation"] for r in members])),
                      "photometric": float(np.median([r["photometric"] for r in members])),
                      "rmse_ratio": float(np.median([r["rmse_ratio"] for r in members])), "n": len(members)}
                     for name, members in families.items()],
        **{f"{design}_{statistic}": float(function([row[design] for row in rows]))
           for design in ("propagation", "dmvs", "photometric", "rmse_ratio", "photometric_s")
           for statistic, function in (("median", np.median), ("worst", np.max))},
        "better": sum(row["photometric"] < row["propagation"] for row in rows),
        "better_than_dmvs": sum(row["photometric"] < row["dmvs"] for row in rows),
        "rmse_within_target": sum(row["rmse_ratio"] <= TARGETS["depth"]["rmse_ratio"] for row in rows),
        "cameras": camera_summary([row for row in rows if "refined" in row]),
        **reliability_summary(rows),
    }
    report.write("photometric_families", {"run": run_info(__name__), "targets": TARGETS["depth"], "rows": rows,
                                          "summary": summary, "n_bursts": len(rows), "kitchen": kitchen,
                                          "moving": moving,
                                          "dmvs_far_wall": [row for row in network_rows if "far_wall" in row["burst"]],
                                          "confidence_bands": confidence_bands(rows, kitchen)}, args.docs)


if __name__ == "__main__":
    main()
