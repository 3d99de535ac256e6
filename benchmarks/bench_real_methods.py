"""The real captures of ../shared/data side by side, method by method (issue 35): reference | propagation |
dmvs | photometric.

Bursts: the Samsung exposure bracket (16 frames, the middle one the reference, as docs/reliability.md), the
hand-held Flower clip, and the 14 real kitchen frames (simulated noise 0.02 and bracketing, the registered
Kinect depth as the truth: benchmarks/kinect.py). No intrinsics for the first two: the focal length is
self-calibrated. Each burst runs ``estimate_depth`` twice, with method "photometric" (its initial depth is
what ``--method propagation`` returns) and "dmvs"; both share the cameras, the pipeline being deterministic.
The picture shows each depth in depth_preview.png's colours (near = red, each map to its own 2-98
percentiles); the page lists each method's seconds, warnings and, on the kitchen, bad pixels.

    python -m benchmarks.bench_real_methods   # docs/real_methods.md, docs/real_methods.jpg and the JSON
"""

import cv2
import numpy as np

from burstdepth.evaluation import depth_errors
from burstdepth.io import load_burst
from burstdepth.outputs import depth_from_inverse_depth, encode_image, inverse_depth_preview
from burstdepth.pipeline import estimate_depth
from burstdepth.types import Burst

from . import report
from .common import FLOWER, SAMSUNG_BRACKET, argument_parser, run_info, shown_path
from .kinect import kitchen_burst
from .plotting import picture_row

TILE_WIDTH_PX = 320
SAMSUNG_REFERENCE = 8  # the middle exposure of the 16
JPEG_QUALITY = 90


def measure(name: str, burst: Burst, truth: np.ndarray | None = None,
            valid: np.ndarray | None = None) -> tuple[dict, np.ndarray]:
    """One burst's row (seconds, warnings, bad pixels where there is a truth) and its picture row."""
    photometric = estimate_depth(burst, method="photometric")
    dmvs = estimate_depth(burst, method="dmvs")
    depths = {"propagation": photometric.initial.inverse_depth, "dmvs": dmvs.inverse_depth,
              "photometric": photometric.inverse_depth}
    row = {"burst": name, "frames": burst.n_frames,
           "photometric_s": photometric.timings_s["photometric"], "refine_s": dmvs.timings_s["refine"],
           "warnings": {"dmvs": list(dmvs.warnings), "photometric": list(photometric.warnings)}}
    if truth is not None:
        row["bad"] = {method: depth_errors(depth_from_inverse_depth(w), truth, valid).bad_pixel_rate
                      for method, w in depths.items()}
    tiles = [encode_image(burst.frame(burst.reference), 8)] + [inverse_depth_preview(w) for w in depths.values()]
    return row, picture_row(tiles, TILE_WIDTH_PX)


def main() -> None:
    args = argument_parser(__doc__, "the kitchen alone").parse_args()
    bursts = []
    if not args.quick and SAMSUNG_BRACKET.is_dir():
        bursts.append(("Samsung bracket", load_burst(sorted(SAMSUNG_BRACKET.glob("*.JPG")), None,
                                                     reference=SAMSUNG_REFERENCE), None, None))
    if not args.quick and FLOWER.is_file():
        bursts.append(("Flower clip", load_burst([FLOWER], None), None, None))
    burst, depth, valid = kitchen_burst(0.02, bracketed=True)
    bursts.append(("kitchen, bracketed σ=0.02", burst, depth, valid))
    rows, pictures = [], []
    for name, burst, truth, valid in bursts:
        row, picture = measure(name, burst, truth, valid)
        rows.append(row)
        pictures.append(picture)
        print(row, flush=True)
    width = max(picture.shape[1] for picture in pictures)
    picture = np.vstack([np.pad(p, ((0, 0), (0, width - p.shape[1]), (0, 0))) for p in pictures])
    args.docs.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.docs / "real_methods.jpg"), picture, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    results = {"run": run_info(__name__), "rows": rows, "picture": "real_methods.jpg",
               "data": {"samsung": shown_path(SAMSUNG_BRACKET), "flower": shown_path(FLOWER)}}
    report.write("real_methods", results, args.docs)


if __name__ == "__main__":
    main()
