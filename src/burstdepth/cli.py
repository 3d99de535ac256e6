"""The ``burstdepth`` command line: parses, calls the pipeline, writes outputs.

Every error a user can provoke is printed on one line with a non-zero exit.
"""

import argparse
import contextlib
import dataclasses
import signal
import sys
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from . import __version__
from .depth.baselines.plane_sweep import MAX_LABELS, PlaneSweepConfig
from .depth.photometric_cameras import CameraRefineConfig
from .depth.refine import RefineConfig
from .errors import BurstDepthError, BurstInputError
from .evaluation import depth_errors, motion_errors, psnr_db
from .exports import write_colmap_model, write_float_depth
from .held_signals import signals_held
from .io import DEFAULT_VIDEO_FRAMES, VIDEO_SUFFIXES, cameras_json, load_burst, read_intrinsics, write_json
from .motion.bundle_adjust import ROTATION_MODELS, BundleAdjustConfig
from .motion.track import EQUALIZATIONS, TrackConfig
from .output_folder import add_to_result, check_output_folder, read_manifest, staged_output
from .outputs import (
    depth_from_inverse_depth,
    submit_aligned_frames,
    write_depth,
    write_image,
    write_photographs,
    write_point_cloud,
)
from .photo import MERGE_METHODS
from .photo.align import AlignConfig
from .pipeline import CALIBRATIONS, METHODS, DepthResult, PipelineConfig, depth_view, estimate_depth, make_photographs
from .progress import Progress
from .types import INPUT_NORMALISATIONS, Burst

EXIT_ERROR = 1
PLY_MIN_CONFIDENCE = 0.3  # points.ply leaves out pixels of lower confidence


_STAGES: list[Progress] = []  # the running command's progress line (progress.Progress), if it has one


@contextlib.contextmanager
def _stage_line(quiet: bool) -> Iterator[None]:
    """Show the stages of the work inside on one progress line (on a terminal, unless ``quiet``)."""
    with Progress("burstdepth", quiet=quiet) as line:
        _STAGES.append(line)
        try:
            yield
        finally:
            _STAGES.remove(line)


def _stage(stage: str) -> None:
    """Report that a stage starts: on the progress line where there is one (else nothing, as on a pipe)."""
    if _STAGES:
        _STAGES[-1].advance(message=f"{stage} ...")


def _say(quiet: bool, message: str) -> None:
    if quiet:
        return
    if _STAGES:
        _STAGES[-1].say(message)
    else:
        print(message, file=sys.stderr, flush=True)


def _pipeline_config(args: argparse.Namespace) -> PipelineConfig:
    calibrate = args.calibrate if args.calibrate != "auto" else ("none" if args.intrinsics else "focal")
    return PipelineConfig(
        track=TrackConfig(equalization=args.equalization),
        calibrate=calibrate,
        bundle_adjust=BundleAdjustConfig(rotation_model=args.rotation_model),
        refine=RefineConfig(order=args.order, transform=args.transform, max_frames=args.refine_frames or None),
        plane_sweep=PlaneSweepConfig(labels=args.labels, scale=args.scale),
        equalize_input=args.equalize_input,
        working_long_side=args.working_size or None,
        align=AlignConfig(residual_flow=args.residual_flow),
        merge=args.merge,
        photometric_cameras=CameraRefineConfig() if args.camera_refinement else None,
    )


def _write_results(out: Path, burst: Burst, result: DepthResult) -> None:
    """Write cameras.json, reconstruction.npz, the depth files (depth.pfm and, where OpenCV can, depth.exr too),
    the point cloud and the COLMAP model (colmap/) into ``out``."""
    result.motion.reconstruction.save(out / "reconstruction.npz")
    write_depth(out, result.inverse_depth, result.confidence, result.reliable, result.warnings, result.motion.notes)
    depth = depth_from_inverse_depth(result.inverse_depth)
    write_float_depth(out, depth)
    write_colmap_model(out / "colmap", burst, result.motion.tracks, result.motion.reconstruction,
                       result.motion.distortion)
    keep = np.ones(depth.shape, bool) if result.confidence is None else result.confidence >= PLY_MIN_CONFIDENCE
    write_point_cloud(out / "points.ply", depth, burst.K, burst.images[burst.reference], keep)
    write_json(out / "cameras.json", cameras_json(burst, result.motion.reconstruction, result.motion.distortion,
                                                 result.motion.notes, result.motion.cameras_refined))


