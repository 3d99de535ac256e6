"""The merge on bursts textured with real photographs: denoising, alignment against its bound, fusion, ghosts.

Issue 33's set: generated 28-frame VGA bursts whose surfaces are crops of the real captures in
../shared/data (benchmarks.photo_textures), through a small lens blur; σ 0.02 and 0.05, bracketed and
constant; scenes of objects, a weakly textured far wall behind near objects, and clutter; and two bursts
with an object moving across them (photo_textures.with_moving_object).

For each burst, against the generator's noise-free reference view (central crop, bench_align's):

- *denoised*: `burstdepth run`'s denoised reference (the default merge, pixel by pixel) minus the noisy
  reference frame's own PSNR (the gain), beside the *ideal* gain of a perfect merge (10 log10 of the
  frames' summed exposure gains, for shot noise) and the *true-geometry* gain (the same merge of frames
  warped with the generator's depth and poses); also over the whole image; and the same for `--merge
  tiles` on the same aligned frames, with its time;
- *aligned*: bench_align's aligned-frame PSNR (median over frames) and its true-geometry bound;
- *residual flow*: the same two measures, and the align stage's time, of our depth's warp without the
  sub-pixel residual flow (photo.align): how much of the denoised image's gap to the true-geometry merge
  the flow closes;
- *fused*: PSNR and SSIM of the exposure fusion against the same fusion (OpenCV's Mertens, our
  settings) of the noise-free reference view at every exposure level; beside it enfuse on
  align_image_stack's frames, and our Mertens on align_image_stack's frames (each level the mean of its
  aligned frames), when Hugin is installed;
- *moving objects* (one constant, one bracketed): inside the region the object covers in any frame, the
  PSNR of the denoised reference beside the reference frame's, and of the fusion against the noise-free
  fusion beside enfuse's;
- *time*: align + merge + fuse (`make_photographs` without the refocus) beside align_image_stack +
  enfuse, same run.

Pictures: 200 % crops of the real Samsung bracket and Flower clip: reference | ours (denoised, fused) |
align_image_stack + enfuse.

    python -m benchmarks.bench_merge --install-hugin   # docs/merge.md, docs/merge_results.json, docs/merge_*.png
"""

import dataclasses
import json
import subprocess
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from burstdepth.evaluation import psnr_db
from burstdepth.io import load_burst
from burstdepth.outputs import depth_from_inverse_depth, encode_image
from burstdepth.photo.align import AlignConfig, align, valid_mean
from burstdepth.photo.merge import exposure_levels, merge
from burstdepth.pipeline import estimate_depth, make_photographs

from . import report
from .bench_align import REAL, central, hugin_align_and_fuse, hugin_arguments, hugin_available, timed_photographs
from .common import run_info
from .photo_textures import PhotoBurst, with_moving_object

# seeds apart from the other benchmarks' (0-10, 100-114)
MERGE_BURSTS = (
    PhotoBurst(200, 0.02, True, "objects", photo=True),
    PhotoBurst(201, 0.02, False, "objects", photo=True),
    PhotoBurst(204, 0.02, False, "objects", photo=True),
    PhotoBurst(202, 0.05, True, "objects", photo=True),
    PhotoBurst(205, 0.05, True, "objects", photo=True),
    PhotoBurst(203, 0.05, False, "objects", photo=True),
    PhotoBurst(207, 0.02, True, "far_wall", photo=True),
    PhotoBurst(208, 0.05, False, "far_wall", photo=True),
    PhotoBurst(209, 0.05, True, "clutter", photo=True),
    PhotoBurst(210, 0.02, False, "clutter", photo=True),
)
MOVING_BURSTS = (PhotoBurst(206, 0.02, False, "objects", photo=True), PhotoBurst(211, 0.05, True, "objects", photo=True))
TARGETS = {"denoise_gain_db": 6.0, "never_below_db": 0.0, "below_bound_db": 0.3, "seconds": 1.5}
_SSIM_SIGMA = 1.5  # px: the Gaussian window of SSIM (Wang et al. 2004)
_CROP = (120, 160)  # px: the real captures' crops (rows, columns), shown at 200 %


