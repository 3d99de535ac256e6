"""Depth-based alignment, burst denoising and exposure fusion against a global-homography alignment.

Generated bursts with parallax (28 frames, 640x480; bracketed at sigma 0.02 and
constant exposure at sigma 0.05), against the generator's noise-free renders of
the reference view at each frame's exposure, in a central crop (1/8 of each
side cut off), ignoring clipped pixels, pixels the alignment marks invalid and
pixels the true geometry shows occluded in the frame.

- *ours*: `burstdepth run`'s alignment (depth + full pose, bicubic);
- *homography*: one homography per frame fitted (OpenCV, RANSAC 1 px) to the
  pipeline's own feature tracks, bicubic warp: what a homography aligner does;
- *align_image_stack* (Hugin) when installed; skipped otherwise, with a notice;
- *true geometry*: our warp with the generator's depth and poses, the bound of
  any depth-based alignment of the same frames.

Denoised: PSNR of the merged reference against the noise-free render, beside the
reference frame's own PSNR. Times: alignment + exposure normalisation +
denoising + fusion, wall seconds, frames in memory. Pictures of the real
bracket and clip of ../shared/data: reference, denoised, fused.

    python benchmarks/bench_align.py --install-hugin   # writes docs/align.md, docs/align_results.json, docs/align_*.png
"""

import argparse
import dataclasses
import json
import shutil
import subprocess
import tempfile
import time
from datetime import date
from pathlib import Path

import cv2
import numpy as np

from timing import machine_description

from burstdepth.evaluation import psnr_db
from burstdepth.io import load_burst
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import PipelineConfig, estimate_depth, make_photographs
from burstdepth.photo.align import align, valid_mean
from burstdepth.synth import generate_burst

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
DATA = ROOT.parent / "shared" / "data"
REAL = {"bracket-samsung": [DATA / "bracket-samsung"], "flower": [DATA / "flower" / "Flower.avi"]}
BURSTS = [(0, 0.02, True), (1, 0.02, True), (9, 0.05, False), (10, 0.05, False)]
TARGETS = {"aligned_db": 33.0, "gap_db": 5.0, "denoise_gain_db": 6.0}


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


def measure(seed: int, sigma: float, bracketed: bool) -> tuple[dict, dict]:
    synthetic = generate_burst(seed=seed, n_frames=28, width=640, height=480, sigma=sigma, bracketed=bracketed)
    burst = synthetic.to_burst()
    depth = estimate_depth(burst)
    start = time.perf_counter()
    photographs = make_photographs(burst, depth)
    seconds = time.perf_counter() - start
    aligned = photographs.aligned
    homography = homography_align(burst, depth.motion.tracks)
    # the same warps applied to the noise-free frames: the alignment error alone, without the frames' noise
    noise_free = dataclasses.replace(burst, images=synthetic.clean)
    aligned_clean = align(noise_free, depth.motion.reconstruction, depth_from_inverse_depth(depth.inverse_depth),
                          depth.confidence)
    homography_clean = homography_align(noise_free, depth.motion.tracks)
    # the same warp with the generator's depth and poses: what a depth-based alignment can reach at best
    truth_geometry = synthetic.true_reconstruction()
    bound = align(burst, truth_geometry, synthetic.depth)
    bound_clean = align(noise_free, truth_geometry, synthetic.depth)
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
        "seed": seed, "sigma": sigma, "bracketed": bracketed,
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


def _tile(image: np.ndarray, width: int = 320) -> np.ndarray:
    bgr = cv2.cvtColor(np.round(255 * np.clip(image, 0, 1)).astype(np.uint8), cv2.COLOR_RGB2BGR)
    height = int(round(width * image.shape[0] / image.shape[1]))
    return cv2.resize(bgr, (width, height), interpolation=cv2.INTER_AREA)


