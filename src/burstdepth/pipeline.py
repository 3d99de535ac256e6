"""The pipeline: calls the stages in order and times them, nothing else."""

import time
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable, Literal, get_args

import cv2
import numpy as np

from .depth.baselines.plane_sweep import PlaneSweepConfig, refine_sweep, sweep, sweep_labels
from .depth.derotate import derotate
from .depth.initial import InitialDepth, InitialDepthConfig, sparse_points
from .depth.median_filter import weighted_median
from .depth.photometric import Frames, PhotometricConfig, photometric_depth, with_cameras
from .depth.photometric_cameras import CameraRefineConfig, refine_cameras
from .depth.plane_fill import fit_plane, plane_inverse_depth
from .depth.propagation import propagate
from .depth.refine import Predictor, RefineConfig, refine
from .depth.upsample import downscaled_burst, guided_upsample, rescaled_reconstruction, rescaled_tracks, working_size
from .errors import ReconstructionError, TooLittleParallaxError
from .geometry.camera import pixel_rays, project, scaled_intrinsics
from .geometry.distortion import NO_DISTORTION, Distortion, undistort_frames
from .geometry.flow_depth import derotated_translation, flow_basis_at
from .held_signals import imported_holding_signals
from .io import MIN_FRAMES
from .motion.bundle_adjust import BundleAdjustConfig, bundle_adjust, bundle_adjust_lens
from .motion.calibrate import FocalCalibration, calibrate_focal, undistorted_tracks
from .motion.track import MIN_TRACKS_PER_FRAME, TrackConfig, equalized_frames, track, weak_frames
from .outputs import depth_from_inverse_depth
from .photo import MERGE_METHODS
from .photo.align import AlignConfig, AlignedBurst, align
from .types import Burst, Reconstruction, Tracks

if TYPE_CHECKING:
    from .photo.merge import MergedBurst

Method = Literal["photometric", "dmvs", "propagation", "planesweep"]
METHODS: tuple[str, ...] = get_args(Method)  # the first is the default
Calibration = Literal["none", "focal", "focal+distortion"]
CALIBRATIONS: tuple[str, ...] = get_args(Calibration)
_CONFIDENT_LEVEL = 0.3  # pixels of at least this confidence count as confident ...
_MIN_CONFIDENT_SHARE = 0.2  # ... and a depth map with fewer is reported as unreliable
# a refined depth further than this share of its inverse-depth range (the bad-pixel metric's tolerance) from the
# propagated depth it started from, over more than _MAX_DISAGREEING_SHARE of the image, is reported as unreliable
_DISAGREEMENT = 0.1
_MAX_DISAGREEING_SHARE = 0.4
# a pixel farther than this share of the long side from every sparse point (tracks and grid samples) is untracked,
# and a depth map with more than _MAX_UNTRACKED_SHARE of them is reported as unreliable: the tracks do not measure it
_UNTRACKED_RADIUS = 0.075
_MAX_UNTRACKED_SHARE = 0.25
# the nearest and farthest sparse points (2nd and 98th percentile of w) must move against each other by this
# much in some frame for the depth to be seen; below it, the depth is unreliable and its confidence kept low
MIN_DEPTH_PARALLAX_PX = 0.5
# the confidence of a depth the tracks barely show, at most: as much as photo.align still uses (its _MIN_CONFIDENCE)
_UNRELIABLE_CONFIDENCE = 0.1
FLAT_DEPTH_NOTE = ("the cameras barely translate (a tripod or a pure rotation?), so no depth was read: the depth map "
                   "is a plane at one distance, and the frames are aligned by their rotations")
# the motion the depth explains beyond a homography per frame must be this many times the tracks' noise
# (MotionResult.depth_signal_to_noise) for the depth to be seen in them: the usual three-sigma detection
MIN_DEPTH_SIGNAL_TO_NOISE = 3.0
_MIN_HOMOGRAPHY_TRACKS = 8
_MIN_FITTED_SHARE = 0.5  # a frame the bundle adjustment fits fewer tracks of than this share of the typical frame's ...
_MAX_LEFT_OUT_ROUNDS = 3  # ... or too few tracks are followed into, is left out; at most this many rounds of it


