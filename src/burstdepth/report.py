"""OUT/report.html: one self-contained static page of a run's results (images embedded, works offline)."""

import base64
import html
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from .types import to_unit

REPORT_WIDTH_PX = 800  # figures are shown 400 px wide: twice that for high-density screens

_STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; }
figure { display: inline-block; margin: 0 1em 1.5em 0; vertical-align: top; }
figure img { width: 400px; border: 1px solid #ccc; display: block; }
figcaption { font-size: 0.9em; max-width: 400px; }
table { border-collapse: collapse; } td, th { padding: 0.2em 0.8em; border-bottom: 1px solid #ddd; text-align: left; }
"""


def _png_data_uri(image_bgr: np.ndarray) -> str:
    """A data: URI of the image as an 8-bit PNG (16-bit images are shown reduced to 8 bits)."""
    if image_bgr.dtype == np.uint16:
        image_bgr = (image_bgr // 257).astype(np.uint8)
    ok, encoded = cv2.imencode(".png", image_bgr)
    if not ok:
        raise ValueError("could not encode an image for the report")
    return "data:image/png;base64," + base64.b64encode(encoded.tobytes()).decode("ascii")


def write_report(out: Path, figures: list[tuple[str, np.ndarray]], timings_s: dict[str, float], facts: dict[str, str]) -> Path:
    """Write ``out/report.html``.

    Args:
        figures: (caption, image) pairs; images uint8/uint16 BGR (H, W, 3) or grey (H, W).
        timings_s: seconds per stage.
        facts: label -> value lines shown at the top (frames, method, exposure levels ...).

    Returns:
        The path written.
    """
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             "<title>burstdepth report</title>", f"<style>{_STYLE}</style></head><body>",
             "<h1>burstdepth report</h1>", "<table>"]
    parts += [f"<tr><th>{html.escape(key)}</th><td>{html.escape(value)}</td></tr>" for key, value in facts.items()]
    parts += ["</table>", "<h2>Results</h2>"]
    for caption, image in figures:
        parts.append(f'<figure><img alt="{html.escape(caption)}" src="{_png_data_uri(image)}">'
                     f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    parts += ["<h2>Timings</h2>", "<table><tr><th>stage</th><th>seconds</th></tr>"]
    parts += [f"<tr><td>{html.escape(stage)}</td><td>{seconds:.2f}</td></tr>" for stage, seconds in timings_s.items()]
    parts += [f"<tr><th>total</th><th>{sum(timings_s.values()):.2f}</th></tr>", "</table>", "</body></html>"]
    path = out / "report.html"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


def _small(image: np.ndarray) -> np.ndarray:
    """The image area-downscaled to at most REPORT_WIDTH_PX wide (unchanged if narrower)."""
    height, width = image.shape[:2]
    if width <= REPORT_WIDTH_PX:
        return image
    size = (REPORT_WIDTH_PX, max(1, round(height * REPORT_WIDTH_PX / width)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _aligned_mean(aligned) -> np.ndarray:
    """Report-sized mean (h, w, 3) float32 in [0, 1] of the aligned frames where they are valid.

    Frames and masks (as 8-bit codes) are downscaled first: at a block straddling a mask edge this weighs the
    block's mean colour by its valid share, close enough for a figure and cheap at 12 megapixels.
    """
    total = weights = 0.0
    for i in range(aligned.n_frames):
        share = _small(aligned.frame_valid(i).view(np.uint8) * np.uint8(255)).astype(np.float32)[..., None] / 255
        total = total + _small(aligned.codes[i]).astype(np.float32) * share
        weights = weights + share
    return total / np.maximum(weights, 1e-6) / aligned.peak


def frame_thumbnails(images: np.ndarray) -> list[np.ndarray]:
    """Each frame of ``images`` (F, H, W, 3) as it stands (codes or float32), downscaled to the report's figures;
    copies, whatever is later written over the frames (a frame no wider than a figure is its own thumbnail)."""
    return [_small(frame).copy() for frame in images]


def write_run_report(out: Path, burst, depth, photographs, thumbnails: Sequence[np.ndarray]) -> Path:
    """report.html of a ``burstdepth run``: the reference, depth preview (out/depth_preview.png), confidence,
    raw and aligned averages, denoised, fused and refocused images, and what the run found.

    Figures are at most REPORT_WIDTH_PX wide; the refocused one comes last, so that the others are made while the
    refocus may still run.

    Args:
        burst: the Burst; depth: its pipeline.DepthResult; photographs: its pipeline.Photographs.
        thumbnails: frame_thumbnails of the burst's frames, made before anything overwrote them.
    """
    from .outputs import encode_image

    aligned, merged = photographs.aligned, photographs.merged
    height, width = depth.inverse_depth.shape
    confidence = np.zeros((height, width), np.float32) if depth.confidence is None else depth.confidence
    small_frames = [to_unit(frame) for frame in thumbnails]
    raw_mean = np.mean(small_frames, axis=0)
    figures = [
        ("reference frame " + burst.files[burst.reference], encode_image(small_frames[burst.reference], 8)),
        ("inverse depth (near = red)", _small(cv2.imread(str(out / "depth_preview.png")))),
        ("confidence (white = 1)" if depth.confidence is not None else "no confidence (--method propagation)",
         np.round(255 * _small(confidence)).astype(np.uint8)),
        ("average of the raw frames", encode_image(raw_mean, 8)),
        ("average of the aligned frames", encode_image(_aligned_mean(aligned), 8)),
        ("denoised, at the reference exposure", encode_image(_small(merged.denoised), 8)),
        ("exposure fusion", encode_image(_small(merged.fused), 8)),
        ("refocused at the centre", encode_image(_small(photographs.refocused), 8)),
    ]
    reconstruction = depth.motion.reconstruction
    levels = ", ".join(f"{level:+.2f}" for level in merged.levels_ev)
    facts = {
        "frames": f"{burst.n_frames} of {width}x{height}, reference {burst.files[burst.reference]}",
        "intrinsics": burst.intrinsics_source,
        "method": depth.method,
        "cameras": f"{reconstruction.n_points} tracks, reprojection RMS {reconstruction.reprojection_rms_px:.3f} px",
        "exposure levels (stops from the reference)": f"{levels} ({merged.gain_source})",
        "radiance map": "radiance.hdr" if merged.radiance is not None else "none (no EXIF exposure times)",
        "depth": "reliable" if depth.reliable else "UNRELIABLE (see the warnings)",
        "frames left out": "; ".join(depth.motion.notes) or "none",
        "warnings": "; ".join(depth.warnings) or "none",
    }
    return write_report(out, figures, {**depth.timings_s, **photographs.timings_s}, facts)
