"""Synthetic hand-held bursts with exact ground truth.

A random scene (:mod:`.scene`) is ray-cast from a smooth small-motion camera
path, anti-aliased by supersampling, optionally blurred as by a lens, exposed
(optionally bracketed), given signal-dependent noise, gamma-encoded and
quantised to 8 bits.

Conventions: pixel (x, y), x right, y down, integer coordinates are pixel
centres; camera x right, y down, z forward; frame 0 is the reference and world is
the reference camera frame; poses are cam_from_world, ``X_i = R_i X + t_i``,
camera centres ``C_i = -R_i^T t_i``. Metres, radians, pixels.
"""

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..geometry.camera import intrinsics_matrix, pixel_rays, project
from ..geometry.rotation import rotation_angle, so3_exp
from ..types import GAMMA, Burst, Reconstruction
from .scene import Scene, random_scene

EV_CYCLE = (0.0, -1.0, 1.0, -0.5, 0.5, -1.5, 1.5)  # EV offsets of bracketed frames, repeated
FOCAL_PER_WIDTH = 0.82  # focal length / image width (525 px at 640 px wide)
MEDIAN_RANGE = (0.18, 0.25)  # median linear value of the reference at EV 0
_HIGHLIGHT_QUANTILE = 0.995  # the brightest 0.5 % of the reference ...
_HIGHLIGHT_EV = 1.5  # ... clips at this EV where the median range allows it
MIN_FRAMES = 2
_BASELINE_XY_M = (0.006, 0.012)  # range of the largest sideways excursion of the camera centre
_BASELINE_Z_M = (0.001, 0.004)  # range of the largest forward/backward excursion
_ROTATION_RAD = (np.radians(0.25), np.radians(0.5))  # range of the largest rotation
_PATH_TERMS = 3  # sinusoids summed per coordinate of the camera path
_U16 = 65535  # scale of the 16-bit images in ground_truth.npz
_LENS_BLUR_RADIUS = 4.0  # lens blur kernel radius, in sigmas (the render gets a border this wide)