@dataclass(frozen=True)
class PipelineConfig:
    track: TrackConfig = field(default_factory=TrackConfig)
    # self-calibrate the focal length before the bundle adjustment ("focal"), and then radial distortion in it
    calibrate: Calibration = "none"
    bundle_adjust: BundleAdjustConfig = field(default_factory=BundleAdjustConfig)
    initial_depth: InitialDepthConfig = field(default_factory=InitialDepthConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    merge: str = "pixels"  # photo.merge.MERGE_METHODS: pixel by pixel, or tile by tile (finer, slower)
    plane_sweep: PlaneSweepConfig = field(default_factory=PlaneSweepConfig)
    photometric: PhotometricConfig = field(default_factory=PhotometricConfig)
    # "photometric" refines the cameras on its depth (depth.photometric_cameras); None: the bundle adjustment's
    photometric_cameras: CameraRefineConfig | None = field(default_factory=CameraRefineConfig)
    equalize_input: bool = False  # histogram-equalise every frame before the depth (the paper's baselines on brackets)
    working_long_side: int | None = 1024  # larger frames: depth at this long side, then guided upsampling (None: off)

    def __post_init__(self):
        if self.calibrate not in CALIBRATIONS:
            raise ValueError(f"unknown calibration {self.calibrate!r}: use one of {', '.join(CALIBRATIONS)}")
        if self.merge not in MERGE_METHODS:
            raise ValueError(f"unknown merge method {self.merge!r}: use one of {', '.join(MERGE_METHODS)}")
        if self.working_long_side is not None and self.working_long_side < 1:
            raise ValueError(f"the working size must be at least 1 px (or None: no limit), got {self.working_long_side}")


@dataclass(frozen=True)
class MotionResult:
    """Structure from small motion: tracks, cameras, sparse points, the intrinsics used (3, 3), seconds per stage.

    ``calibration`` holds the focal-length search when it ran (PipelineConfig.calibrate), else None.
    ``distortion`` is the frames' radial distortion (k1, k2, geometry.distortion) when it was calibrated:
    then the tracks, the reconstruction and every later stage are in the pinhole image, the frames
    undistorted (depth_view).
    """

    tracks: Tracks
    reconstruction: Reconstruction
    timings_s: dict[str, float]
    K: np.ndarray
    calibration: FocalCalibration | None = None
    distortion: Distortion = NO_DISTORTION
    frames: tuple[int, ...] | None = None
    notes: tuple[str, ...] = ()
    bundle_adjusted: Reconstruction | None = None  # the bundle adjustment's cameras where the photometric
    # refinement (depth.photometric_cameras) moved some
    sees_depth: bool = True  # False: the cameras barely translate (a tripod, a pure rotation), no depth is read

    @property
    def cameras_refined(self) -> int:
        """How many frames' cameras the photometric refinement moved (0 where it did not run)."""
        if self.bundle_adjusted is None:
            return 0
        before, after = self.bundle_adjusted, self.reconstruction
        moved = np.any(before.cam_from_world_R != after.cam_from_world_R, axis=(1, 2))
        return int(np.sum(moved | np.any(before.cam_from_world_t != after.cam_from_world_t, axis=1)))

    def depth_parallax_px(self) -> float:
        """How far the nearest and farthest sparse points (the 2nd and 98th percentile of their inverse depths)
        move against each other in the frame where they move most, px: the typical ``|a_i| (w_near - w_far)``
        over the points, a_i the flow per unit inverse depth (geometry.flow_depth)."""
        rec = self.reconstruction
        in_front = rec.inverse_depth > 0
        if in_front.sum() < 2:
            return 0.0
        far, near = np.percentile(rec.inverse_depth[in_front], [2, 98])
        x, y = rec.reference_xy[in_front, 0], rec.reference_xy[in_front, 1]
        largest = 0.0
        for i, (R, t) in enumerate(zip(rec.cam_from_world_R, rec.cam_from_world_t)):
            if i != rec.reference:
                basis = flow_basis_at(self.K, derotated_translation(R, t), x, y)
                largest = max(largest, float(np.median(np.hypot(basis[:, 0], basis[:, 1]))) * (near - far))
        return largest

    def depth_signal_to_noise(self) -> float:
        """How clearly the tracks show depth: the motion that one homography per frame (which needs no depth)
        leaves unexplained beyond the tracks' noise, summed over the frames, against that noise.

        Per frame i, on its inlier tracks, the RMS residual H_i of a least-squares homography and B_i of the
        bundle adjustment (the noise); the result is ``sqrt(sum_i max(H_i^2 - B_i^2, 0)) / median_i B_i``.
        Near 0: the tracks show no depth beyond their noise.
        """
        rec = self.reconstruction
        rays = pixel_rays(self.K, rec.reference_xy) / rec.inverse_depth[:, None]
        planar_px, adjusted_px = [], []
        for i, (R, t) in enumerate(zip(rec.cam_from_world_R, rec.cam_from_world_t)):
            inliers = rec.inliers[i]
            if i == rec.reference or inliers.sum() < _MIN_HOMOGRAPHY_TRACKS:
                continue
            seen = self.tracks.xy[i, rec.track_indices[inliers]]
            H, _ = cv2.findHomography(rec.reference_xy[inliers], seen, 0)  # least squares over all of them
            if H is None:
                continue
            planar_px.append(_rms(cv2.perspectiveTransform(rec.reference_xy[inliers][None], H)[0] - seen))
            adjusted_px.append(_rms(project(self.K, rays[inliers] @ R.T + t) - seen))
        if not adjusted_px:
            return 0.0
        planar, adjusted = np.array(planar_px), np.array(adjusted_px)
        signal = np.sqrt(np.sum(np.maximum(planar**2 - adjusted**2, 0.0)))
        return float(signal / max(np.median(adjusted), 1e-9))


def _rms(error_px: np.ndarray) -> float:
    """RMS of (N, 2) errors' lengths."""
    return float(np.sqrt(np.mean(np.sum(error_px**2, axis=-1))))


@dataclass(frozen=True)
class DepthResult:
    """Depth of the reference view and everything it was computed from.

    Attributes:
        motion: tracks and cameras (of the frames ``motion.frames``: frames that could not be posed are left
            out, and ``motion.notes`` says which).
        initial: the propagated initial depth and its sparse points (None for "planesweep", which has none),
            at the working resolution.
        inverse_depth: (H, W) float32 final inverse depth at the input resolution, gauge of the reconstruction.
        confidence: (H, W) float32 in [0, 1], or None where the method gives none.
        method: which method made ``inverse_depth``.
        timings_s: seconds per stage, in the order run.
        warnings: sentences for the user about a degraded result (empty when all is well).
        working_size: (width, height) the depth stages ran at (the input size unless it was larger than
            PipelineConfig.working_long_side). ``motion`` is given at the input resolution either way.
        reliable: False where the depth cannot be trusted: the tracks barely show it (too little parallax, or
            a homography per frame explains them nearly as well: MotionResult.depth_parallax_px and
            depth_signal_to_noise; the confidence is then capped at
            _UNRELIABLE_CONFIDENCE), its confidence is low almost everywhere, much of the image lies far from
            every tracked point, or the refinement and the propagated depth it started from disagree over much of
            the image (``warnings`` says why).
    """

    motion: MotionResult
    initial: InitialDepth | None
    inverse_depth: np.ndarray
    confidence: np.ndarray | None
    method: Method
    timings_s: dict[str, float]
    warnings: tuple[str, ...] = ()
    working_size: tuple[int, int] | None = None
    reliable: bool = True


@contextmanager
def _timed(timings_s: dict[str, float], stage: str):
    """Add the block's seconds to ``timings_s[stage]`` (a stage run again, e.g. after leaving a frame out, adds up)."""
    start = time.perf_counter()
    yield
    timings_s[stage] = timings_s.get(stage, 0.0) + time.perf_counter() - start


def structure_from_small_motion(burst: Burst, config: PipelineConfig = PipelineConfig()) -> MotionResult:
    """Camera motion and sparse structure of a burst (paper Sec. 2.1).

    A frame that cannot be posed with the others, too few tracks followed into it (saturated, black, blurred,
    of another scene) or too few of its tracks fitted by the bundle adjustment (a stray shot), is left out and
    the rest solved again; ``MotionResult.frames`` and ``notes`` say which.

    Raises:
        ReconstructionError: the burst has too little texture or motion, or fewer than io.MIN_FRAMES
            frames (the reference among them) can be posed.
    """
    timings_s: dict[str, float] = {}
    frames, notes = tuple(range(burst.n_frames)), []
    for _ in range(_MAX_LEFT_OUT_ROUNDS + 1):
        view = burst.select(frames)
        motion = _structure_from_small_motion(view, config, timings_s)
        left_out = _frames_to_leave_out(view, motion)
        if not left_out:
            return replace(motion, frames=frames, notes=tuple(notes))
        if view.reference in left_out or len(frames) - len(left_out) < MIN_FRAMES:
            raise ReconstructionError("; ".join(left_out.values()) + ": too few frames can be posed together; "
                                      "remove the frames that do not belong to the burst")
        notes += [f"{why}: it is left out" for why in left_out.values()]
        frames = tuple(frame for k, frame in enumerate(frames) if k not in left_out)
    raise ReconstructionError("; ".join(notes) + ": the frames left still do not fit one camera motion")


def _structure_from_small_motion(burst: Burst, config: PipelineConfig, timings_s: dict[str, float]) -> MotionResult:
    """structure_from_small_motion of every frame of ``burst``; stage times are added to ``timings_s``.

    Raises:
        ReconstructionError: too little texture or motion.
    """
    with _timed(timings_s, "track"):
        tracks = track(burst, config.track)
    if weak_frames(tracks):  # not posed: the frames are left out first (structure_from_small_motion)
        return MotionResult(tracks, None, timings_s, burst.K)
    K, calibration, distortion = burst.K, None, NO_DISTORTION
    try:
        if config.calibrate in ("focal", "focal+distortion"):
            with _timed(timings_s, "calibrate"):
                calibration = calibrate_focal(tracks, burst.K, config.bundle_adjust)
            K = calibration.K
        with _timed(timings_s, "bundle_adjust"):
            if config.calibrate == "focal+distortion":
                reconstruction, K, distortion = bundle_adjust_lens(tracks, K, config.bundle_adjust)
                tracks = undistorted_tracks(tracks, K, distortion)
            else:
                reconstruction = bundle_adjust(tracks, K, config.bundle_adjust)
    except TooLittleParallaxError as error:  # a tripod or a pure rotation: the rotations still align the frames
        reconstruction = error.reconstruction
        if config.calibrate != "none":  # refused while calibrating: no focal length can be told without parallax
            with _timed(timings_s, "bundle_adjust"):
                try:
                    reconstruction = bundle_adjust(tracks, burst.K, config.bundle_adjust)
                except TooLittleParallaxError as at_given_focal:
                    reconstruction = at_given_focal.reconstruction
        return MotionResult(tracks, reconstruction, timings_s, burst.K, sees_depth=False)
    return MotionResult(tracks, reconstruction, timings_s, K, calibration, distortion)


def _frames_to_leave_out(burst: Burst, motion: MotionResult) -> dict[int, str]:
    """The frames of ``burst`` that ``motion`` could not pose, each with a sentence why."""
    if motion.reconstruction is None:
        visible = motion.tracks.visible.sum(axis=1)
        return {i: f"frame {burst.files[i]}: only {visible[i]} of the features could be tracked into it (need "
                   f"{MIN_TRACKS_PER_FRAME}; is it saturated, black, blurred or of another scene?)"
                for i in weak_frames(motion.tracks)}
    fitted = motion.reconstruction.inliers.sum(axis=1)
    others = [i for i in range(burst.n_frames) if i != burst.reference]
    typical = float(np.median(fitted[others]))
    return {i: f"frame {burst.files[i]}: only {fitted[i]} of its tracks fit one camera motion with the other "
               f"frames' (typically {typical:.0f}; a stray shot?)"
            for i in others if fitted[i] < _MIN_FITTED_SHARE * typical}


def depth_view(burst: Burst, depth: "DepthResult") -> Burst:
    """The burst as its depth sees it: the frames it was computed from (frames left out dropped), the
    intrinsics it was computed with and, where radial distortion was calibrated, the frames undistorted (the
    depth is that of the pinhole reference view)."""
    view = replace(burst.select(depth.motion.frames), K=depth.motion.K)
    if depth.motion.distortion != NO_DISTORTION:
        view = replace(view, images=undistort_frames(view.images, depth.motion.K, depth.motion.distortion))
    return view


def estimate_depth(
    burst: Burst,
    config: PipelineConfig = PipelineConfig(),
    method: Method = METHODS[0],
    predictor: Predictor | None = None,
    progress: Callable[[str], None] = lambda stage: None,
) -> DepthResult:
    """Depth of the reference view: structure from small motion, then the dense stages.

    Frames with a long side above ``config.working_long_side`` are processed
    downscaled to it; the depth comes back at the input resolution (guided
    upsampling, depth.upsample) and the cameras in the input's pixels.

    Args:
        burst: the frames and intrinsics.
        config: settings of every stage.
        method: "photometric" (the default) corrects the propagated depth by a semi-global cost volume over
            every frame (depth.photometric); "dmvs" refines it with the residual-flow network (the paper's
            method); "propagation" stops after the colour-guided propagation of the sparse points (the Im et
            al. 2015 baseline); "planesweep" is the Ha et al. 2016 baseline (depth.baselines.plane_sweep).
        predictor: the residual-flow network; default: the shipped one
            (burstdepth.nets.load_default()), loaded only for "dmvs".
        progress: called with a short description before each stage.

    Raises:
        ReconstructionError: too little texture or motion.
        WeightsError: the network weights are missing or corrupt ("dmvs").
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: use one of {', '.join(METHODS)}")
    timings_s: dict[str, float] = {}
    if config.equalize_input:
        with _timed(timings_s, "equalize"):
            burst = replace(burst, images=equalized_frames(burst.as_float().images))
    size = working_size(burst.size, config.working_long_side)
    if size == burst.size:
        return replace(_estimate_depth_as_given(burst, config, method, predictor, progress, timings_s),
                       working_size=size)
    progress(f"working at {size[0]}x{size[1]}")
    with _timed(timings_s, "downscale"):
        working, scale = downscaled_burst(burst, size)
    result = _estimate_depth_as_given(working, config, method, predictor, progress, timings_s)
    progress(f"upsampling the depth to {burst.size[0]}x{burst.size[1]}")
    with _timed(timings_s, "upsample"):
        motion = _motion_at_input_resolution(result.motion, scale)
        reference = burst.frame(burst.reference)
        if motion.distortion != NO_DISTORTION:
            reference = undistort_frames(reference[None], motion.K, motion.distortion)[0]
        inverse_depth = guided_upsample(result.inverse_depth, reference)
        confidence = None if result.confidence is None else cv2.resize(
            result.confidence, burst.size, interpolation=cv2.INTER_LINEAR)
    return replace(result, motion=motion, inverse_depth=inverse_depth, confidence=confidence, working_size=size)


def _motion_at_input_resolution(motion: MotionResult, scale: tuple[float, float]) -> MotionResult:
    """The structure from small motion of a burst downscaled by ``scale``, in the input's pixels."""
    back = (1.0 / scale[0], 1.0 / scale[1])
    calibration = motion.calibration
    if calibration is not None:
        calibration = replace(calibration, K=scaled_intrinsics(calibration.K, back),
                              tried_px=tuple(back[0] * f for f in calibration.tried_px))
    bundle_adjusted = motion.bundle_adjusted
    if bundle_adjusted is not None:
        bundle_adjusted = rescaled_reconstruction(bundle_adjusted, back)
    return replace(motion, tracks=rescaled_tracks(motion.tracks, back), K=scaled_intrinsics(motion.K, back),
                   reconstruction=rescaled_reconstruction(motion.reconstruction, back), calibration=calibration,
                   bundle_adjusted=bundle_adjusted)


def _estimate_depth_as_given(burst: Burst, config: PipelineConfig, method: Method, predictor: Predictor | None,
                             progress: Callable[[str], None], timings_s: dict[str, float]) -> DepthResult:
    """estimate_depth at the burst's own resolution; stage times are added to ``timings_s``."""
    burst = burst.as_float()  # once for all the stages (the working-size burst is float already)
    progress("tracking features and adjusting the cameras")
    motion = structure_from_small_motion(burst, config)
    burst = replace(burst.select(motion.frames), K=motion.K)  # frames left out dropped; the calibrated intrinsics
    timings_s.update(motion.timings_s)
    if motion.distortion != NO_DISTORTION:
        progress("undistorting the frames")
        with _timed(timings_s, "undistort"):
            burst = replace(burst, images=undistort_frames(burst.images, motion.K, motion.distortion))
    if not motion.sees_depth:
        # no depth to read: a plane at the sparse points' median depth (the gauge's unit), confidence 0; the frames
        # align by their rotations (_judged says why)
        width, height = burst.size
        depth = DepthResult(motion, None, np.ones((height, width), np.float32), np.zeros((height, width), np.float32),
                            method, timings_s)
    elif method == "planesweep":
        depth = _plane_sweep_depth(burst, motion, config, timings_s, progress)
    else:
        depth = _propagated_or_refined_depth(burst, motion, config, method, predictor, progress, timings_s)
    return _judged(depth)


def _propagated_or_refined_depth(burst: Burst, motion: MotionResult, config: PipelineConfig, method: Method,
                                 predictor: Predictor | None, progress: Callable[[str], None],
                                 timings_s: dict[str, float]) -> DepthResult:
    """The dense stages of "propagation", "photometric" and "dmvs" after structure from small motion."""
    progress("triangulating depth samples and propagating them")
    with _timed(timings_s, "sample_depths"):
        points, n_tracks = sparse_points(burst, motion.reconstruction, config.initial_depth, config.track.equalization)
    with _timed(timings_s, "propagate"):
        dense = propagate(burst.images[burst.reference], points.xy, points.inverse_depth, config.initial_depth.propagation)
    with _timed(timings_s, "median_filter"):
        dense = weighted_median(dense, burst.images[burst.reference], config.initial_depth.median)
    initial = InitialDepth(dense, points, n_tracks)
    if method == "propagation":
        return DepthResult(motion, initial, dense, None, method, timings_s)
    if method == "photometric":
        progress(f"refining the depth with every frame over {config.photometric.labels} inverse depths")
        with _timed(timings_s, "photometric"):
            refined = photometric_depth(burst, motion.reconstruction, points.xy, points.inverse_depth, dense,
                                        config.photometric, config.initial_depth.propagation,
                                        config.initial_depth.median)
        kept = () if refined.note is None else (refined.note,)
        if refined.confidence is not None and config.photometric_cameras is not None:
            progress("refining the cameras on every confident pixel")
            with _timed(timings_s, "photometric_cameras"):
                motion = _photometrically_posed(burst, motion, refined, config.photometric_cameras)
        inverse_depth, confidence = refined.inverse_depth, refined.confidence
        radius = config.photometric.plane_fill_radius
        if radius > 0 and confidence is not None:
            distance_px = point_distance_px(points.xy, inverse_depth.shape)
            long_side = max(inverse_depth.shape)
            if np.mean(distance_px > _UNTRACKED_RADIUS * long_side) > _MAX_UNTRACKED_SHARE:
                progress("fitting one plane to the frames where the tracks miss the scene")
                with _timed(timings_s, "plane_fill"):
                    inverse_depth, confidence, note = _plane_filled(
                        inverse_depth, confidence, distance_px > radius * long_side, radius, refined.frames,
                        motion.reconstruction)
                kept += (note,)
        return DepthResult(motion, initial, inverse_depth, confidence, method, timings_s, kept)

    if predictor is None:
        progress("loading the residual-flow network")
        with _timed(timings_s, "load_network"):
            from .nets import load_default

            predictor = load_default()
    progress("de-rotating the frames")
    with _timed(timings_s, "derotate"):
        derotated = derotate(burst, motion.reconstruction, config.refine.transform)
    others, limit = burst.n_frames - 1, config.refine.max_frames
    used = f"{others} frames" if limit is None or limit >= others else (
        f"{limit} of the {others} other frames (those of largest baseline)")
    progress(f"refining the depth with the residual-flow network over {used}")
    with _timed(timings_s, "refine"):
        refined = refine(derotated, burst.K, dense, predictor, config.refine)
    known = np.isfinite(refined.inverse_depth) & (refined.inverse_depth > 0)
    inverse_depth = np.where(known, refined.inverse_depth, 0.0).astype(np.float32)
    confidence = np.where(known, refined.confidence, 0.0).astype(np.float32)
    return DepthResult(motion, initial, inverse_depth, confidence, method, timings_s)


def _photometrically_posed(burst: Burst, motion: MotionResult, depth, config: CameraRefineConfig) -> MotionResult:
    """The motion with its cameras refined on the photometric ``depth`` (depth.photometric.PhotometricDepth) of the
    burst the depth saw (its tracks, like its frames, in the pinhole image)."""
    frames = depth.frames
    small = frames.size
    refined = refine_cameras(frames, motion.reconstruction, motion.tracks.xy, frames.size[0] / burst.size[0],
                             cv2.resize(depth.inverse_depth, small, interpolation=cv2.INTER_AREA),
                             cv2.resize(depth.confidence, small, interpolation=cv2.INTER_AREA), config)
    if not refined.refined.any():
        return motion
    return replace(motion, reconstruction=refined.reconstruction, bundle_adjusted=motion.reconstruction)


def _plane_filled(inverse_depth: np.ndarray, confidence: np.ndarray, region: np.ndarray, radius: float,
                  frames: Frames, reconstruction: Reconstruction) -> tuple[np.ndarray, np.ndarray, str]:
    """The (H, W) inverse depth and confidence with the (H, W) region, the pixels farther than ``radius`` of the
    long side from every sparse point, on the one plane the working frames (through the reconstruction's cameras)
    show there (depth.plane_fill), its confidence at most _UNRELIABLE_CONFIDENCE (a guess the tracks do not
    confirm); and a note saying so, or why both are kept as they were."""
    frames = with_cameras(frames, reconstruction)
    working_region = cv2.resize(region.astype(np.uint8), frames.size, interpolation=cv2.INTER_NEAREST) > 0
    working = cv2.resize(inverse_depth, frames.size, interpolation=cv2.INTER_AREA)
    where = (f"the {100 * region.mean():.0f} % of the image farther than "
             f"{radius * max(region.shape):.0f} px from every tracked point")
    plane = fit_plane(frames, working_region, float(np.median(working[working_region])))
    if plane is None:
        return inverse_depth, confidence, f"no plane fits the frames over {where}, so the frames' depth is kept there"
    filled = plane_inverse_depth(plane, region.shape, frames.size[0] / region.shape[1])
    return (np.where(region, filled, inverse_depth).astype(np.float32),
            np.where(region, np.minimum(confidence, _UNRELIABLE_CONFIDENCE), confidence),
            f"{where} is taken as one plane, the one the frames show there")


def untracked_pixels(depth: DepthResult) -> np.ndarray:
    """(H, W) bool at the depth's resolution, the pixels farther than _UNTRACKED_RADIUS of the long side from every
    sparse point (tracks and grid samples, which ``depth.initial`` gives at the working resolution); none where the
    method has no sparse points ("planesweep")."""
    height, width = depth.inverse_depth.shape
    if depth.initial is None:
        return np.zeros((height, width), bool)
    working_height, working_width = depth.initial.inverse_depth.shape
    return untracked_mask(depth.initial.points.xy * (width / working_width, height / working_height), (height, width))


def untracked_mask(points_xy: np.ndarray, shape: tuple[int, int], radius: float = _UNTRACKED_RADIUS) -> np.ndarray:
    """(H, W) bool of an image of ``shape``, the pixels farther than ``radius`` of its long side from every one of
    the (P, 2) points (pixels of that image); all of them where no point lies inside."""
    return point_distance_px(points_xy, shape) > radius * max(shape)


def point_distance_px(points_xy: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float32, each pixel of an image of ``shape`` its distance to the nearest of the (P, 2) points (pixels
    of that image; OpenCV's 3x3 distance transform), px; inf everywhere where no point lies inside."""
    height, width = shape
    untracked = np.ones((height, width), np.uint8)
    columns, rows = np.round(points_xy).astype(int).T
    inside = (columns >= 0) & (columns < width) & (rows >= 0) & (rows < height)
    untracked[rows[inside], columns[inside]] = 0
    if untracked.all():
        return np.full((height, width), np.inf, np.float32)
    return cv2.distanceTransform(untracked, cv2.DIST_L2, 3)


def disagreeing_share(depth: DepthResult) -> float:
    """The share of the pixels where the refined inverse depth is more than _DISAGREEMENT of its 1st-99th
    percentile range from the propagated one (resized to it from the working resolution); 0 where the depth is the
    propagated one or there is none."""
    if depth.initial is None or depth.method == "propagation":
        return 0.0
    height, width = depth.inverse_depth.shape
    propagated = depth.initial.inverse_depth
    if propagated.shape != (height, width):
        propagated = cv2.resize(propagated, (width, height), interpolation=cv2.INTER_LINEAR)
    low, high = np.percentile(depth.inverse_depth, [1, 99])
    return float(np.mean(np.abs(depth.inverse_depth - propagated) > _DISAGREEMENT * (high - low)))


def _many_untracked(depth: DepthResult) -> np.ndarray | None:
    """(H, W) bool :func:`untracked_pixels` where they are more than _MAX_UNTRACKED_SHARE of the image, else None."""
    untracked = untracked_pixels(depth)
    return untracked if untracked.mean() > _MAX_UNTRACKED_SHARE else None


def _doubts(depth: DepthResult, untracked: np.ndarray | None) -> list[str]:
    """Why a depth the tracks show may still be wrong: its confidence is low almost everywhere; much of the image
    lies far from every tracked point, so the tracks do not measure its depth there (the network's confidence
    cannot tell: on a weakly textured surface the frames agree for any depth); or the refined depth parts from the
    propagated one over much of the image, so one of the two is wrong there (docs/photometric_families.md).
    ``untracked``: :func:`_many_untracked`."""
    doubts = []
    if depth.confidence is not None:
        confident_share = float(np.mean(depth.confidence >= _CONFIDENT_LEVEL))
        if confident_share < _MIN_CONFIDENT_SHARE:
            doubts.append(
                f"the depth is unreliable almost everywhere: only {100 * confident_share:.0f} % of the pixels "
                f"have a confidence of {_CONFIDENT_LEVEL} or more; the frames disagree after alignment (moving "
                "objects, too little motion, blur or a wrong focal length?)"
            )
    if untracked is not None:
        radius_px = _UNTRACKED_RADIUS * max(depth.inverse_depth.shape)
        doubts.append(
            f"the tracks do not measure the depth of {100 * untracked.mean():.0f} % of the image: no tracked point lies "
            f"within {radius_px:.0f} px there (a weakly textured surface?), so its depth is filled in from the "
            "points around it or read from the frames alone"
        )
    apart = disagreeing_share(depth)
    if apart > _MAX_DISAGREEING_SHARE:
        doubts.append(
            f"the depth is uncertain over {100 * apart:.0f} % of the image: the frames and the tracks put it more "
            f"than {100 * _DISAGREEMENT:.0f} % of the depth range apart there (a weakly textured surface the tracks "
            "miss?)"
        )
    return doubts


def _judged(depth: DepthResult) -> DepthResult:
    """The depth with its warnings and ``reliable`` flag: unreliable where the tracks barely show it (too little
    parallax, or little motion beyond a homography per frame against their noise; its confidence is then capped at
    _UNRELIABLE_CONFIDENCE), else where one of :func:`_doubts` holds; where the tracks miss much of the image, the
    confidence of the pixels they miss is capped alike."""
    unseen, confidence = [], depth.confidence
    parallax_px = depth.motion.depth_parallax_px()
    if parallax_px < MIN_DEPTH_PARALLAX_PX:
        unseen.append(
            f"too little parallax for depth: the nearest and farthest points move only {parallax_px:.2f} px "
            f"against each other (need {MIN_DEPTH_PARALLAX_PX}), so the depth map cannot tell them apart"
        )
    signal_to_noise = depth.motion.depth_signal_to_noise()
    if signal_to_noise < MIN_DEPTH_SIGNAL_TO_NOISE:
        unseen.append(
            f"the depth is poorly determined: beyond what a homography per frame (which needs no depth) explains, "
            f"the tracks move only {signal_to_noise:.1f} times their noise (need {MIN_DEPTH_SIGNAL_TO_NOISE:g})"
        )
    warnings = [f"{why}; move the camera more (sideways) or take more frames" for why in unseen]
    if not depth.motion.sees_depth:
        warnings.append(FLAT_DEPTH_NOTE)
    if unseen:
        if confidence is not None:
            confidence = np.minimum(confidence, _UNRELIABLE_CONFIDENCE)
    else:
        untracked = _many_untracked(depth)
        warnings += _doubts(depth, untracked)
        if confidence is not None and untracked is not None:
            confidence = np.where(untracked, np.minimum(confidence, _UNRELIABLE_CONFIDENCE), confidence)
    return replace(depth, confidence=confidence, warnings=depth.warnings + tuple(warnings), reliable=not warnings)


def _plane_sweep_depth(burst: Burst, motion: MotionResult, config: PipelineConfig, timings_s: dict[str, float],
                       progress: Callable[[str], None]) -> DepthResult:
    """The Ha et al. 2016 baseline after structure from small motion: de-rotate, sweep, refine."""
    sweep_config = config.plane_sweep
    progress("de-rotating the frames")
    with _timed(timings_s, "derotate"):
        derotated = derotate(burst, motion.reconstruction)
    progress(f"sweeping {sweep_config.labels} planes at scale {sweep_config.scale:g}")
    with _timed(timings_s, "plane_sweep"):
        labels = sweep_labels(motion.reconstruction.inverse_depth, sweep_config)
        swept = sweep(derotated, burst.K, labels, sweep_config)
    progress("refining the plane-sweep depth")
    with _timed(timings_s, "sweep_refine"):
        inverse_depth, confidence = refine_sweep(burst.images[burst.reference], swept)
    return DepthResult(motion, None, inverse_depth, confidence, "planesweep", timings_s)


@dataclass(frozen=True)
class Photographs:
    """The aligned frames and what is made of them. The refocus (the denoised image focused at the centre) may
    still run on its own thread: ``refocused`` waits for it, and timings_s has its "refocus" once it is done."""

    aligned: AlignedBurst
    merged: "MergedBurst"
    refocusing: Future
    timings_s: dict[str, float]

    @property
    def refocused(self) -> np.ndarray:
        """(H, W, 3) float32 in [0, 1], once the refocus is done (what it raised, if it failed)."""
        return self.refocusing.result()


def make_photographs(burst: Burst, depth: DepthResult, config: PipelineConfig = PipelineConfig(),
                     progress: Callable[[str], None] = lambda stage: None,
                     on_aligned: Callable[[AlignedBurst], None] = lambda aligned: None,
                     overwrite_frames: bool = False) -> Photographs:
    """Align every frame to the reference with the depth, denoise, fuse (paper Sec. 2.3) and refocus at the centre;
    returns once the fusion is done, the refocus perhaps still running (Photographs.refocused waits for it).

    Args:
        burst: the frames as the depth sees them, ``depth_view(burst, depth)`` of the burst given to
            estimate_depth (without the frames left out; undistorted where radial distortion was calibrated).
            They are aligned with the intrinsics the depth was computed with (self-calibrated or not).
        on_aligned: called with the aligned frames as soon as they are made (e.g. to start writing them).
        overwrite_frames: the aligned frames are written over the burst's own (photo.align.align's
            ``overwrite_frames``): the frames are lost, and their memory serves the aligned ones.
    """
    # imported where the photographs are made (--depth-only never needs scipy.fft), with SIGINT and SIGTERM held
    # back: scipy.fft's import turns a signal that lands inside it into an ImportError (held_signals)
    effects = imported_holding_signals("burstdepth.photo.effects")
    merge = imported_holding_signals("burstdepth.photo.merge").merge
    focus_at, refocus = effects.focus_at, effects.refocus

    burst = replace(burst, K=depth.motion.K)
    timings_s: dict[str, float] = {}
    progress("aligning the frames with the depth")
    with _timed(timings_s, "align"):
        aligned = align(burst, depth.motion.reconstruction, depth_from_inverse_depth(depth.inverse_depth),
                        depth.confidence, config.align, overwrite_frames)
    on_aligned(aligned)
    progress("normalising exposures, denoising and fusing")
    height, width = depth.inverse_depth.shape
    focus, _ = focus_at(depth.inverse_depth, width // 2, height // 2)  # as `burstdepth refocus` by default

    def refocus_timed(denoised: np.ndarray) -> np.ndarray:
        with _timed(timings_s, "refocus"):
            return refocus(denoised, depth.inverse_depth, focus)

    # the refocus runs beside the exposure fusion (neither keeps both cores busy alone) and beyond it, while the
    # caller writes the photographs; "merge" is timed with the fusion, "refocus" on its own thread
    pool = ThreadPoolExecutor(max_workers=1)
    refocusing: list[Future] = []
    try:
        with _timed(timings_s, "merge"):
            merged = merge(aligned, burst.exposure_times_s,
                           on_denoised=lambda denoised: refocusing.append(pool.submit(refocus_timed, denoised)),
                           method=config.merge)
    finally:
        pool.shutdown(wait=False)  # its thread ends with the refocus
    return Photographs(aligned, merged, refocusing[0], timings_s)
