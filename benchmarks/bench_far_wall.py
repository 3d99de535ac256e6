"""What the frames say about a weakly textured far wall (issue 35, failure mode 1): an oracle over the photometric cost.

On the far_wall bursts of benchmarks/photo_textures.py the photometric depth is wrong over most of the wall
(docs/photometric_families.md). This asks whether any aggregation of the photometric stage's per-pixel cost
(burstdepth.depth.photometric.pixel_cost, pooled over 3x3 px as the stage pools it) could read the wall, and
whether the cameras are what stops it. The wall's pixels are given by the truth (depth beyond WALL_DEPTH_M), and
for each of four inputs — our cameras (the bundle adjustment's, and as --method photometric refines them) and the
noisy frames, the generator's cameras and the noisy frames, the generator's cameras and the noise-free frames — it
measures the share of wall pixels whose least-cost label is
within 10 % of the true inverse depth, per pixel and after a box of BOX_PX px, and the best single plane over the
whole wall (inverse depth affine in the pixel coordinates, the truth's own form), searched over the cost volume:
its median relative error on the wall. Labels: LABELS inverse depths from 0 to 1.15 times the nearest true one,
in the truth's units (our cameras' gauge scaled by the sparse points' median ratio to the truth).

    python -m benchmarks.bench_far_wall    # docs/far_wall.md and its JSON
"""

from dataclasses import replace

import cv2
import numpy as np

from burstdepth.depth.photometric import (
    PhotometricConfig,
    pooled_costs,
    sub_label_winner,
    with_noise_levels,
    working_frames,
)
from burstdepth.pipeline import estimate_depth

from . import report
from .common import argument_parser, run_info, truth_gauge
from .photo_textures import PHOTO_BURSTS

WALL_DEPTH_M = 2.5  # the far_wall scenes' near layer ends at 2 m, the wall starts at 3.3 m
LABELS = 64
BOX_PX = 33  # at the working scale (0.5): 66 px of the frame
PLANE_PIXELS = 20000  # wall pixels the plane search evaluates (a fixed random subset)
SLOPES = np.linspace(-0.3, 0.3, 13)  # plane slopes tried, inverse depth per image width
OFFSET_STEPS = np.linspace(-3.0, 3.0, 13)  # plane offsets tried around the best fronto-parallel one, label steps
WITHIN = 0.1  # a label within this share of the true inverse depth is right


def best_plane(volume: np.ndarray, labels: np.ndarray, wall: np.ndarray) -> np.ndarray:
    """(h, w) the inverse depth, in label units of ``labels``, of the plane of least mean cost over the wall."""
    height, width, n_labels = volume.shape
    rows, cols = np.nonzero(wall)
    pick = np.random.default_rng(0).choice(len(rows), min(PLANE_PIXELS, len(rows)), replace=False)
    rows, cols = rows[pick], cols[pick]
    x, y = (cols - width / 2) / width, (rows - height / 2) / width
    step = labels[1] - labels[0]

    def mean_cost(slope_x: float, slope_y: float, offset: float) -> float:
        position = np.clip((offset + slope_x * x + slope_y * y) / step, 0.0, n_labels - 1.001)
        low = np.floor(position).astype(int)
        share = position - low
        return float(((1 - share) * volume[rows, cols, low] + share * volume[rows, cols, low + 1]).mean())

    fronto = min(labels, key=lambda label: mean_cost(0.0, 0.0, label))
    _, slope_x, slope_y, offset = min((mean_cost(a, b, fronto + d * step), a, b, fronto + d * step)
                                      for a in SLOPES for b in SLOPES for d in OFFSET_STEPS)
    grid_x, grid_y = np.meshgrid((np.arange(width) - width / 2) / width, (np.arange(height) - height / 2) / width)
    return offset + slope_x * grid_x + slope_y * grid_y


def measure(burst_spec) -> dict:
    synthetic = burst_spec.generate()
    burst = synthetic.to_burst()
    truth = (1.0 / synthetic.depth).astype(np.float32)
    ours = estimate_depth(burst, method="photometric")
    assert ours.motion.frames is None or len(ours.motion.frames) == burst.n_frames, "a frame was left out"
    reconstruction = ours.motion.bundle_adjusted
    gauge = truth_gauge(reconstruction, truth)
    labels = np.linspace(0.0, 1.15 * float(truth.max()), LABELS)  # truth's units
    noise_free = replace(burst, images=synthetic.clean.astype(np.float32))
    inputs = {"our cameras, noisy frames": (burst, reconstruction, ours.inverse_depth, gauge),
              "our cameras refined, noisy frames": (burst, ours.motion.reconstruction, ours.inverse_depth, gauge),
              "true cameras, noisy frames": (burst, synthetic.true_reconstruction(), truth, 1.0),
              "true cameras, noise-free frames": (noise_free, synthetic.true_reconstruction(), truth, 1.0)}
    row = {"burst": burst_spec.name, "wall_share": float((synthetic.depth > WALL_DEPTH_M).mean()), "inputs": []}
    for name, (frames_of, cameras, start, to_truth) in inputs.items():
        frames = working_frames(frames_of, cameras, 0.5)
        frames = with_noise_levels(frames, cv2.resize(start.astype(np.float32), frames.size,
                                                      interpolation=cv2.INTER_AREA))
        volume = pooled_costs(frames, labels / to_truth, PhotometricConfig().cost_cap)
        true_small = cv2.resize(truth, frames.size, interpolation=cv2.INTER_AREA)
        wall = cv2.resize((synthetic.depth > WALL_DEPTH_M).astype(np.uint8), frames.size,
                          interpolation=cv2.INTER_NEAREST) > 0

        def right(inverse_depth: np.ndarray) -> float:
            return float(np.mean(np.abs(inverse_depth[wall] - true_small[wall]) <= WITHIN * true_small[wall]))

        boxed = np.stack([cv2.blur(volume[..., k], (BOX_PX, BOX_PX)) for k in range(LABELS)], axis=-1)
        plane = best_plane(volume, labels, wall)
        curve = volume[wall].mean(axis=0)
        row["inputs"].append({
            "input": name,
            "pixel_right": right(sub_label_winner(volume, labels)),
            "box_right": right(sub_label_winner(boxed, labels)),
            "plane_error": float(np.median(np.abs(plane[wall] - true_small[wall]) / true_small[wall])),
            "wall_contrast": float((curve[0] - curve.min()) / curve.min()),  # at infinity against the best label
        })
    return row


def main() -> None:
    args = argument_parser(__doc__).parse_args()
    rows = []
    for burst_spec in (burst for burst in PHOTO_BURSTS if burst.scene_kind == "far_wall"):
        rows.append(measure(burst_spec))
        print(rows[-1], flush=True)
    report.write("far_wall", {"run": run_info(__name__), "rows": rows, "box_px": BOX_PX, "within": WITHIN,
                              "labels": LABELS}, args.docs)


if __name__ == "__main__":
    main()
