"""Where the photometric confidence's scales come from: measured on bursts apart from every other benchmark's.

The confidence of ``--method photometric`` (burstdepth.depth.photometric.photometric_confidence) multiplies three
factors: the winner's distinctness in the aggregated cost volume, ``1 - exp(-margin / scale)``; the fused depth's
agreement with that winner; and the frames' fit at the fused depth, which falls once their mean sample cost passes
an onset (frames that disagree beyond their noise: an object that moves). The pipeline calls a depth unreliable
when fewer than a fifth of its pixels have a confidence of 0.3 or more, the aligned frames trust pixels of 0.1 or
more, and points.ply keeps those of 0.3 or more: a scale too large calls good depths unreliable, one too small
gives a textureless pixel, whose depth only the propagation fills in, a confidence it has not earned.

Bursts: seeds 300-310, none of them in another benchmark (generated polygon bursts at σ 0.02 and 0.05,
bracketed and constant; photo-textured objects, thin poles and clutter; two with an object moving across them,
benchmarks.photo_textures.with_moving_object). For each scale and onset: each burst's share of pixels of
confidence 0.3 or more (least over the bursts), the share of the pixels within the bad-pixel metric's tolerance
in each confidence band (pooled over the bursts, moving objects left out: the truth there is the scene behind
them), and the mean confidence on the moving objects.

    python -m benchmarks.bench_photometric_confidence          # docs/photometric_confidence.md and its JSON
    python -m benchmarks.bench_photometric_confidence --quick  # two bursts
"""

import inspect

import cv2
import numpy as np

from burstdepth.depth.photometric import (
    PhotometricConfig,
    aggregated_costs,
    photometric_confidence,
    pixel_cost,
    sub_label_winner,
)
from burstdepth.evaluation import bad_pixel_mask
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import depth_view, estimate_depth

from . import report
from .common import GeneratedBurst, argument_parser, run_info
from .photo_textures import PhotoBurst, with_moving_object

STATIC_BURSTS = (
    GeneratedBurst(300, 0.02, True), GeneratedBurst(301, 0.05, True), GeneratedBurst(302, 0.02, False),
    GeneratedBurst(303, 0.05, False),
    PhotoBurst(304, 0.02, True, "objects", True), PhotoBurst(305, 0.05, False, "objects", True),
    PhotoBurst(306, 0.02, False, "thin", False), PhotoBurst(307, 0.05, True, "clutter", False),
    PhotoBurst(308, 0.05, True, "objects", True),
)
MOVING_BURSTS = (PhotoBurst(309, 0.02, False, "objects", True), PhotoBurst(310, 0.05, True, "objects", True))
_SCALES = inspect.signature(photometric_confidence).parameters
SHIPPED = (_SCALES["distinct_scale"].default, _SCALES["misfit_onset"].default)  # the first variant
VARIANTS = (SHIPPED, (0.125, 0.6), (0.5, 0.6), (2.0, 0.6), (0.25, None))  # (distinctness scale, misfit onset)
BANDS = (0.0, 0.1, 0.3, 0.5, 0.9, 1.0)  # confidence bands of the reliability tables (the last holds 1)
CONFIDENT_LEVEL = 0.3  # the pipeline's (pipeline._CONFIDENT_LEVEL)


def band_counts(confidence: np.ndarray, bad: np.ndarray) -> tuple[list[int], list[int]]:
    """How many of the pixels of (N,) confidences fall in each of BANDS, and how many of those are bad ((N,) bool)."""
    bands = np.digitize(confidence, np.asarray(BANDS[1:-1], confidence.dtype))  # compared as the confidences are
    return (np.bincount(bands, minlength=len(BANDS) - 1).tolist(),
            np.bincount(bands, weights=bad, minlength=len(BANDS) - 1).astype(int).tolist())


def band_rows(pixels, bad) -> list[dict]:
    """Per band of BANDS, from :func:`band_counts` (summed over bursts, if need be): its share of the pixels and the
    share of its pixels that are not bad (None where it has none)."""
    total = sum(pixels)
    return [{"low": low, "high": high, "share": float(n / total), "within": float(1 - b / n) if n else None}
            for low, high, n, b in zip(BANDS[:-1], BANDS[1:], pixels, bad)]


