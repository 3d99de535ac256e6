"""The README's picture: reference, depth and photograph of the demo's burst and of the real clip of ../shared/data.

One row per burst, as ``burstdepth run`` makes them (default settings): the reference frame, its inverse depth
(depth_preview.png's colours, near = red) and the photograph (the exposure fusion of a bracket, the denoised
frame of a clip of one exposure). The first row is the generated bracketed burst that ``burstdepth demo``
runs on (given its intrinsics, as the demo does); the second the hand-held Flower clip (no intrinsics: the
focal length self-calibrated), left out where ../shared/data is missing.

    python -m benchmarks.readme_picture      # writes docs/readme.png
"""

import cv2
import numpy as np

from burstdepth.io import load_burst
from burstdepth.outputs import encode_image, inverse_depth_preview
from burstdepth.pipeline import depth_view, estimate_depth, make_photographs
from burstdepth.types import Burst

from .common import DEPTH_BURSTS, FLOWER, argument_parser
from .plotting import picture_row

TILE_WIDTH_PX = 400


def row(burst: Burst) -> np.ndarray:
    """(h, 3 TILE_WIDTH_PX, 3) uint8 BGR: reference, inverse depth, photograph of one burst."""
    depth = estimate_depth(burst)
    view = depth_view(burst, depth)
    merged = make_photographs(view, depth).merged
    photograph = merged.fused if len(merged.levels_ev) > 1 else merged.denoised
    tiles = [encode_image(view.frame(view.reference), 8), inverse_depth_preview(depth.inverse_depth),
             encode_image(photograph, 8)]
    return picture_row(tiles, TILE_WIDTH_PX)


def main() -> None:
    args = argument_parser(__doc__, "the generated burst alone").parse_args()
    rows = [row(DEPTH_BURSTS[0].generate().to_burst())]  # burstdepth demo's burst: seed 0, bracketed, sigma 0.02
    if FLOWER.is_file() and not args.quick:
        rows.append(row(load_burst([FLOWER], None)))
    widest = max(r.shape[1] for r in rows)
    args.docs.mkdir(parents=True, exist_ok=True)
    path = args.docs / "readme.png"
    cv2.imwrite(str(path), np.vstack([np.pad(r, ((0, 0), (0, widest - r.shape[1]), (0, 0))) for r in rows]))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