@dataclass(frozen=True, eq=False, repr=False)
class SyntheticBurst:
    """A rendered burst and its exact ground truth.

    Attributes:
        frames: (F, H, W, 3) uint8 RGB, noisy, gamma-encoded: the tool's input.
        K: (3, 3) float64 calibration matrix, pixels.
        cam_from_world_R: (F, 3, 3) float64 rotations; frame 0 is the identity.
        cam_from_world_t: (F, 3) float64 translations, metres; frame 0 is zero.
        depth: (H, W) float32 z-depth of the reference view at the pixel centres, metres
            (one ray exactly through each centre, never averaged across an edge).
        ev: (F,) float64 exposure offsets, stops; frame i's exposure gain is 2**ev[i].
        clean: (F, H, W, 3) float32 noise-free gamma-encoded frames in [0, 1], before quantisation.
        reference_at_exposure: (F, H, W, 3) float32 noise-free gamma-encoded render of the
            reference view at frame i's exposure, in [0, 1].
        reference_radiance: (H, W, 3) float32 linear radiance of the reference view
            (albedo times shading, after the lens blur, before exposure and clipping).
        base_gain: linear gain at EV 0: frame i's linear image is
            clip(radiance * base_gain * 2**ev[i], 0, 1). It puts the reference's median
            in MEDIAN_RANGE, as close as that allows to clipping its brightest 0.5 % at +1.5 EV.
        sigma: noise level: noisy = clip(I + sigma * sqrt(I) * N(0, 1), 0, 1) on linear I.
        seed: the seed the burst was generated from.
        bracketed: whether the exposures cycle through EV_CYCLE (else all 0).
        supersample: sub-pixel rays per pixel along each axis.
        scene: the scene, to cast further rays (see :func:`project_reference_points`).
        scene_kind: the layout of the scene (one of scene.SCENE_KINDS).
        photo_textured: whether the textures are photographs.
        lens_blur_px: sigma of the Gaussian lens blur of the linear radiance, pixels (0: none).
    """

    frames: np.ndarray
    K: np.ndarray
    cam_from_world_R: np.ndarray
    cam_from_world_t: np.ndarray
    depth: np.ndarray
    ev: np.ndarray
    clean: np.ndarray
    reference_at_exposure: np.ndarray
    reference_radiance: np.ndarray
    base_gain: float
    sigma: float
    seed: int
    bracketed: bool
    supersample: int
    scene: Scene
    scene_kind: str = "objects"
    photo_textured: bool = False
    lens_blur_px: float = 0.0

    def __repr__(self) -> str:
        width, height = self.size
        return (
            f"SyntheticBurst(seed={self.seed}, {self.n_frames} frames {width}x{height}, "
            f"sigma={self.sigma}, bracketed={self.bracketed}, scene_kind={self.scene_kind!r}, "
            f"photo_textured={self.photo_textured}, lens_blur_px={self.lens_blur_px})"
        )

    @property
    def n_frames(self) -> int:
        return self.frames.shape[0]

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.frames.shape[2], self.frames.shape[1]

    @property
    def exposure_gain(self) -> np.ndarray:
        """(F,) float64 exposure of each frame relative to the reference, 2**ev."""
        return 2.0**self.ev

    @property
    def camera_centres(self) -> np.ndarray:
        """(F, 3) float64 camera centres in the world (reference camera) frame, metres."""
        return -np.einsum("fji,fj->fi", self.cam_from_world_R, self.cam_from_world_t)

    def true_reconstruction(self, reprojection_rms_px: float = 0.0) -> Reconstruction:
        """The true poses as a :class:`Reconstruction` in metres, with no sparse points.

        Args:
            reprojection_rms_px: what it reports as its reprojection RMS (stages that scale their
                outlier tests by it read this).
        """
        n = self.n_frames
        return Reconstruction(self.cam_from_world_R, self.cam_from_world_t, np.zeros(0, np.int64), np.zeros((0, 2)),
                              np.zeros(0), np.zeros((n, 0), bool), reprojection_rms_px, 0)

    def to_burst(self) -> Burst:
        """The input as the pipeline sees it: frames as float32 in [0, 1], files 000.png ..."""
        images = self.frames.astype(np.float32) * np.float32(1.0 / 255.0)
        return Burst(images=images, K=self.K.copy(), files=_frame_names(self.n_frames))

    def save(self, out_dir: str | Path) -> None:
        """Write the burst and its ground truth.

        Writes ``frames/000.png ...`` (8-bit RGB), ``intrinsics.json``
        (fx, fy, cx, cy, width, height), ``ground_truth.npz`` (depth, K,
        cam_from_world_R, cam_from_world_t, ev, and clean and reference_at_exposure
        as uint16 scaled by 65535) and a readable ``ground_truth.json``.

        Args:
            out_dir: folder, created if missing.
        """
        out = Path(out_dir)
        (out / "frames").mkdir(parents=True, exist_ok=True)
        for name, frame in zip(_frame_names(self.n_frames), self.frames):
            if not cv2.imwrite(os.fspath(out / "frames" / name), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
                raise OSError(f"cannot write {out / 'frames' / name}")
        width, height = self.size
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        intrinsics = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "width": width, "height": height}
        (out / "intrinsics.json").write_text(json.dumps(intrinsics, indent=2))
        np.savez_compressed(
            out / "ground_truth.npz",
            depth=self.depth,
            K=self.K,
            cam_from_world_R=self.cam_from_world_R,
            cam_from_world_t=self.cam_from_world_t,
            ev=self.ev,
            clean=_to_u16(self.clean),
            reference_at_exposure=_to_u16(self.reference_at_exposure),
        )
        centres = self.camera_centres
        summary = {
            "seed": self.seed,
            "sigma": self.sigma,
            "bracketed": self.bracketed,
            "supersample": self.supersample,
            "scene_kind": self.scene_kind,
            "photo_textured": self.photo_textured,
            "lens_blur_px": self.lens_blur_px,
            "base_gain": self.base_gain,
            "width": width,
            "height": height,
            "K": self.K.tolist(),
            "depth_range_m": [float(self.depth.min()), float(self.depth.max())],
            "max_baseline_m": float(np.linalg.norm(centres, axis=1).max()),
            "max_rotation_deg": float(np.degrees(rotation_angle(self.cam_from_world_R)).max()),
            "npz_images_scale": _U16,
            "frames": [
                {
                    "file": name,
                    "ev": float(ev),
                    "cam_from_world_R": R.tolist(),
                    "cam_from_world_t": t.tolist(),
                    "camera_centre_m": c.tolist(),
                }
                for name, ev, R, t, c in zip(
                    _frame_names(self.n_frames), self.ev, self.cam_from_world_R, self.cam_from_world_t, centres
                )
            ],
        }
        (out / "ground_truth.json").write_text(json.dumps(summary, indent=2))