def _write_timings(out: Path, result: DepthResult, photographs_s: dict[str, float]) -> None:
    """timings.json: seconds per stage, the depth's and then the photographs'."""
    write_json(out / "timings.json", {"seconds": {**result.timings_s, **photographs_s}, "method": result.method})


def _summary(result: DepthResult) -> str:
    rec = result.motion.reconstruction
    stages = ", ".join(f"{name} {seconds:.2f} s" for name, seconds in result.timings_s.items())
    sparse = "" if result.initial is None else f"{len(result.initial.points.xy)} sparse depths; "
    return f"{rec.n_points} tracks, reprojection RMS {rec.reprojection_rms_px:.3f} px, {sparse}{stages}"


def _estimate(burst: Burst, config: PipelineConfig, method: str, quiet: bool, weights: Path | None = None) -> DepthResult:
    predictor = None
    if method == "dmvs" and weights is not None:
        from .nets import load_weights

        predictor = load_weights(weights)
    result = estimate_depth(burst, config, method=method, predictor=predictor,
                            progress=_stage)
    for note in result.motion.notes:
        _say(False, f"note: {note}")
    for warning in result.warnings:
        _say(False, f"warning: {warning}")
    return result


def _write_outputs(out: Path, burst: Burst, result: DepthResult, config: PipelineConfig, quiet: bool,
                   photographs: bool) -> dict[str, float]:
    """Write the depth's files (_write_results) into the folder ``out`` and, with ``photographs``, align, merge and
    refocus and write aligned/, denoised, fused, refocus (radiance.hdr) and report.html.

    One writer thread writes the depth's files while the frames are aligned, the aligned frames while they are
    merged (a second writer only takes cores from the merge: docs/findings.md), then the denoised and fused
    images while the refocus finishes and this thread makes the report. The aligned frames are written over the
    burst's own (their memory serves them): afterwards ``burst.images`` holds them, the reference unchanged.

    Returns:
        Seconds per photographic stage (none without ``photographs``).
    """
    from .report import frame_thumbnails, write_run_report

    with ThreadPoolExecutor(max_workers=1) as writer:
        # the writer's thread starts with its first task: a signal between the thread's start and its pool taking
        # note of it would leave it unjoined, writing into OUT's staging folder after that folder is removed
        with signals_held():
            depth_written = writer.submit(_write_results, out, burst, result)
        if not photographs:
            depth_written.result()
            return {}
        writes: list[Future] = []
        thumbnails = frame_thumbnails(burst.images)  # (the report's; the aligned frames are written over them)
        made = make_photographs(burst, result, config, progress=_stage,
                                on_aligned=lambda aligned: writes.extend(submit_aligned_frames(out, aligned, writer)),
                                overwrite_frames=True)
        merged = made.merged
        writes.append(writer.submit(write_photographs, out, merged.denoised, merged.fused, burst.bit_depth))
        writes.append(writer.submit(lambda: write_image(out / "refocus.png", made.refocused, burst.bit_depth)))
        if merged.radiance is not None:
            cv2.imwrite(str(out / "radiance.hdr"), cv2.cvtColor(merged.radiance, cv2.COLOR_RGB2BGR))
        depth_written.result()  # (report.html shows depth_preview.png)
        write_run_report(out, burst, result, made, thumbnails)
        for write in writes:
            write.result()
    levels = ", ".join(f"{level:+.2f}" for level in merged.levels_ev)
    _say(quiet, f"exposure levels (stops from the reference, {merged.gain_source}): {levels}")
    return made.timings_s


