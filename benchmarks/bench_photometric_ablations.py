"""What each part of the photometric depth (burstdepth.depth.photometric, issue 35) contributes: the method
with one part changed at a time, against the propagation.

Bursts: the 8 generated ones of docs/depth.md and the first of each family of benchmarks/photo_textures.py
(28 frames, 640x480). Per burst one ``estimate_depth(method="propagation")`` run gives the cameras, the sparse
points and the propagated depth; then ``photometric_depth`` runs with each setting of VARIANTS. Bad pixels as
docs/depth.md; the seconds of each variant's photometric step.

    python -m benchmarks.bench_photometric_ablations          # docs/photometric_ablations.md and its JSON
    python -m benchmarks.bench_photometric_ablations --quick  # two bursts
"""

import time
from dataclasses import replace

import numpy as np

from burstdepth.depth.photometric import PhotometricConfig, photometric_depth
from burstdepth.evaluation import depth_errors
from burstdepth.outputs import depth_from_inverse_depth
from burstdepth.pipeline import estimate_depth

from . import report
from .common import DEPTH_BURSTS, argument_parser, run_info
from .photo_textures import PHOTO_BURSTS

SHIPPED = PhotometricConfig()
VARIANTS = {  # name: (what it changes, the settings)
    "shipped": ("the defaults", SHIPPED),
    "no_cost_cap": ("no cap on a sample's cost (occluded samples weigh in full)", replace(SHIPPED, cost_cap=np.inf)),
    "no_smoothness": ("no semi-global aggregation penalties (P1 = P2 = 0: the per-pixel winner)",
                      replace(SHIPPED, small_step=0.0, large_step=0.0)),
    "no_edges": ("P2 not lowered across colour edges", replace(SHIPPED, edge_contrast=1e6)),
    "quarter_scale": ("the cost volume at a quarter of the resolution", replace(SHIPPED, scale=0.25)),
    "full_scale": ("the cost volume at full resolution", replace(SHIPPED, scale=1.0)),
    "32_labels": ("32 labels instead of 64", replace(SHIPPED, labels=32)),
    "points_first": ("the frames' term 100 times lighter (the sparse points decide more)",
                     replace(SHIPPED, dense_weight=SHIPPED.dense_weight / 100)),
}


def measure(generated) -> dict:
    """Bad pixels and seconds of every variant on one burst."""
    synthetic = generated.generate()
    result = estimate_depth(synthetic.to_burst(), method="propagation")
    burst = replace(synthetic.to_burst().select(result.motion.frames), K=result.motion.K).as_float()
    points = result.initial.points
    row = {"burst": generated.name,
           "propagation": depth_errors(depth_from_inverse_depth(result.inverse_depth), synthetic.depth).bad_pixel_rate}
    for name, (_, config) in VARIANTS.items():
        start = time.perf_counter()
        refined = photometric_depth(burst, result.motion.reconstruction, points.xy, points.inverse_depth,
                                    result.inverse_depth, config)
        row[f"{name}_s"] = time.perf_counter() - start
        row[name] = depth_errors(depth_from_inverse_depth(refined.inverse_depth), synthetic.depth).bad_pixel_rate
    return row


def main() -> None:
    args = argument_parser(__doc__, "two bursts").parse_args()
    families = list(dict.fromkeys(burst.kind for burst in PHOTO_BURSTS))
    bursts = list(DEPTH_BURSTS) + [next(burst for burst in PHOTO_BURSTS if burst.kind == family)
                                   for family in families]
    bursts = bursts[:2] if args.quick else bursts
    rows = []
    for generated in bursts:
        rows.append(measure(generated))
        print(rows[-1], flush=True)
    names = ["propagation", *VARIANTS]
    summary = {name: {"median": float(np.median([row[name] for row in rows])),
                      "worst": float(np.max([row[name] for row in rows])),
                      "better_than_shipped": sum(row[name] < row["shipped"] for row in rows)} for name in names}
    for name in VARIANTS:
        summary[name]["seconds_median"] = float(np.median([row[f"{name}_s"] for row in rows]))
    variants = [{"name": name, "change": change} for name, (change, _) in VARIANTS.items()]
    report.write("photometric_ablations", {"run": run_info(__name__), "rows": rows, "summary": summary,
                                           "variants": variants, "n_bursts": len(rows)}, args.docs)


if __name__ == "__main__":
    main()