def ssim(image: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """Mean SSIM (Wang et al. 2004, Gaussian window, luminance) of (H, W, 3) images in [0, 1] over the (H, W) mask."""
    x, y = image.mean(axis=-1).astype(np.float64), truth.mean(axis=-1).astype(np.float64)

    def blur(values):
        return cv2.GaussianBlur(values, (0, 0), _SSIM_SIGMA)

    mu_x, mu_y = blur(x), blur(y)
    var_x, var_y, cov = blur(x * x) - mu_x**2, blur(y * y) - mu_y**2, blur(x * y) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    index = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return float(index[mask].mean())


def mertens(images: list[np.ndarray]) -> np.ndarray:
    """Our exposure fusion's Mertens settings (photo.merge) on (H, W, 3) images in [0, 1]."""
    fusion = cv2.createMergeMertens(contrast_weight=1.0, saturation_weight=1.0, exposure_weight=1.0)
    codes = [np.round(255 * np.clip(image, 0, 1)).astype(np.uint8) for image in images]
    return np.clip(fusion.process(codes), 0.0, 1.0).astype(np.float32)


def level_members(ev: np.ndarray) -> list[np.ndarray]:
    """Frame indices of every exposure level of the generator's exposures, darkest first."""
    levels = exposure_levels(2.0**ev, 0.25)
    return [np.flatnonzero(levels == level) for level in sorted(set(levels.tolist()))]


def median_aligned_db(frames: np.ndarray, truth: np.ndarray, masks: np.ndarray) -> float:
    """Median over the frames but the reference (the first) of each (F, H, W, 3) frame's PSNR against its truth
    (F, H, W, 3) over its mask (F, H, W)."""
    return float(np.median([psnr_db(frames[i], truth[i], masks[i]) for i in range(1, len(frames))]))


def measure(spec: PhotoBurst, moving: bool) -> tuple[dict, dict]:
    synthetic, region = spec.generate(), None
    if moving:
        with_object = with_moving_object(synthetic, spec.seed)
        synthetic, region = with_object.burst, with_object.region
    burst = synthetic.to_burst()
    depth, photographs, seconds = timed_photographs(burst)
    aligned = photographs.aligned
    as_depth_sees = dataclasses.replace(burst, K=depth.motion.K)
    without_flow = AlignConfig(residual_flow=False)
    # the bound: the warp of the generator's geometry alone; beside ours, our geometry's warp without the flow
    bound = align(as_depth_sees, synthetic.true_reconstruction(), synthetic.depth, config=without_flow)
    start = time.perf_counter()
    unrefined = align(as_depth_sees, depth.motion.reconstruction, depth_from_inverse_depth(depth.inverse_depth),
                      depth.confidence, without_flow)
    unrefined_seconds = time.perf_counter() - start
    bound_images = bound.images()
    truth = synthetic.reference_at_exposure
    crop = central(truth.shape[1:3])
    reference = burst.images[burst.reference]
    ideal = 10 * np.log10(np.sum(synthetic.exposure_gain))
    row = {
        "name": spec.name + (" + moving object" if moving else ""), "seed": spec.seed, "sigma": spec.sigma,
        "bracketed": spec.bracketed, "scene_kind": spec.scene_kind, "moving": moving,
        "reference_db": psnr_db(reference, truth[0], crop),
        "denoised_db": psnr_db(photographs.merged.denoised, truth[0], crop),
        "true_geometry_denoised_db": psnr_db(merge(bound).denoised, truth[0], crop),
        "tiles_true_geometry_denoised_db": psnr_db(merge(bound, method="tiles").denoised, truth[0], crop),
        "ideal_gain_db": float(ideal),
        "whole_reference_db": psnr_db(reference, truth[0]),
        "whole_denoised_db": psnr_db(photographs.merged.denoised, truth[0]),
        "aligned_db": median_aligned_db(aligned.images(), truth, crop & aligned.valid & bound.valid),
        "true_geometry_db": median_aligned_db(bound_images, truth, crop & aligned.valid & bound.valid),
        "no_flow_denoised_db": psnr_db(merge(unrefined, burst.exposure_times_s).denoised, truth[0], crop),
        "no_flow_aligned_db": median_aligned_db(unrefined.images(), truth, crop & unrefined.valid & bound.valid),
        "no_flow_true_geometry_db": median_aligned_db(bound_images, truth, crop & unrefined.valid & bound.valid),
        "align_seconds": photographs.timings_s["align"], "no_flow_align_seconds": unrefined_seconds,
        "noise_shot": photographs.merged.noise.shot, "noise_floor": photographs.merged.noise.floor,
        "seconds": photographs.timings_s["align"] + photographs.timings_s["merge"],  # the merge times the fusion
        "photographs_seconds": seconds, "stage_seconds": photographs.timings_s,
    }
    start = time.perf_counter()
    tiles = merge(aligned, burst.exposure_times_s, method="tiles")
    row["tiles_merge_seconds"] = time.perf_counter() - start
    row["tiles_denoised_db"] = psnr_db(tiles.denoised, truth[0], crop)
    row["tiles_whole_denoised_db"] = psnr_db(tiles.denoised, truth[0])
    members = level_members(synthetic.ev)
    fused_truth = mertens([truth[m[0]] for m in members]) if len(members) > 1 else truth[0]
    row["fused_db"] = psnr_db(photographs.merged.fused, fused_truth, crop)
    row["fused_ssim"] = ssim(photographs.merged.fused, fused_truth, crop)
    if region is not None:
        row["region_reference_db"] = psnr_db(reference, truth[0], region)
        row["region_denoised_db"] = psnr_db(photographs.merged.denoised, truth[0], region)
        row["region_tiles_denoised_db"] = psnr_db(tiles.denoised, truth[0], region)
        row["region_fused_db"] = psnr_db(photographs.merged.fused, fused_truth, region)
    hugin, pictures = {}, {"truth": truth[0], "reference": reference, "denoised": photographs.merged.denoised,
                           "fused": photographs.merged.fused}
    if hugin_available():
        with tempfile.TemporaryDirectory() as folder:
            h_aligned, h_masks, h_fused, hugin = hugin_align_and_fuse(burst.images, Path(folder))
        h_levels = [valid_mean(h_aligned[m], h_masks[m]) for m in members]
        h_mertens = mertens(h_levels) if len(members) > 1 else h_levels[0]
        hugin.update(enfuse_db=psnr_db(h_fused, fused_truth, crop), enfuse_ssim=ssim(h_fused, fused_truth, crop),
                     mertens_db=psnr_db(h_mertens, fused_truth, crop),
                     mertens_ssim=ssim(h_mertens, fused_truth, crop),
                     aligned_db=median_aligned_db(h_aligned, truth, crop & h_masks & bound.valid))
        if region is not None:
            hugin["region_enfuse_db"] = psnr_db(h_fused, fused_truth, region)
        pictures["enfuse"] = h_fused
    row["hugin"] = hugin
    if region is not None:
        rows, columns = np.nonzero(region)
        pictures["window"] = (slice(rows.min(), rows.max() + 1), slice(columns.min(), columns.max() + 1))
    return row, pictures


def textured_window(image: np.ndarray, shape: tuple[int, int]) -> tuple[slice, slice]:
    """The window of this shape (rows, columns) with the most gradient energy, on a grid of quarter windows."""
    grey = cv2.cvtColor(np.float32(image), cv2.COLOR_RGB2GRAY)
    energy = cv2.Sobel(grey, cv2.CV_32F, 1, 0) ** 2 + cv2.Sobel(grey, cv2.CV_32F, 0, 1) ** 2
    rows, columns = shape
    best, where = -1.0, (0, 0)
    for top in range(0, max(1, image.shape[0] - rows + 1), rows // 4):
        for left in range(0, max(1, image.shape[1] - columns + 1), columns // 4):
            total = float(energy[top: top + rows, left: left + columns].sum())
            if total > best:
                best, where = total, (top, left)
    return slice(where[0], where[0] + rows), slice(where[1], where[1] + columns)


def enlarged_row(tiles: list[np.ndarray], window: tuple[slice, slice]) -> np.ndarray:
    """(2h, 2 n w, 3) uint8 BGR: the window of every (H, W, 3) RGB tile in [0, 1] at 200 %, side by side."""
    return np.hstack([cv2.resize(encode_image(tile[window], 8), None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
                      for tile in tiles])


def hugin_version() -> str | None:
    """The installed Debian packages hugin-tools and enfuse with their versions, or None."""
    try:
        listed = subprocess.run(["dpkg-query", "-W", "hugin-tools", "enfuse"], capture_output=True, text=True)
    except OSError:
        return None
    return ", ".join(" ".join(line.split()) for line in listed.stdout.splitlines()) or None


def real_crops(name: str, frames: list[Path], docs: Path) -> str:
    """docs/merge_<name>.png: 200 % crops of reference | our denoised | our fused | enfuse (when installed)."""
    burst = load_burst(frames, None).as_float()
    photographs = make_photographs(burst, estimate_depth(burst))
    reference = burst.images[burst.reference]
    window = textured_window(reference, _CROP)
    tiles = [reference, photographs.merged.denoised, photographs.merged.fused]
    if hugin_available():
        with tempfile.TemporaryDirectory() as folder:
            tiles.append(hugin_align_and_fuse(burst.images, Path(folder))[2])
    path = docs / f"merge_{name}.png"
    cv2.imwrite(str(path), enlarged_row(tiles, window))
    return path.name


def summarise(rows: list[dict]) -> dict:
    gains = [row["denoised_db"] - row["reference_db"] for row in rows]
    tiles = [row["tiles_denoised_db"] - row["reference_db"] for row in rows]
    return {"gain_db_min": min(gains), "gain_db_median": float(np.median(gains)),
            "tiles_gain_db_min": min(tiles), "tiles_gain_db_median": float(np.median(tiles)),
            "tiles_merge_seconds_median": float(np.median([row["tiles_merge_seconds"] for row in rows])),
            "below_bound_db_max": max(row["true_geometry_db"] - row["aligned_db"] for row in rows),
            "no_flow_below_bound_db_max": max(row["no_flow_true_geometry_db"] - row["no_flow_aligned_db"]
                                              for row in rows),
            "flow_gain_db_median": float(np.median([row["denoised_db"] - row["no_flow_denoised_db"] for row in rows])),
            "no_flow_gap_db_max": max(row["true_geometry_denoised_db"] - row["no_flow_denoised_db"] for row in rows),
            "flow_gap_db_max": max(row["true_geometry_denoised_db"] - row["denoised_db"] for row in rows),
            "flow_seconds_median": float(np.median([row["align_seconds"] - row["no_flow_align_seconds"]
                                                    for row in rows])),
            "seconds_median": float(np.median([row["seconds"] for row in rows]))}


def main() -> None:
    args = hugin_arguments(__doc__, "two bursts and the moving object, no real data (a smoke run)")
    rows = []
    for spec, moving in [(spec, False) for spec in (MERGE_BURSTS[:2] if args.quick else MERGE_BURSTS)] + [
            (spec, True) for spec in MOVING_BURSTS]:
        row, pictures = measure(spec, moving)
        rows.append(row)
        if moving:
            names = [name for name in ("truth", "reference", "denoised", "fused", "enfuse") if name in pictures]
            cv2.imwrite(str(args.docs / f"merge_moving_{spec.seed}.png"),
                        enlarged_row([pictures[name] for name in names], pictures["window"]))
        print(json.dumps(row), flush=True)
    real = {} if args.quick else {name: real_crops(name, frames, args.docs) for name, frames in REAL.items()
                                  if frames[0].exists()}
    results = {"run": run_info(__name__), "settings": {"hugin": hugin_version() if hugin_available() else None,
                                                       "real": real},
               "targets": TARGETS, "bursts": rows, "summary": summarise(rows)}
    report.write("merge", results, args.docs)


if __name__ == "__main__":
    main()
