"""Depth-based alignment, burst denoising and exposure fusion against a global-homography alignment.

Generated bursts with parallax (28 frames, 640x480; bracketed at sigma 0.02 and
constant exposure at sigma 0.05), against the generator's noise-free renders of
the reference view at each frame's exposure, in a central crop (1/8 of each
side cut off), ignoring clipped pixels, pixels the alignment marks invalid and
pixels the true geometry shows occluded in the frame.

- *ours*: `burstdepth run`'s alignment (depth + full pose, bicubic, with the sub-pixel residual flow);
- *homography*: one homography per frame fitted (OpenCV, RANSAC 1 px) to the
  pipeline's own feature tracks, bicubic warp: what a homography aligner does;
- *align_image_stack* (Hugin) when installed; skipped otherwise, with a notice;
- *true geometry*: our warp with the generator's depth and poses (no residual
  flow), the bound of any depth-based alignment of the same frames.

Denoised: PSNR of the merged reference against the noise-free render, beside the
reference frame's own PSNR. Times: alignment + exposure normalisation +
denoising + fusion, wall seconds, frames in memory. Pictures of the real
bracket and clip of ../shared/data: reference, denoised, fused.

    python -m benchmarks.bench_align --install-hugin   # writes docs/align.md, docs/align_results.json, docs/align_*.png
"""

import argparse
import dataclasses
import json
import shutil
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
from burstdepth.pipeline import DepthResult, Photographs, PipelineConfig, estimate_depth, make_photographs
from burstdepth.types import Burst

from . import report
from .common import ALIGN_BURSTS, FLOWER, SAMSUNG_BRACKET, TARGETS, GeneratedBurst, argument_parser, run_info
from .plotting import picture_row

REAL = {"bracket-samsung": [SAMSUNG_BRACKET], "flower": [FLOWER]}


