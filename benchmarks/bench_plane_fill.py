"""The plane fill where the tracks miss the scene (burstdepth.depth.plane_fill, issue 35's failure mode 1).

Bursts: the far_wall family of benchmarks/photo_textures.py (photo-textured, 28 frames of 640x480, lens blur
0.6 px) and the same scenes with procedural textures (the test suite's far wall, at full size). Each runs
``estimate_depth(method="photometric")`` with the plane fill and without it (PhotometricConfig.plane_fill); a third
column fits the plane over the same untracked pixels through the generator's cameras instead of ours (an oracle:
how much of what is left the cameras cost), pasted into the depth without the fill. Bad pixels and RMSE as
docs/depth.md, over the image and over the wall's untracked pixels (the wall: truth beyond WALL_DEPTH_M); the
fill's seconds from the pipeline's timings.

    python -m benchmarks.bench_plane_fill   # docs/plane_fill.md and its JSON
"""

from dataclasses import replace

import cv2
import numpy as np

from burstdepth.depth.photometric import PhotometricConfig, with_noise_levels, working_frames
from burstdepth.depth.plane_fill import fit_plane, plane_inverse_depth
from burstdepth.evaluation import bad_pixel_mask, depth_errors
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth, untracked_pixels

from . import report
from .common import argument_parser, run_info
from .photo_textures import PHOTO_BURSTS, PhotoBurst

WALL_DEPTH_M = 2.5  # the far_wall scenes' near objects end at 2 m, the wall starts beyond 3 m
WORKING_SCALE = PhotometricConfig().scale


def true_camera_fill(synthetic, unfilled, untracked: np.ndarray) -> np.ndarray:
    """The unfilled inverse depth with its untracked pixels on the plane fitted through the generator's cameras,
    in our depth's gauge (the bundle-adjusted points' median ratio to the truth)."""
    truth = 1.0 / synthetic.depth
    points = unfilled.motion.reconstruction
    xy = np.round(points.reference_xy).astype(int)
    in_front = points.inverse_depth > 0
    rows = xy[in_front, 1].clip(0, truth.shape[0] - 1)
    columns = xy[in_front, 0].clip(0, truth.shape[1] - 1)
    gauge = float(np.median(truth[rows, columns] / points.inverse_depth[in_front]))
    frames = working_frames(synthetic.to_burst().as_float(), synthetic.true_reconstruction(), WORKING_SCALE)
    frames = with_noise_levels(frames, cv2.resize(unfilled.inverse_depth * np.float32(gauge), frames.size,
                                                  interpolation=cv2.INTER_AREA))
    region = cv2.resize(untracked.astype(np.uint8), frames.size, interpolation=cv2.INTER_NEAREST) > 0
    start = float(np.median(unfilled.inverse_depth[untracked])) * gauge
    plane = fit_plane(frames, region, start)
    if plane is None:
        return unfilled.inverse_depth
    filled = plane_inverse_depth(plane, untracked.shape, frames.size[0] / untracked.shape[1]) / np.float32(gauge)
    return np.where(untracked, filled, unfilled.inverse_depth)


def errors(inverse_depth: np.ndarray, truth: np.ndarray, wall_untracked: np.ndarray) -> dict:
    depth = depth_from_inverse_depth(inverse_depth)
    measured = depth_errors(depth, truth)
    return {"bad": measured.bad_pixel_rate, "rmse": measured.rmse,
            "bad_wall_untracked": float(bad_pixel_mask(depth, truth)[wall_untracked].mean())}


def measure(burst_spec: PhotoBurst) -> dict:
    synthetic = burst_spec.generate()
    burst = synthetic.to_burst()
    unfilled_config = replace(PipelineConfig(), photometric=PhotometricConfig(plane_fill=False))
    unfilled = estimate_depth(burst, config=unfilled_config, method="photometric")
    filled = estimate_depth(burst, method="photometric")
    untracked = untracked_pixels(filled)
    wall_untracked = untracked & (synthetic.depth > WALL_DEPTH_M)
    return {"burst": burst_spec.name, "untracked_share": float(untracked.mean()),
            "wall_share": float((synthetic.depth > WALL_DEPTH_M).mean()),
            "plane_fill_s": filled.timings_s.get("plane_fill", 0.0),
            "notes": [warning for warning in filled.warnings if "plane" in warning],
            "reliable": filled.reliable,
            "unfilled": errors(unfilled.inverse_depth, synthetic.depth, wall_untracked),
            "filled": errors(filled.inverse_depth, synthetic.depth, wall_untracked),
            "true_cameras": errors(true_camera_fill(synthetic, unfilled, untracked), synthetic.depth, wall_untracked)}


def main() -> None:
    args = argument_parser(__doc__).parse_args()
    photo = [burst for burst in PHOTO_BURSTS if burst.scene_kind == "far_wall"]
    procedural = [replace(burst, photo=False) for burst in photo]
    rows = []
    for burst_spec in photo + procedural:
        rows.append(measure(burst_spec))
        print(rows[-1], flush=True)
    report.write("plane_fill", {"run": run_info(__name__), "rows": rows, "wall_depth_m": WALL_DEPTH_M}, args.docs)


if __name__ == "__main__":
    main()