def recorded_options(args: argparse.Namespace) -> dict:
    """A command's options as the manifest records them (JSON values)."""
    return {name: (str(value) if isinstance(value, Path) else [str(v) for v in value] if isinstance(value, list)
                   else value) for name, value in vars(args).items() if name not in ("handler", "command")}


def run_command(args: argparse.Namespace) -> int:
    """`burstdepth run`: errors are raised (BurstDepthError, OSError), main prints them."""
    check_output_folder(args.out, args.frames)  # before any work
    if args.weights is not None and not args.weights.is_file():
        raise BurstInputError(f"--weights {args.weights}: no such file")
    if args.weights is not None and args.method != "dmvs":
        raise BurstInputError(f"--weights are the network's, which only --method dmvs runs (not {args.method})")
    K, intrinsics_size = (None, None) if args.intrinsics is None else read_intrinsics(args.intrinsics)
    _say(args.quiet, "reading frames ...")
    burst = load_burst(args.frames, K, reference=args.reference, video_frames=args.video_frames,
                       video_every=args.video_every, intrinsics_size=intrinsics_size)
    _say(args.quiet, f"{burst.n_frames} frames of {burst.size[0]}x{burst.size[1]}, reference {burst.files[burst.reference]}")
    for note in burst.notes:
        _say(False, f"note: {note}")
    if K is None:
        _say(False, f"note: {burst.intrinsics_source}")
    is_video = len(args.frames) == 1 and args.frames[0].suffix.lower() in VIDEO_SUFFIXES
    if is_video and burst.n_frames < args.video_frames:
        _say(False, f"note: {args.frames[0].name} gives only {burst.n_frames} frames at --every {args.video_every}, "
             f"fewer than the {args.video_frames} asked for; using them")
    config = _pipeline_config(args)
    with staged_output(args.out, "run", args.frames, recorded_options(args)) as folder, _stage_line(args.quiet):
        _run_into(folder, args, burst, config)
    _say(args.quiet, f"wrote {args.out}" + (" (depth only)" if args.depth_only else "")
         + ": depth.npy, cameras.json, " + ("" if args.depth_only else "denoised.png, fused.png, aligned/, ")
         + "report.html and the rest (manifest.json lists them)")
    return 0


_NOT_PASSED_ON = ("frames", "out", "quiet", "handler", "command")  # run's arguments that `batch` sets per burst


def run_arguments(source: Path, out: Path, options: dict) -> argparse.Namespace:
    """The parsed arguments of ``burstdepth run SOURCE --out OUT --quiet`` with ``options`` (run's option values by
    destination name, e.g. from a `batch` command line) in place of the defaults."""
    args = _parser().parse_args(["run", str(source), "--out", str(out), "--quiet"])
    for name, value in options.items():
        if name in _NOT_PASSED_ON:
            continue
        if not hasattr(args, name):
            raise BurstInputError(f"{name!r} is not an option of `burstdepth run` (use its destination names, "
                                  "e.g. 'method', 'depth_only', 'intrinsics')")
        setattr(args, name, Path(value) if name in ("intrinsics", "weights") and value is not None else value)
    return args


def _batch(args: argparse.Namespace) -> int:
    from .batch import run_batch

    run_names = vars(_parser().parse_args(["run", "frames", "--out", "out"]))
    options = {name: getattr(args, name) for name in run_names if name not in _NOT_PASSED_ON}
    failed = []
    with Progress("bursts", quiet=args.quiet) as progress:
        def report(row) -> None:
            progress.advance(message=f"{row.name}: {row.status}")
            if row.status == "failed":
                failed.append(row.name)
                progress.say(f"burstdepth: {row.name} failed: {row.message}")

        rows = run_batch(args.root, args.out, options, workers=args.workers, scheduler=args.scheduler,
                         resume=args.resume, on_row=report)
    done = sum(row.status == "done" for row in rows)
    complete = sum(row.status == "complete" for row in rows)
    _say(args.quiet, f"{len(rows)} bursts: {done} run, {complete} already complete, {len(failed)} failed; "
                     f"wrote {args.out / 'summary.json'} and summary.csv")
    return EXIT_ERROR if failed else 0