def central(shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool, True inside the central crop."""
    height, width = shape
    mask = np.zeros(shape, bool)
    mask[height // 8: height - height // 8, width // 8: width - width // 8] = True
    return mask


def homography_align(burst, tracks) -> np.ndarray:
    """(F, H, W, 3) frames warped onto the reference by per-frame RANSAC homographies of the tracks."""
    height, width = burst.images.shape[1:3]
    ref = tracks.reference
    out = burst.images.copy()
    for i in range(burst.n_frames):
        if i == ref:
            continue
        seen = tracks.visible[i] & tracks.visible[ref]
        H, _ = cv2.findHomography(tracks.xy[i][seen].astype(np.float32), tracks.xy[ref][seen].astype(np.float32),
                                  cv2.RANSAC, 1.0)
        out[i] = np.clip(cv2.warpPerspective(burst.images[i], H, (width, height), flags=cv2.INTER_CUBIC,
                                             borderMode=cv2.BORDER_REPLICATE), 0.0, 1.0)
    return out


def hugin_available() -> bool:
    return shutil.which("align_image_stack") is not None and shutil.which("enfuse") is not None


def install_hugin() -> None:
    """Install Debian's hugin-tools and enfuse (the benchmark's own set-up; needs root and apt)."""
    if hugin_available() or shutil.which("apt-get") is None:
        return
    subprocess.run(["apt-get", "install", "-y", "hugin-tools", "enfuse"], check=False, capture_output=True)


def hugin_align_and_fuse(images: np.ndarray, folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """align_image_stack -m -a + enfuse on (F, H, W, 3) frames in [0, 1], in the given order.

    Returns:
        aligned (F, H, W, 3) in [0, 1], their alpha masks (F, H, W) bool, the fused image, seconds of each tool.
    """
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i, image in enumerate(images):
        name = folder / f"f{i:03d}.png"
        cv2.imwrite(str(name), cv2.cvtColor(np.round(255 * image).astype(np.uint8), cv2.COLOR_RGB2BGR))
        names.append(str(name))
    start = time.perf_counter()
    subprocess.run(["align_image_stack", "-m", "-a", str(folder / "al_"), "--use-given-order", *names],
                   check=True, capture_output=True)
    align_s = time.perf_counter() - start
    outputs = sorted(folder.glob("al_*.tif"))
    start = time.perf_counter()
    subprocess.run(["enfuse", "-o", str(folder / "fused.tif"), *map(str, outputs)], check=True, capture_output=True)
    enfuse_s = time.perf_counter() - start
    aligned, masks = [], []
    for path in outputs:
        bgra = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        peak = 65535.0 if bgra.dtype == np.uint16 else 255.0
        aligned.append(cv2.cvtColor(bgra[..., :3], cv2.COLOR_BGR2RGB).astype(np.float32) / peak)
        masks.append(bgra[..., 3] > 0 if bgra.shape[-1] == 4 else np.ones(bgra.shape[:2], bool))
    fused_bgr = cv2.imread(str(folder / "fused.tif"), cv2.IMREAD_UNCHANGED)
    peak = 65535.0 if fused_bgr.dtype == np.uint16 else 255.0
    fused = cv2.cvtColor(fused_bgr[..., :3], cv2.COLOR_BGR2RGB).astype(np.float32) / peak
    return np.stack(aligned), np.stack(masks), fused, {"align_image_stack_s": align_s, "enfuse_s": enfuse_s}


def timed_photographs(burst: Burst) -> tuple[DepthResult, Photographs, float]:
    """The burst's depth, its photographs (default settings) and the photographs' wall seconds."""
    depth = estimate_depth(burst)
    start = time.perf_counter()
    photographs = make_photographs(burst, depth)
    return depth, photographs, time.perf_counter() - start


def measure(spec: GeneratedBurst) -> tuple[dict, dict]:
    synthetic = spec.generate()
    burst = synthetic.to_burst()
    depth, photographs, seconds = timed_photographs(burst)
    aligned = photographs.aligned
    homography = homography_align(burst, depth.motion.tracks)
    # the same alignment of the noise-free frames (their residual flow their own): the alignment error alone
    noise_free = dataclasses.replace(burst, images=synthetic.clean)
    aligned_clean = align(noise_free, depth.motion.reconstruction, depth_from_inverse_depth(depth.inverse_depth),
                          depth.confidence)
    homography_clean = homography_align(noise_free, depth.motion.tracks)
    # the same warp with the generator's depth and poses: what a depth-based alignment can reach at best
    truth_geometry = synthetic.true_reconstruction()
    bound = align(burst, truth_geometry, synthetic.depth, config=AlignConfig(residual_flow=False))
    bound_clean = align(noise_free, truth_geometry, synthetic.depth, config=AlignConfig(residual_flow=False))
    crop = central(synthetic.depth.shape)
    psnrs = {name: [] for name in ("ours", "baseline", "ours_clean", "baseline_clean", "bound", "bound_clean")}
    for i in range(1, burst.n_frames):
        mask = crop & aligned.valid[i] & bound.valid[i]  # truly occluded pixels: no alignment can show them
        truth = synthetic.reference_at_exposure[i]
        for name, image in (("ours", aligned.image(i)), ("baseline", homography[i]),
                            ("ours_clean", aligned_clean.image(i)), ("baseline_clean", homography_clean[i]),
                            ("bound", bound.image(i)), ("bound_clean", bound_clean.image(i))):
            psnrs[name].append(psnr_db(image, truth, mask))
    median = {name: float(np.median(values)) for name, values in psnrs.items()}
    hugin = {}
    if hugin_available():
        with tempfile.TemporaryDirectory() as folder:
            h_aligned, h_masks, h_fused, hugin = hugin_align_and_fuse(burst.images, Path(folder))
        hugin["aligned_db"] = float(np.median([psnr_db(h_aligned[i], synthetic.reference_at_exposure[i],
                                                       crop & aligned.valid[i] & bound.valid[i] & h_masks[i])
                                               for i in range(1, burst.n_frames)]))
    clean = synthetic.reference_at_exposure[0]
    row = {
        "seed": spec.seed, "sigma": spec.sigma, "bracketed": spec.bracketed,
        "aligned_db": median["ours"], "homography_db": median["baseline"],
        "aligned_noise_free_db": median["ours_clean"], "homography_noise_free_db": median["baseline_clean"],
        "true_geometry_db": median["bound"], "true_geometry_noise_free_db": median["bound_clean"],
        "reference_db": psnr_db(burst.images[0], clean, crop),
        "denoised_db": psnr_db(photographs.merged.denoised, clean, crop),
        "gain_error_stops": float(np.median(np.abs(np.log2(photographs.merged.gains) - synthetic.ev))),
        "seconds": seconds, "stage_seconds": photographs.timings_s, "hugin": hugin,
    }
    pictures = {"raw_mean": burst.images.mean(axis=0), "aligned_mean": valid_mean(aligned.images(), aligned.valid),
                "denoised": photographs.merged.denoised, "fused": photographs.merged.fused,
                "reference": burst.images[0]}
    return row, pictures


def summarise(rows: list[dict]) -> dict:
    """Each burst's gap to the better baseline, and the largest distance of ours from the true-geometry bound."""
    def better_baseline(row):
        return max(row["homography_db"], row["hugin"].get("aligned_db", -np.inf))

    return {"gap_db": [row["aligned_db"] - better_baseline(row) for row in rows],
            "bound_gap_db": [row["true_geometry_db"] - better_baseline(row) for row in rows],
            "below_bound_db": max(row["true_geometry_db"] - row["aligned_db"] for row in rows),
            "below_bound_noise_free_db": max(row["true_geometry_noise_free_db"] - row["aligned_noise_free_db"]
                                             for row in rows)}