def write_report(rows: list[dict], real: list[str], docs: Path, command: str) -> None:
    stacker = hugin_available()
    lines = [
        "# Alignment, denoising and exposure fusion",
        "",
        f"{date.today().isoformat()}, {machine_description()}. Reproduce with `{command}`.",
        "",
        "PSNR (dB, peak 1) against the generator's noise-free render of the reference view at each frame's exposure, "
        "central crop; clipped pixels, pixels our alignment marks invalid and pixels that the true depth shows "
        "occluded in the frame are ignored; medians over the 27 aligned frames. *Homography*: one RANSAC "
        "homography per frame on the pipeline's feature tracks (OpenCV), bicubic warp. "
        + ("*align_image_stack*: Hugin's `align_image_stack -m -a` on the same frames (8-bit PNG), its output "
           "masks applied too; *enfuse*: its default fusion. " if stacker else
           "**align_image_stack (Hugin) is not installed here: its columns are skipped.** ")
        + "Denoised: the merged reference against the noise-free reference; *reference*: the reference frame itself.",
        "",
        f"Targets: aligned ≥ {TARGETS['aligned_db']:.0f} dB and ≥ {TARGETS['gap_db']:.0f} dB above the homography; "
        f"denoised ≥ reference + {TARGETS['denoise_gain_db']:.0f} dB.",
        "",
        "| burst | seed | aligned dB | homography dB | align_image_stack dB | gap dB (to the better) | noise-free frames: "
        "aligned / homography dB | true geometry: noisy / noise-free dB | largest possible gap dB | reference dB | "
        "denoised dB | gain dB | exposure error stops | align + merge + fuse s | align_image_stack + enfuse s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        kind = f"{'bracketed' if r['bracketed'] else 'constant'} σ={r['sigma']}"
        h = r["hugin"]
        best = max(r["homography_db"], h.get("aligned_db", -np.inf))
        lines.append(
            f"| {kind} | {r['seed']} | {r['aligned_db']:.2f} | {r['homography_db']:.2f} | "
            f"{h['aligned_db']:.2f} | " if h else f"| {kind} | {r['seed']} | {r['aligned_db']:.2f} | "
            f"{r['homography_db']:.2f} | – | ")
        lines[-1] += (
            f"{r['aligned_db'] - best:+.2f} | {r['aligned_noise_free_db']:.2f} / "
            f"{r['homography_noise_free_db']:.2f} | {r['true_geometry_db']:.2f} / "
            f"{r['true_geometry_noise_free_db']:.2f} | "
            f"{r['true_geometry_db'] - best:+.2f} | {r['reference_db']:.2f} | {r['denoised_db']:.2f} | "
            f"{r['denoised_db'] - r['reference_db']:+.2f} | {r['gain_error_stops']:.3f} | {r['seconds']:.2f} | "
            + (f"{h['align_image_stack_s'] + h['enfuse_s']:.1f} |" if h else "– |"))
    lines += [
        "",
        "Each aligned frame keeps its own noise, so its PSNR cannot exceed that of a noisy frame (about 40 dB at "
        "σ = 0.02, 32 dB at σ = 0.05): the gap to the homography is what parallax costs the homography. The "
        "*noise-free frames* column applies the same warps to the generator's noise-free frames: the alignment "
        "error alone (our aligned frames are stored at the input's bit depth, here 8 bits, as aligned/NNN.png "
        "is written; the homography's stay float).",
        "",
        "*True geometry*: the same warp (bicubic, same masks) with the generator's own depth and poses instead of the "
        "estimated ones, on the noisy and on the noise-free frames. A warp cannot take out a frame's own noise, and "
        "with the true geometry only the interpolation's error is left, so this is what a depth-based alignment of "
        "these frames can reach. *Largest possible gap*: its noisy PSNR above the better baseline's. Where that is "
        "below the 5 dB target, or the bound itself is below 33 dB, no alignment of these frames meets the target "
        "as it is defined. Our aligned frames are within "
        f"{max(r['true_geometry_db'] - r['aligned_db'] for r in rows):.2f} dB of that bound on every burst (noise-free "
        f"frames: {max(r['true_geometry_noise_free_db'] - r['aligned_noise_free_db'] for r in rows):.2f} dB).",
        "",
        "![seed 0](align_seed0.png)",
        "",
        "Bracketed σ = 0.02, seed 0: mean of the raw frames, mean of the aligned frames (exposures differ, so both "
        "means mix exposures), denoised reference, exposure fusion.",
        "",
    ]
    for name in real:
        lines += [f"![{name}](align_{name}.png)", "", f"{name} (real, ../shared/data): reference, our denoised, our "
                  "fused" + (", mean of align_image_stack's frames, enfuse of them." if stacker else "."), ""]
    (docs / "align.md").write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=DOCS)
    parser.add_argument("--quick", action="store_true", help="one burst, no real data (a smoke run)")
    parser.add_argument("--install-hugin", action="store_true",
                        help="apt-get install hugin-tools and enfuse first (root), for the comparison columns")
    args = parser.parse_args()
    if args.install_hugin:
        install_hugin()
    args.docs.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed, sigma, bracketed in BURSTS[:1] if args.quick else BURSTS:
        row, pictures = measure(seed, sigma, bracketed)
        rows.append(row)
        if seed == 0:
            tiles = [pictures[name] for name in ("raw_mean", "aligned_mean", "denoised", "fused")]
            cv2.imwrite(str(args.docs / "align_seed0.png"), np.hstack([_tile(t) for t in tiles]))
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
        cv2.imwrite(str(args.docs / f"align_{name}.png"), np.hstack([_tile(t) for t in tiles]))
        real.append(name)
    (args.docs / "align_results.json").write_text(json.dumps(rows, indent=2))
    write_report(rows, real, args.docs, "python benchmarks/bench_align.py" + (" --quick" if args.quick else ""))


if __name__ == "__main__":
    main()