def _frame_names(n_frames: int) -> tuple[str, ...]:
    return tuple(f"{i:03d}.png" for i in range(n_frames))


def _to_u16(images: np.ndarray) -> np.ndarray:
    return np.round(images * _U16).astype(np.uint16)


def synthetic_intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) float64 K: f = FOCAL_PER_WIDTH * width, principal point at the image centre, pixels."""
    focal = FOCAL_PER_WIDTH * width
    return intrinsics_matrix(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0)


def exposure_offsets(n_frames: int, bracketed: bool) -> np.ndarray:
    """(F,) float64 EV offsets: EV_CYCLE repeated, or all zero."""
    if not bracketed:
        return np.zeros(n_frames)
    return np.resize(np.array(EV_CYCLE), n_frames)


def _smooth_path(rng: np.random.Generator, n_frames: int, dims: int) -> np.ndarray:
    """(F, dims) sums of low-frequency sinusoids over the burst, zero at frame 0, max norm 1."""
    s = np.linspace(0.0, 1.0, n_frames)[:, None, None]  # burst time, (F, 1, 1)
    cycles = rng.uniform(0.3, 1.5, (_PATH_TERMS, dims))  # per burst
    phase = rng.uniform(0.0, 2.0 * np.pi, (_PATH_TERMS, dims))
    amplitude = rng.uniform(0.5, 1.0, (_PATH_TERMS, dims)) / np.arange(1, _PATH_TERMS + 1)[:, None]
    path = (amplitude * (np.sin(2.0 * np.pi * cycles * s + phase) - np.sin(phase))).sum(axis=1)
    return path / np.linalg.norm(path, axis=1).max()


def hand_shake(rng: np.random.Generator, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """A smooth random hand-held camera path.

    The camera centre strays 6-12 mm sideways and 1-4 mm along the optical axis at
    most, the rotation reaches 0.25-0.5 degrees at most; frame 0 is the identity.

    Args:
        rng: random generator.
        n_frames: F >= 2.

    Returns:
        cam_from_world_R: (F, 3, 3) float64.
        cam_from_world_t: (F, 3) float64, metres.
    """
    sideways = _smooth_path(rng, n_frames, 2) * rng.uniform(*_BASELINE_XY_M)
    forward = _smooth_path(rng, n_frames, 1) * rng.uniform(*_BASELINE_Z_M)
    centres = np.concatenate([sideways, forward], axis=1)
    R = so3_exp(_smooth_path(rng, n_frames, 3) * rng.uniform(*_ROTATION_RAD))
    R[0] = np.eye(3)
    t = -np.einsum("fij,fj->fi", R, centres)
    t[0] = 0.0
    return R, t


def _sub_pixel_rays(K: np.ndarray, width: int, height: int, supersample: int) -> np.ndarray:
    """(H*s * W*s, 3) float64 camera rays (z = 1) through an s x s grid of points in every pixel.

    Row-major over the (H*s, W*s) grid; pixel (x, y) covers [x - 0.5, x + 0.5] x [y - 0.5, y + 0.5].
    """
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    xs = (np.arange(width)[:, None] + offsets).ravel()
    ys = (np.arange(height)[:, None] + offsets).ravel()
    grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    return pixel_rays(K, grid)


def _render(
    scene: Scene, rays_cam: np.ndarray, R: np.ndarray, t: np.ndarray, shape: tuple[int, int, int]
) -> np.ndarray:
    """Box-filtered linear radiance (H, W, 3) float32 of one camera; shape = (H, W, s)."""
    height, width, s = shape
    centre = -R.T @ t
    radiance = scene.radiance(centre, rays_cam @ R)  # rows of R^T d
    sub_images = radiance.reshape(height, s, width, s, 3)
    total = sum(sub_images[:, a, :, b] for a in range(s) for b in range(s))
    return total * np.float32(1.0 / (s * s))


def _lens_blur(radiance: np.ndarray, sigma_px: float, border: int) -> np.ndarray:
    """(H, W, 3) float32: a (H + 2b, W + 2b, 3) render Gaussian-blurred by sigma_px pixels, its border b cut off."""
    if sigma_px == 0.0:
        return radiance
    size = 2 * border + 1
    blurred = cv2.GaussianBlur(radiance, (size, size), sigma_px, borderType=cv2.BORDER_REFLECT)
    return blurred[border:-border, border:-border]


def _encode(linear: np.ndarray) -> np.ndarray:
    """Gamma encoding of linear values in [0, 1], float32."""
    return np.power(linear, np.float32(1.0 / GAMMA), dtype=np.float32)


def _quantise(encoded: np.ndarray) -> np.ndarray:
    return np.round(encoded * 255).astype(np.uint8)


def generate_burst(
    seed: int = 0,
    n_frames: int = 28,
    width: int = 640,
    height: int = 480,
    sigma: float = 0.02,
    bracketed: bool = True,
    supersample: int = 2,
    baseline_scale: float = 1.0,
    scene_kind: str = "objects",
    photo_textures: Sequence[np.ndarray] | None = None,
    lens_blur_px: float = 0.0,
) -> SyntheticBurst:
    """Render a random hand-held burst with exact ground truth.

    The scene's geometry and the camera path depend on the seed, the scene kind
    and the image aspect only (not on sigma, bracketing, supersampling, photo
    textures or lens blur); the noise depends on the seed too.

    Args:
        seed: random seed; the same arguments give the same burst.
        n_frames: F, at least 2; frame 0 is the reference.
        width: W, pixels.
        height: H, pixels.
        sigma: signal-dependent noise level on linear values in [0, 1] (0: noise-free).
        bracketed: cycle the exposure through EV_CYCLE; else constant exposure.
        supersample: s, rays per pixel along each axis (s * s per pixel, box-averaged).
        baseline_scale: the camera centres' hand-shake path scaled by this (below 1: less parallax; 0: the
            rotation alone); the rotation is kept.
        scene_kind: the layout, one of scene.SCENE_KINDS: "objects" (the default), "far_wall" (near
            objects before a large weakly textured wall), "thin" (thin poles) or "clutter" (many small
            objects); see :func:`~burstdepth.synth.scene.random_scene`.
        photo_textures: (S, S, 3) float32 RGB photographs in [0, 1], gamma-encoded (S may differ between
            them), or None (procedural textures). When given, every surface but a far wall is textured by
            one of them, linearised, its texel about one pixel at the surface's nearest depth.
        lens_blur_px: sigma of a Gaussian blur of every frame's linear radiance, pixels, as a real lens's
            band limit (0: none). The noise-free images (clean, reference_at_exposure,
            reference_radiance) are blurred alike; depth remains the ray cast through pixel centres.

    Returns:
        The burst and its ground truth.

    Raises:
        ValueError: fewer than 2 frames, a non-positive size or supersampling, negative sigma, baseline_scale
            or lens_blur_px, an unknown scene kind, or photo textures that are not square RGB float32
            images in [0, 1].

    >>> burst = generate_burst(seed=1, n_frames=3, width=64, height=48, sigma=0.0)
    >>> burst.frames.shape, burst.frames.dtype.name
    ((3, 48, 64, 3), 'uint8')
    >>> bool(1.0 <= burst.depth.min() and burst.depth.max() <= 4.0)
    True
    """
    if n_frames < MIN_FRAMES:
        raise ValueError(f"a burst needs at least {MIN_FRAMES} frames, got {n_frames}")
    if width < 1 or height < 1 or supersample < 1:
        raise ValueError(f"image size and supersampling must be positive, got {width}x{height}, {supersample}")
    if sigma < 0:
        raise ValueError(f"the noise level sigma must be >= 0, got {sigma}")
    if baseline_scale < 0:
        raise ValueError(f"baseline_scale must be >= 0, got {baseline_scale}")
    if not (np.isfinite(lens_blur_px) and lens_blur_px >= 0):
        raise ValueError(f"the lens blur lens_blur_px must be a finite sigma >= 0 in pixels, got {lens_blur_px}")
    scene_seed, camera_seed, noise_seed = np.random.SeedSequence(seed).spawn(3)
    K = synthetic_intrinsics(width, height)
    half_fov = ((width - 1) / 2.0 / K[0, 0], (height - 1) / 2.0 / K[1, 1])
    texture_size = int(np.clip(2 ** np.ceil(np.log2(1.5 * width)), 256, 1024))
    scene = random_scene(np.random.default_rng(scene_seed), half_fov, 1.0 / K[0, 0], texture_size, scene_kind,
                         photo_textures)
    R, t = hand_shake(np.random.default_rng(camera_seed), n_frames)
    t = baseline_scale * t
    ev = exposure_offsets(n_frames, bracketed)

    border = int(np.ceil(_LENS_BLUR_RADIUS * lens_blur_px))  # pixels rendered beyond each edge for the blur
    render_K = K.copy()
    render_K[:2, 2] += border
    rays = _sub_pixel_rays(render_K, width + 2 * border, height + 2 * border, supersample)
    shape = (height + 2 * border, width + 2 * border, supersample)

    def radiance_of(R_i: np.ndarray, t_i: np.ndarray) -> np.ndarray:
        return _lens_blur(_render(scene, rays, R_i, t_i, shape), float(lens_blur_px), border)

    reference = radiance_of(R[0], t[0])
    depth, _ = scene.intersect(np.zeros(3), _sub_pixel_rays(K, width, height, 1))
    median, highlight = np.quantile(reference, [0.5, _HIGHLIGHT_QUANTILE])
    base_gain = float(np.clip(2.0**-_HIGHLIGHT_EV / highlight, MEDIAN_RANGE[0] / median, MEDIAN_RANGE[1] / median))
    gains = (base_gain * 2.0**ev).astype(np.float32)

    noise_rng = np.random.default_rng(noise_seed)
    frames = np.empty((n_frames, height, width, 3), np.uint8)
    clean = np.empty((n_frames, height, width, 3), np.float32)
    reference_at_exposure = np.empty((n_frames, height, width, 3), np.float32)
    for i, (R_i, t_i, gain) in enumerate(zip(R, t, gains)):
        radiance = reference if i == 0 else radiance_of(R_i, t_i)
        linear = np.clip(radiance * gain, 0.0, 1.0)
        noise = noise_rng.standard_normal(linear.shape, dtype=np.float32)
        noisy = np.clip(linear + np.float32(sigma) * np.sqrt(linear) * noise, 0.0, 1.0)
        frames[i] = _quantise(_encode(noisy))
        clean[i] = _encode(linear)
        reference_at_exposure[i] = _encode(np.clip(reference * gain, 0.0, 1.0))
    return SyntheticBurst(
        frames=frames,
        K=K,
        cam_from_world_R=R,
        cam_from_world_t=t,
        depth=depth.reshape(height, width).astype(np.float32),
        ev=ev,
        clean=clean,
        reference_at_exposure=reference_at_exposure,
        reference_radiance=reference,
        base_gain=base_gain,
        sigma=float(sigma),
        seed=seed,
        bracketed=bracketed,
        supersample=supersample,
        scene=scene,
        scene_kind=scene_kind,
        photo_textured=photo_textures is not None,
        lens_blur_px=float(lens_blur_px),
    )


def project_reference_points(burst: SyntheticBurst, xy_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact correspondences of reference pixels in every frame.

    The depth is found by casting the ray through each position (exact at any
    sub-pixel position, also next to depth edges), not by interpolating
    ``burst.depth``. Occlusion in the other frames is not checked: see
    :func:`reference_point_visibility`.

    Args:
        burst: the synthetic burst.
        xy_ref: (P, 2) float pixel positions in the reference frame.

    Returns:
        points_world: (P, 3) float64 surface points, world (= reference camera) frame, metres.
        xy: (F, P, 2) float64 their pixel positions in every frame (row 0 equals xy_ref).
    """
    rays = pixel_rays(burst.K, np.asarray(xy_ref, dtype=np.float64).reshape(-1, 2))
    t, _ = burst.scene.intersect(np.zeros(3), rays)
    points_world = rays * t[:, None]
    points_cam = np.einsum("fij,pj->fpi", burst.cam_from_world_R, points_world) + burst.cam_from_world_t[:, None]
    return points_world, project(burst.K, points_cam)