def hugin_arguments(doc: str, quick_help: str) -> argparse.Namespace:
    """A benchmark's command line that compares with Hugin: argument_parser's and ``--install-hugin`` (Hugin is
    installed first when asked); the docs folder is made."""
    parser = argument_parser(doc, quick_help)
    parser.add_argument("--install-hugin", action="store_true",
                        help="apt-get install hugin-tools and enfuse first (root), for the comparison columns")
    args = parser.parse_args()
    if args.install_hugin:
        install_hugin()
    args.docs.mkdir(parents=True, exist_ok=True)
    return args


def main() -> None:
    args = hugin_arguments(__doc__, "one burst, no real data (a smoke run)")
    rows = []
    for spec in ALIGN_BURSTS[:1] if args.quick else ALIGN_BURSTS:
        row, pictures = measure(spec)
        rows.append(row)
        if spec.seed == 0:
            tiles = [pictures[name] for name in ("raw_mean", "aligned_mean", "denoised", "fused")]
            cv2.imwrite(str(args.docs / "align_seed0.png"), picture_row([encode_image(t, 8) for t in tiles]))
        print(json.dumps(row), flush=True)
    real = []
    for name, frames in ({} if args.quick else REAL).items():
        if not frames[0].exists():
            continue
        burst = load_burst(frames, None).as_float()
        photographs = make_photographs(burst, estimate_depth(burst), PipelineConfig())
        tiles = [burst.images[burst.reference], photographs.merged.denoised, photographs.merged.fused]
        if hugin_available():
            with tempfile.TemporaryDirectory() as folder:
                h_aligned, h_masks, h_fused, _ = hugin_align_and_fuse(burst.images, Path(folder))
            tiles += [valid_mean(h_aligned, h_masks), h_fused]
        cv2.imwrite(str(args.docs / f"align_{name}.png"), picture_row([encode_image(t, 8) for t in tiles]))
        real.append(name)
    results = {"run": run_info(__name__), "settings": {"hugin": hugin_available(), "real": real},
               "targets": TARGETS["align"], "bursts": rows, "summary": summarise(rows)}
    report.write("align", results, args.docs)


if __name__ == "__main__":
    main()
