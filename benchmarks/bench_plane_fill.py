"""The plane fill where the tracks miss the scene (burstdepth.depth.plane_fill, issue 35's failure mode 1).

Bursts: the far_wall family of benchmarks/photo_textures.py (photo-textured, 28 frames of 640x480, lens blur
0.6 px) and the same scenes with procedural textures (the test suite's far wall, at full size). Each runs
``estimate_depth(method="photometric")`` with the plane fill and without it (PhotometricConfig.plane_fill_radius 0); a third
column fits the plane over the same untracked pixels through the generator's cameras instead of ours (an oracle:
how much of what is left the cameras cost), pasted into the depth without the fill. Bad pixels and RMSE as
docs/depth.md, over the image and over the wall's filled pixels (the wall: truth beyond WALL_DEPTH_M); the
fill's seconds from the pipeline's timings. Then the fill's radius (PhotometricConfig.plane_fill_radius: the pixels farther
than this share of the long side from every sparse point are filled) against none, on far walls of seeds
HELD_OUT_SEEDS, apart from the family's: where the radius was chosen.

    python -m benchmarks.bench_plane_fill   # docs/plane_fill.md and its JSON
"""

from dataclasses import replace

import cv2
import numpy as np

from burstdepth.depth.photometric import PhotometricConfig, with_noise_levels, working_frames
from burstdepth.depth.plane_fill import fit_plane, plane_inverse_depth
from burstdepth.evaluation import bad_pixel_mask, depth_errors
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth, untracked_mask, untracked_pixels

from . import report
from .common import argument_parser, run_info, truth_gauge
from .photo_textures import PHOTO_BURSTS, PhotoBurst

WALL_DEPTH_M = 2.5  # the far_wall scenes' near objects end at 2 m, the wall starts beyond 3 m
SHIPPED = PhotometricConfig()
HELD_OUT_SEEDS = (130, 131, 132)
RADII = (0.0375, 0.05, 0.075)  # shares of the long side: 24, 32 and 48 px at 640x480


def with_fill_radius(radius: float) -> PipelineConfig:
    """The pipeline's settings with the plane fill's radius (0: no fill)."""
    return replace(PipelineConfig(), photometric=replace(SHIPPED, plane_fill_radius=radius))


UNFILLED = with_fill_radius(0.0)


def true_camera_fill(synthetic, unfilled, untracked: np.ndarray) -> np.ndarray:
    """The unfilled inverse depth with its (H, W) ``untracked`` pixels on the plane fitted through the generator's
    cameras, in our depth's gauge (the bundle-adjusted points' median ratio to the truth)."""
    gauge = truth_gauge(unfilled.motion.reconstruction, 1.0 / synthetic.depth)
    frames = working_frames(synthetic.to_burst().as_float(), synthetic.true_reconstruction(), SHIPPED.scale)
    frames = with_noise_levels(frames, cv2.resize(unfilled.inverse_depth * np.float32(gauge), frames.size,
                                                  interpolation=cv2.INTER_AREA))
    region = cv2.resize(untracked.astype(np.uint8), frames.size, interpolation=cv2.INTER_NEAREST) > 0
    start = float(np.median(unfilled.inverse_depth[untracked])) * gauge
    plane = fit_plane(frames, region, start)
    if plane is None:
        return unfilled.inverse_depth
    filled = plane_inverse_depth(plane, untracked.shape, frames.size[0] / untracked.shape[1]) / np.float32(gauge)
    return np.where(untracked, filled, unfilled.inverse_depth)


def errors(inverse_depth: np.ndarray, truth: np.ndarray, wall_filled: np.ndarray) -> dict:
    """Bad pixels and RMSE over the image, and bad pixels over the (H, W) ``wall_filled`` pixels."""
    depth = depth_from_inverse_depth(inverse_depth)
    measured = depth_errors(depth, truth)
    return {"bad": measured.bad_pixel_rate, "rmse": measured.rmse,
            "bad_wall_filled": float(bad_pixel_mask(depth, truth)[wall_filled].mean())}


def measure(burst_spec: PhotoBurst) -> dict:
    synthetic = burst_spec.generate()
    burst = synthetic.to_burst()
    unfilled = estimate_depth(burst, config=UNFILLED, method="photometric")
    filled = estimate_depth(burst, method="photometric")
    region = untracked_mask(filled.initial.points.xy, synthetic.depth.shape, SHIPPED.plane_fill_radius)
    wall_filled = region & (synthetic.depth > WALL_DEPTH_M)
    return {"burst": burst_spec.name, "untracked_share": float(untracked_pixels(filled).mean()),
            "filled_share": float(region.mean()), "wall_share": float((synthetic.depth > WALL_DEPTH_M).mean()),
            "plane_fill_s": filled.timings_s.get("plane_fill", 0.0),
            "notes": [warning for warning in filled.warnings if "plane" in warning],
            "reliable": filled.reliable,
            "unfilled": errors(unfilled.inverse_depth, synthetic.depth, wall_filled),
            "filled": errors(filled.inverse_depth, synthetic.depth, wall_filled),
            "true_cameras": errors(true_camera_fill(synthetic, unfilled, region), synthetic.depth, wall_filled)}


def radius_row(burst_spec: PhotoBurst) -> dict:
    """Bad pixels of one held-out burst without the fill and with each of RADII (a list in their order)."""
    synthetic = burst_spec.generate()
    burst = synthetic.to_burst()
    row = {"burst": burst_spec.name, "none": depth_errors(depth_from_inverse_depth(
        estimate_depth(burst, config=UNFILLED, method="photometric").inverse_depth), synthetic.depth).bad_pixel_rate,
           "by_radius": []}
    for radius in RADII:
        depth = estimate_depth(burst, config=with_fill_radius(radius), method="photometric").inverse_depth
        row["by_radius"].append(depth_errors(depth_from_inverse_depth(depth), synthetic.depth).bad_pixel_rate)
    return row


def main() -> None:
    args = argument_parser(__doc__).parse_args()
    photo = [burst for burst in PHOTO_BURSTS if burst.scene_kind == "far_wall"]
    procedural = [replace(burst, photo=False) for burst in photo]
    rows = []
    for burst_spec in photo + procedural:
        rows.append(measure(burst_spec))
        print(rows[-1], flush=True)
    held_out = [PhotoBurst(seed, 0.02, True, "far_wall", photo) for photo in (True, False) for seed in HELD_OUT_SEEDS]
    radius_rows = []
    for burst_spec in held_out:
        radius_rows.append(radius_row(burst_spec))
        print(radius_rows[-1], flush=True)
    report.write("plane_fill", {"run": run_info(__name__), "rows": rows, "wall_depth_m": WALL_DEPTH_M,
                                "radius": SHIPPED.plane_fill_radius, "radii": list(RADII), "radius_rows": radius_rows,
                                "radius_medians": {"none": float(np.median([row["none"] for row in radius_rows])),
                                                   "by_radius": np.median([row["by_radius"] for row in radius_rows],
                                                                          axis=0).tolist()}}, args.docs)


if __name__ == "__main__":
    main()