def evidence(spec, moving: bool) -> dict | None:
    """One burst's photometric run: the terms of its confidence at the working scale (the aggregated volume, the
    winner, the fused depth, the sample cost there, the label step), which (h, w) pixels are bad, evaluated and
    covered by the moving object (none on a static burst), and how far the pipeline's confidence lies from the
    one recomputed from those terms at the shipped scales (0 up to rounding). None where the refinement kept the
    propagated depth (it has no confidence) or no depth was read (too little parallax)."""
    synthetic = spec.generate()
    region = np.zeros(synthetic.depth.shape, bool)
    if moving:
        with_object = with_moving_object(synthetic, spec.seed)
        synthetic, region = with_object.burst, with_object.region
    burst = synthetic.to_burst()
    result = estimate_depth(burst, method="photometric")
    if result.initial is None or result.confidence is None:
        return None
    motion, initial, config = result.motion, result.initial, PhotometricConfig()
    cameras = motion.reconstruction if motion.bundle_adjusted is None else motion.bundle_adjusted
    frames, labels, aggregated = aggregated_costs(depth_view(burst, result), cameras, initial.points.inverse_depth,
                                                  initial.inverse_depth, config)
    size = frames.size
    fused = cv2.resize(result.inverse_depth, size, interpolation=cv2.INTER_AREA)
    terms = (aggregated, sub_label_winner(aggregated, labels), fused, pixel_cost(frames, fused, config.cost_cap),
             float(labels[1] - labels[0]))
    recomputed = cv2.resize(photometric_confidence(*terms), burst.size, interpolation=cv2.INTER_LINEAR)

    def small(mask: np.ndarray) -> np.ndarray:
        return cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA)

    bad = bad_pixel_mask(depth_from_inverse_depth(result.inverse_depth), synthetic.depth)
    return {"name": spec.name, "bad_rate": float(bad[synthetic.depth > 0].mean()), "terms": terms,
            "bad": small(bad) >= 0.5, "evaluated": small(synthetic.depth > 0) >= 0.99, "region": small(region) >= 0.5,
            "recomputed_gap": float(np.abs(recomputed - result.confidence).max())}


def variant_rows(bursts: list[dict], scale: float, onset: float | None) -> dict:
    """The confidence at one distinctness scale and misfit onset (None: no misfit factor) on every burst."""
    per_burst, confidence_pool, bad_pool = [], [], []
    for burst in bursts:
        confidence = photometric_confidence(*burst["terms"], distinct_scale=scale,
                                            misfit_onset=np.inf if onset is None else onset)
        static = burst["evaluated"] & ~burst["region"]
        confidence_pool.append(confidence[static])
        bad_pool.append(burst["bad"][static])
        per_burst.append({"burst": burst["name"], "bad_rate": burst["bad_rate"],
                          "confident_share": float((confidence[static] >= CONFIDENT_LEVEL).mean()),
                          "mean": float(confidence[static].mean()),
                          "region_mean": float(confidence[burst["region"]].mean()) if burst["region"].any() else None})
    bands = band_rows(*band_counts(np.concatenate(confidence_pool), np.concatenate(bad_pool)))
    moving = [row["region_mean"] for row in per_burst if row["region_mean"] is not None]
    return {"scale": scale, "onset": onset, "bursts": per_burst, "bands": bands,
            "least_confident_share": min(row["confident_share"] for row in per_burst),
            "moving_mean": float(np.mean(moving)) if moving else None}


def main() -> None:
    args = argument_parser(__doc__, "two bursts").parse_args()
    specs = [(spec, False) for spec in STATIC_BURSTS] + [(spec, True) for spec in MOVING_BURSTS]
    if args.quick:
        specs = [specs[0], specs[-1]]
    bursts, kept = [], []
    for spec, moving in specs:
        measured = evidence(spec, moving)
        if measured is None:
            kept.append(spec.name)
        else:
            bursts.append(measured)
        print(spec.name, "kept the propagated depth" if measured is None else f"bad {measured['bad_rate']:.3f}",
              flush=True)
    variants = [variant_rows(bursts, scale, onset) for scale, onset in VARIANTS]
    report.write("photometric_confidence", {
        "run": run_info(__name__), "variants": variants, "confident_level": CONFIDENT_LEVEL, "kept": kept,
        "recomputed_gap": max(burst["recomputed_gap"] for burst in bursts)}, args.docs)


if __name__ == "__main__":
    main()