def _run_into(folder: Path, args: argparse.Namespace, burst: Burst, config: PipelineConfig) -> None:
    """The depth and (unless --depth-only) the photographs of a burst, written into ``folder``."""
    result = _estimate(burst, config, args.method, args.quiet, args.weights)
    motion = result.motion
    if motion.calibration is not None:
        focal = motion.K[0, 0]
        lens = f"focal length {focal:.1f} px"
        if config.calibrate == "focal+distortion":
            k1, k2 = motion.distortion
            lens += (f", radial distortion k1 {k1:+.4f}, k2 {k2:+.4f} (the depth, aligned frames and photographs "
                     "are of the undistorted frames)")
        _say(False, f"self-calibrated {lens} (started from a focal length of {burst.K[0, 0]:.1f} px)")
        burst = dataclasses.replace(burst, intrinsics_source=(
            f"{burst.intrinsics_source}; then self-calibrated in the bundle adjustment: {lens}"))
    burst = depth_view(burst, result)
    _say(args.quiet, _summary(result))
    photographs_s = _write_outputs(folder, burst, result, config, args.quiet, photographs=not args.depth_only)
    _write_timings(folder, result, photographs_s)


def _synth(args: argparse.Namespace) -> int:
    from .synth import generate_burst

    start = time.perf_counter()
    burst = generate_burst(
        seed=args.seed,
        n_frames=args.frames,
        width=args.width,
        height=args.height,
        sigma=args.sigma,
        bracketed=not args.constant_exposure,
    )
    with staged_output(args.out, "synth", options=recorded_options(args)) as folder:
        burst.save(folder)
    kind = "constant exposure" if args.constant_exposure else "bracketed"
    _say(args.quiet, f"wrote a {kind} burst of {args.frames} frames (sigma {args.sigma}) to {args.out} "
         f"in {time.perf_counter() - start:.1f} s")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from .synth import generate_burst, project_reference_points

    _say(False, "burstdepth demo: a generated bracketed burst (28 frames, 640x480, noise sigma 0.02) with exact "
         "ground truth; the full pipeline runs on it and is checked against the truth.")
    synthetic = generate_burst(seed=0, n_frames=28, width=640, height=480, sigma=0.02, bracketed=True)
    with staged_output(args.out, "demo", options=recorded_options(args)) as folder, _stage_line(quiet=False):
        synthetic.save(folder / "burst")
        burst = load_burst([folder / "burst" / "frames"], synthetic.K)
        result = _estimate(burst, PipelineConfig(), METHODS[0], quiet=False)
        _write_timings(folder, result, _write_outputs(folder, burst, result, PipelineConfig(), False, photographs=True))
        denoised = cv2.cvtColor(cv2.imread(str(folder / "denoised.png")), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    clean = synthetic.reference_at_exposure[0]
    rec = result.motion.reconstruction
    points, _ = project_reference_points(synthetic, rec.reference_xy)
    motion = motion_errors(rec, synthetic.cam_from_world_R, synthetic.cam_from_world_t, 1.0 / points[:, 2]).summary()
    depth = depth_errors(depth_from_inverse_depth(result.inverse_depth), synthetic.depth)
    print(_summary(result))
    print(
        f"against the ground truth: rotation error {motion['rotation_median_deg']:.4f} deg, "
        f"translation direction error {motion['translation_direction_median_deg']:.2f} deg (medians); "
        f"depth ({result.method}): {100 * depth.bad_pixel_rate:.1f} % bad pixels "
        f"(error > 10 % of the maximum depth), RMSE {depth.rmse:.3f} (true depths {synthetic.depth.min():.2f} to "
        f"{synthetic.depth.max():.2f})"
    )
    print(f"denoised reference: PSNR {psnr_db(denoised, clean):.1f} dB against the noise-free render, "
          f"the reference frame itself {psnr_db(burst.frame(0), clean):.1f} dB")
    print(f"burst in {args.out / 'burst'}; depth.npy, depth_preview.png, cameras.json, denoised.png, fused.png in "
          f"{args.out}")
    return 0


def _read_result(out: Path) -> tuple[np.ndarray, int, np.ndarray]:
    """The denoised photograph (H, W, 3), its bit depth and the depth (H, W) of a complete ``burstdepth run``
    output folder (its manifest checked).

    Raises:
        BurstInputError: the folder is not a complete, unchanged result of a run with photographs.
    """
    from .io import read_image

    read_manifest(out, ["denoised.png", "depth.npy"])
    image, bit_depth = read_image(out / "denoised.png")
    try:
        depth_map = np.load(out / "depth.npy", allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise BurstInputError(f"{out / 'depth.npy'} is unreadable ({error})") from None
    if depth_map.shape != image.shape[:2] or depth_map.dtype.kind != "f":
        raise BurstInputError(f"{out / 'depth.npy'} ({depth_map.dtype} {depth_map.shape}) is not the depth of "
                              f"{out / 'denoised.png'}")
    return image, bit_depth, depth_map


def _refocus(args: argparse.Namespace) -> int:
    from .photo.effects import RefocusConfig, focus_at, refocus

    image, bit_depth, depth = _read_result(args.out)
    height, width = depth.shape
    inverse_depth = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-12), 0.0)
    if args.focus_depth is not None:
        focus, where = 1.0 / args.focus_depth, f"depth {args.focus_depth:g}"
    else:
        x, y = (width // 2, height // 2) if args.focus is None else args.focus
        if not (0 <= x < width and 0 <= y < height):
            raise BurstInputError(f"--focus {x},{y} lies outside the {width}x{height} image")
        try:
            focus, _ = focus_at(inverse_depth, x, y)
        except ValueError as error:
            raise BurstInputError(str(error)) from None
        where = f"pixel {x},{y} (depth {1.0 / focus:.3f})"
    try:
        config = RefocusConfig(aperture_px=args.aperture)
    except ValueError as error:
        raise BurstInputError(f"--aperture: {error}") from None
    result = refocus(image, inverse_depth, focus, config)
    path = add_to_result(args.out, "refocus.png", lambda partial: write_image(partial, result, bit_depth))
    _say(args.quiet, f"focused at {where}, aperture {args.aperture:g} px: wrote {path}")
    return 0


def _stylize(args: argparse.Namespace) -> int:
    from .photo.effects import stylize

    image, bit_depth, depth = _read_result(args.out)
    try:
        result = stylize(image, depth, args.near, args.far, args.effect, outside=args.outside)
    except ValueError as error:
        raise BurstInputError(str(error)) from None
    path = add_to_result(args.out, "stylized.png", lambda partial: write_image(partial, result, bit_depth))
    where = "outside" if args.outside else "inside"
    _say(args.quiet, f"{args.effect} {where} depths {args.near:g} to {args.far:g}: wrote {path}")
    return 0


def _focus_pixel(text: str) -> tuple[int, int]:
    try:
        x, y = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y in pixels, got {text!r}") from None
    return x, y


def _label_count(text: str) -> int:
    value = int(text) if text.lstrip("-").isdigit() else None
    if value is None or not 2 <= value <= MAX_LABELS:
        raise argparse.ArgumentTypeError(f"expected a whole number from 2 to {MAX_LABELS}, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return int(text)


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not np.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _non_negative_float(text: str) -> float:
    value = _finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number of at least 0, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    value = _finite_float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _non_negative_int(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"expected a whole number (0 or more), got {text!r}")
    return int(text)


def _unit_scale(text: str) -> float:
    value = _finite_float(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {text!r}")
    return value


def _train(args: argparse.Namespace) -> int:
    from .nets import DataConfig, TrainConfig, train

    defaults = TrainConfig()
    try:
        config = TrainConfig(
            pretrain_steps=defaults.pretrain_steps if args.pretrain_steps is None else args.pretrain_steps,
            finetune_steps=defaults.finetune_steps if args.finetune_steps is None else args.finetune_steps,
            seed=args.seed,
            threads=args.threads,
            data=DataConfig.small_motion() if args.motion == "small" else DataConfig(),
            lr_finetune=defaults.lr_finetune if args.finetune_lr is None else args.finetune_lr,
            init_weights=None if args.init_weights is None else str(args.init_weights),
            input_normalisation=args.input_normalisation,
        )
    except ValueError as error:  # steps, threads or learning rate out of range
        raise BurstInputError(f"train: {error}") from None
    weights = train(config, args.out, resume=not args.restart, progress=not args.quiet)
    _say(args.quiet, f"trained weights in {weights}; to ship them, copy the file to burstdepth/nets/weights/")
    return 0


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors take one line (exit status 2, as argparse's)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _add_run_options(parser: argparse.ArgumentParser) -> None:
    """The options of `run` (all but its frames and --out), also taken by `batch` for every burst."""
    parser.add_argument("--intrinsics", type=Path,
                        help="JSON file with fx, fy, cx, cy in pixels (default: from EXIF, else a 60 degree field of view)")
    parser.add_argument("--calibrate", choices=("auto", *CALIBRATIONS), default="auto",
                        help="self-calibrate the focal length from the tracks, and with focal+distortion also radial "
                                "distortion k1, k2 (the outputs are then of the undistorted frames); auto: focal, only "
                                "without --intrinsics")
    parser.add_argument("--method", choices=METHODS, default=METHODS[0],
                        help="photometric (default): the propagated depth corrected by a semi-global cost volume over "
                                "every frame; dmvs: refine with the residual-flow network, the paper's method; "
                                "propagation: colour-guided propagation of the sparse depth only (the Im et al. 2015 baseline); "
                                "planesweep: plane sweep with a colour-variance cost (the Ha et al. 2016 baseline)")
    parser.add_argument("--labels", type=_label_count, default=PlaneSweepConfig.labels,
                        help=f"planesweep: number of planes (default {PlaneSweepConfig.labels}; Ha et al.'s paper: 256)")
    parser.add_argument("--scale", type=_unit_scale, default=PlaneSweepConfig.scale,
                        help=f"planesweep: working scale in (0, 1] (default {PlaneSweepConfig.scale}; Ha et al.'s paper: 1)")
    parser.add_argument("--working-size", type=_non_negative_int, default=PipelineConfig.working_long_side,
                        help="estimate the depth of larger frames at this long side, then upsample it guided by the "
                                f"reference (default {PipelineConfig.working_long_side}; 0: at the input resolution); "
                                "alignment and fusion always run at the input resolution")
    parser.add_argument("--equalize-input", action="store_true",
                        help="histogram-equalise every frame before estimating the depth (how the paper fed the "
                                "baselines bracketed frames; the photographs still use the frames as given)")
    parser.add_argument("--order", choices=("baseline", "capture"), default="baseline",
                        help="dmvs frame order: by increasing baseline with fusion (default), or the paper's capture order")
    parser.add_argument("--transform", choices=("exact", "paper"), default="exact",
                        help="flow-depth transform: exact per-pixel (default) or the paper's constant-vector form")
    parser.add_argument("--refine-frames", type=_non_negative_int, default=RefineConfig.max_frames,
                        help="dmvs refines with this many frames at most, those of the largest baselines "
                                f"(default {RefineConfig.max_frames}; 0: every frame, as the paper)")
    parser.add_argument("--weights", type=Path, help="network weights file for --method dmvs (default: the shipped weights)")
    parser.add_argument("--merge", choices=MERGE_METHODS, default=PipelineConfig.merge,
                        help="denoising: pixels (default) merges each pixel's frames that agree with the reference; "
                                "tiles also keeps each frame's coarse detail where it is slightly misaligned "
                                "(finer detail, several times slower; docs/merge.md)")
    parser.add_argument("--no-residual-flow", dest="residual_flow", action="store_false",
                        help="align the frames by the depth and cameras alone, without the sub-pixel flow to the "
                             "reference that corrects a slightly wrong depth (docs/merge.md)")
    parser.add_argument("--no-camera-refinement", dest="camera_refinement", action="store_false",
                        help="photometric: keep the bundle adjustment's cameras instead of refining them on the "
                             "photometric depth's pixels (docs/photometric_families.md)")
    parser.add_argument("--depth-only", action="store_true",
                        help="stop after the depth: no aligned frames, denoised or fused image")
    parser.add_argument("--frames", dest="video_frames", type=_positive_int, default=DEFAULT_VIDEO_FRAMES,
                        help=f"from a video: use at most this many frames (default {DEFAULT_VIDEO_FRAMES})")
    parser.add_argument("--every", dest="video_every", type=_positive_int, default=1,
                        help="from a video: use every k-th frame (default 1)")
    parser.add_argument("--reference", type=int, default=0, help="index of the reference frame (default: 0, the first)")
    parser.add_argument("--rotation-model", choices=ROTATION_MODELS, default="exact",
                        help="exact exponential map (default) or the paper's first-order model")
    parser.add_argument("--equalization", choices=EQUALIZATIONS, default="global",
                        help="histogram equalisation of the tracking copies (default: global, as the paper)")
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="burstdepth", description="Depth, camera motion and better photographs from a hand-held burst.")
    parser.add_argument("--version", action="version", version=f"burstdepth {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    run = commands.add_parser("run", help="depth and camera motion of a burst")
    run.add_argument("frames", nargs="+", type=Path, help="a folder of images or camera RAW files (sorted by name), image files in capture order, or one video")
    run.add_argument("--out", type=Path, required=True, help="output folder")
    _add_run_options(run)
    run.set_defaults(handler=run_command)

    batch = commands.add_parser("batch", help="run every burst under a folder, in parallel on Dask")
    batch.add_argument("root", type=Path, help="a folder whose sub-folders of images and video files are the bursts")
    batch.add_argument("--out", type=Path, required=True, help="output folder: OUT/NAME/ per burst, and OUT/summary.json, summary.csv")
    batch.add_argument("--workers", type=_positive_int,
                       help="worker processes of the local Dask cluster, one thread each (default: one per core)")
    batch.add_argument("--scheduler", help="address of an existing Dask scheduler (tcp://host:8786) to run on instead; "
                                            "its workers must see ROOT and OUT under the same paths")
    batch.add_argument("--resume", action="store_true",
                       help="skip the bursts whose output in OUT is complete and of the same options (checked against its manifest)")
    _add_run_options(batch)
    batch.set_defaults(handler=_batch)

    synth = commands.add_parser("synth", help="write a generated burst with exact ground truth")
    synth.add_argument("out", type=Path, help="output folder")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--sigma", type=_non_negative_float, default=0.02,
                       help="signal-dependent noise level (default 0.02)")
    synth.add_argument("--constant-exposure", action="store_true", help="no exposure bracketing")
    synth.add_argument("--frames", type=_positive_int, default=28)
    synth.add_argument("--width", type=_positive_int, default=640)
    synth.add_argument("--height", type=_positive_int, default=480)
    synth.add_argument("--quiet", action="store_true")
    synth.set_defaults(handler=_synth)

    train = commands.add_parser("train", help="train the residual-flow network on generated data (resumable)")
    train.add_argument("--out", type=Path, default=Path("residual_flow_train"),
                       help="folder for checkpoints, the log and the weights (default: ./residual_flow_train)")
    train.add_argument("--pretrain-steps", type=int, help="pre-training steps (default: the TrainConfig default)")
    train.add_argument("--finetune-steps", type=int, help="fine-tuning steps (default: the TrainConfig default)")
    train.add_argument("--finetune-lr", type=_positive_float, help="fine-tuning learning rate (default: 1e-5, the paper's)")
    train.add_argument("--init-weights", type=Path,
                       help="start from these weights (with --pretrain-steps 0: fine-tune them further)")
    train.add_argument("--motion", choices=("hand-held", "small"), default="hand-held",
                       help="training flows: hand-held (up to about 8 px, the default) or small "
                            "(the 0.2-3 px flows and 0.01-0.3 px initial errors of propagated bursts)")
    train.add_argument("--input-normalisation", choices=INPUT_NORMALISATIONS,
                       help="of the images: per_image (each image's own mean and spread per channel, the default) "
                            "or imagenet (the paper's); with --init-weights, theirs")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--threads", type=_positive_int, default=2, help="CPU threads (use 1 on a busy machine)")
    train.add_argument("--restart", action="store_true", help="ignore checkpoints in --out and start over")
    train.add_argument("--quiet", action="store_true")
    train.set_defaults(handler=_train)

    refocus = commands.add_parser("refocus", help="synthetic refocus of a run's denoised photograph (thin lens)")
    refocus.add_argument("out", type=Path, help="the output folder of `burstdepth run`")
    focus = refocus.add_mutually_exclusive_group()
    focus.add_argument("--focus", type=_focus_pixel, help="x,y: focus on the depth at this pixel (default: the centre)")
    focus.add_argument("--focus-depth", type=_positive_float, help="focus at this depth (gauge of cameras.json)")
    refocus.add_argument("--aperture", type=_non_negative_float, default=12.0,
                         help="blur radius in px of a point one median inverse depth off the focus plane (default 12)")
    refocus.add_argument("--quiet", action="store_true")
    refocus.set_defaults(handler=_refocus)

    stylize = commands.add_parser("stylize", help="apply an effect inside (or outside) a depth range")
    stylize.add_argument("out", type=Path, help="the output folder of `burstdepth run`")
    stylize.add_argument("--near", type=_non_negative_float, required=True,
                         help="nearest depth of the range (gauge of cameras.json)")
    stylize.add_argument("--far", type=_positive_float, required=True, help="farthest depth of the range")
    stylize.add_argument("--effect", choices=("grayscale", "blur", "darken"), default="grayscale")
    stylize.add_argument("--outside", action="store_true", help="apply the effect outside the range instead")
    stylize.add_argument("--quiet", action="store_true")
    stylize.set_defaults(handler=_stylize)

    demo = commands.add_parser("demo", help="run on an embedded generated burst and check against its ground truth")
    demo.add_argument("--out", type=Path, default=Path("burstdepth-demo"), help="output folder (default: ./burstdepth-demo)")
    demo.set_defaults(handler=_demo)
    return parser


class _Terminated(BaseException):
    """SIGTERM arrived: the command stops as on Ctrl-C, its unfinished output removed."""


def _terminate(signum, frame) -> None:
    raise _Terminated()


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command given by ``argv`` (default: the process's arguments); returns the exit status."""
    args = _parser().parse_args(argv)
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if in_main_thread else None
    try:
        return args.handler(args)
    except BurstDepthError as error:
        print(f"burstdepth: error: {error}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as error:  # a folder that cannot be written, a full disk
        print(f"burstdepth: error: {error.strerror or error}"
              + (f": {error.filename}" if error.filename else ""), file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("burstdepth: interrupted", file=sys.stderr)
        return 130
    except _Terminated:
        print("burstdepth: terminated", file=sys.stderr)
        return 143
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)