def reference_point_visibility(burst: SyntheticBurst, points_world: np.ndarray) -> np.ndarray:
    """Which frames see given surface points: unoccluded and inside the image.

    Args:
        burst: the synthetic burst.
        points_world: (P, 3) float64 points on the scene's surfaces, world frame, metres
            (as returned by :func:`project_reference_points`).

    Returns:
        (F, P) bool.
    """
    points_world = np.asarray(points_world, dtype=np.float64)
    width, height = burst.size
    visible = np.zeros((burst.n_frames, len(points_world)), bool)
    for i, (R, t, centre) in enumerate(zip(burst.cam_from_world_R, burst.cam_from_world_t, burst.camera_centres)):
        hit_t, _ = burst.scene.intersect(centre, points_world - centre)  # the point itself is at t = 1
        xy = project(burst.K, points_world @ R.T + t)
        inside = (xy[:, 0] >= -0.5) & (xy[:, 0] <= width - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] <= height - 0.5)
        visible[i] = (hit_t > 1.0 - 1e-6) & inside
    return visible


def simulate_capture(images: np.ndarray, ev: np.ndarray, sigma: float, seed: int = 0) -> np.ndarray:
    """Re-expose real gamma-encoded frames as the generator exposes its renders (for the paper's protocol on real data).

    Each frame is linearised (gamma 2.2), scaled by 2**ev, clipped, given
    signal-dependent noise ``sigma * sqrt(I)`` and encoded to 8 bits, exactly
    as :func:`generate_burst` does.

    Args:
        images: (F, H, W, 3) float32 RGB in [0, 1], gamma-encoded.
        ev: (F,) EV offsets (see :func:`exposure_offsets`).
        sigma: noise level.
        seed: noise seed.

    Returns:
        (F, H, W, 3) uint8 frames.
    """
    rng = np.random.default_rng(seed)
    linear = np.power(np.clip(images, 0.0, 1.0), np.float32(GAMMA), dtype=np.float32)
    exposed = np.clip(linear * (2.0 ** np.asarray(ev, np.float32))[:, None, None, None], 0.0, 1.0)
    noise = rng.standard_normal(exposed.shape, dtype=np.float32)
    noisy = np.clip(exposed + np.float32(sigma) * np.sqrt(exposed) * noise, 0.0, 1.0)
    return _quantise(_encode(noisy))
