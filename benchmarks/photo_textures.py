"""Photographs as textures of generated bursts, and the benchmark families that use them (issue 35).

Real surfaces are textured by real photographs (crops of the captures in ../shared/data) and cameras are
band-limited: the families here render crops of the kitchen, Samsung bracket and flower captures onto the
generated scenes, through a small lens blur, beside scene layouts that reproduce failure modes of the depth
(a weakly textured far wall behind near objects, thin poles, clutter; burstdepth.synth.scene.random_scene).

    from benchmarks.photo_textures import PHOTO_BURSTS
    burst = PHOTO_BURSTS[0].generate()
"""

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from burstdepth.synth import SyntheticBurst, generate_burst, simulate_capture
from burstdepth.types import GAMMA

from .common import DATA, FLOWER, KITCHEN, SAMSUNG_BRACKET

LENS_BLUR_PX = 0.6  # sigma of the families' lens blur, pixels
PHOTOS_PER_BURST = 8  # crops each photo-textured burst picks its textures from
_SAMSUNG_MEAN = (0.28, 0.55)  # mean gamma-encoded value of the bracket's frames used: the mid exposures
_GRADIENT_STEP = 0.015  # gamma-encoded difference between neighbours that counts as texture
_MIN_TEXTURED = 0.33  # fraction of a crop's pixels with such a gradient, at least
_MAX_CLIPPED = 0.05  # fraction of a crop's pixels at most that are clipped black or white
_CLIP_CODE = (0.02, 0.98)  # gamma-encoded values at or beyond which a pixel counts as clipped
_ATTEMPTS_PER_CROP = 200  # random crops tried for each one kept


def _read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1], gamma-encoded as stored."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise OSError(f"cannot read the image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / np.float32(255.0)


def _video_frames(path: Path) -> list[np.ndarray]:
    """Every frame of a video, (H, W, 3) float32 RGB in [0, 1]."""
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / np.float32(255.0))
    capture.release()
    if not frames:
        raise OSError(f"cannot read frames from the video {path} (is OpenCV built with its codec?)")
    return frames


def photo_sources() -> dict[str, list[np.ndarray]]:
    """The real captures the crops come from, by capture: (H, W, 3) float32 RGB in [0, 1], gamma-encoded.

    "kitchen": the 7-Scenes colour frames; "samsung": the bracket's mid exposures (mean in _SAMSUNG_MEAN,
    neither nearly black nor washed out); "flower": the frames of Flower.avi.

    Raises:
        FileNotFoundError: the data folder or one of the captures is missing.
    """
    if not DATA.is_dir():
        raise FileNotFoundError(f"the real captures are not at {DATA}: photo textures need ../shared/data "
                                f"beside the repository (see its README.md)")
    for needed in (KITCHEN, SAMSUNG_BRACKET, FLOWER):
        if not needed.exists():
            raise FileNotFoundError(f"photo textures need {needed}, which is missing")
    kitchen = [_read_rgb(path) for path in sorted(KITCHEN.glob("frame-*.color.jpg"))]
    bracket = [_read_rgb(path) for path in sorted(SAMSUNG_BRACKET.glob("*.JPG"))]
    samsung = [image for image in bracket if _SAMSUNG_MEAN[0] <= image.mean() <= _SAMSUNG_MEAN[1]]
    sources = {"kitchen": kitchen, "samsung": samsung, "flower": _video_frames(FLOWER)}
    for name, images in sources.items():
        if not images:
            raise FileNotFoundError(f"no usable {name} images under {DATA}")
    return sources


def _is_textured(crop: np.ndarray) -> bool:
    """Whether a (N, N, 3) gamma-encoded crop has texture over most of it and little clipping."""
    grey = crop.mean(axis=2)
    step = np.maximum(np.abs(np.diff(grey, axis=0))[:, :-1], np.abs(np.diff(grey, axis=1))[:-1])
    clipped = np.mean((crop.min(axis=2) >= _CLIP_CODE[1]) | (crop.max(axis=2) <= _CLIP_CODE[0]))
    return bool(np.mean(step >= _GRADIENT_STEP) >= _MIN_TEXTURED and clipped <= _MAX_CLIPPED)


def _textured_crop(rng: np.random.Generator, images: list[np.ndarray], size: int) -> np.ndarray | None:
    """A random textured (size, size, 3) crop of one of the images, or None where many tries found none."""
    for _ in range(_ATTEMPTS_PER_CROP):
        image = images[int(rng.integers(len(images)))]
        height, width = image.shape[:2]
        side = min(size, height, width)
        top, left = int(rng.integers(height - side + 1)), int(rng.integers(width - side + 1))
        crop = image[top : top + side, left : left + side]
        if _is_textured(crop):
            if side < size:
                crop = np.clip(cv2.resize(crop, (size, size), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)
            return np.ascontiguousarray(crop, dtype=np.float32)
    return None


def real_photo_crops(n: int, size: int = 512, seed: int = 0) -> list[np.ndarray]:
    """Random textured square crops of the real captures beside the repository.

    Each crop draws a capture (kitchen, Samsung bracket or flower, equally
    often), then one of its images and a position until the crop has texture
    over much of it and little clipping; a capture that yields none in many
    tries is left out of the draw. A crop is ``size`` pixels square, or the
    image's shorter side where that is smaller, then resized to ``size``.

    Args:
        n: number of crops.
        size: side of the crops, pixels.
        seed: random seed; the same arguments give the same crops.

    Returns:
        n (size, size, 3) float32 RGB images in [0, 1], gamma-encoded as stored (for
        burstdepth.synth.generate_burst's photo_textures).

    Raises:
        ValueError: a negative n or a size below 2.
        FileNotFoundError: the captures are missing (see :func:`photo_sources`).
        RuntimeError: no capture yields a textured crop of this size.
    """
    if n < 0 or size < 2:
        raise ValueError(f"need n >= 0 crops of size >= 2, got n={n}, size={size}")
    sources = photo_sources()
    rng = np.random.default_rng(seed)
    crops = []
    while len(crops) < n:
        if not sources:
            raise RuntimeError(f"no capture under {DATA} yields a textured crop of {size} pixels")
        names = sorted(sources)
        name = names[int(rng.integers(len(names)))]
        crop = _textured_crop(rng, sources[name], size)
        if crop is None:
            sources = {other: images for other, images in sources.items() if other != name}
        else:
            crops.append(crop)
    return crops


@dataclass(frozen=True)
class PhotoBurst:
    """One generated burst of issue 35's families: 28 frames of 640x480 unless said otherwise, through a lens blur,
    textured by photographs (``photo``) or procedurally."""

    seed: int
    sigma: float  # signal-dependent noise level
    bracketed: bool
    scene_kind: str  # burstdepth.synth.scene.SCENE_KINDS
    photo: bool  # textured by real_photo_crops(PHOTOS_PER_BURST, seed=seed), else procedurally
    lens_blur_px: float = LENS_BLUR_PX  # Gaussian sigma, pixels

    @property
    def kind(self) -> str:
        """E.g. "photo objects, bracketed σ=0.02" or "thin, constant σ=0.02"."""
        layout = f"photo {self.scene_kind}" if self.photo else self.scene_kind
        return f"{layout}, {'bracketed' if self.bracketed else 'constant'} σ={self.sigma}"

    @property
    def name(self) -> str:
        return f"{self.kind} seed {self.seed}"

    def generate(self, n_frames: int = 28, width: int = 640, height: int = 480) -> SyntheticBurst:
        photos = real_photo_crops(PHOTOS_PER_BURST, seed=self.seed) if self.photo else None
        return generate_burst(seed=self.seed, n_frames=n_frames, width=width, height=height, sigma=self.sigma,
                              bracketed=self.bracketed, scene_kind=self.scene_kind, photo_textures=photos,
                              lens_blur_px=self.lens_blur_px)


def _family(seeds: tuple[int, ...], sigma: float, bracketed: bool, scene_kind: str,
            photo: bool) -> tuple[PhotoBurst, ...]:
    return tuple(PhotoBurst(seed, sigma, bracketed, scene_kind, photo) for seed in seeds)


# three of each family; seeds apart from the other benchmarks' (0-10)
PHOTO_BURSTS = (
    *_family((100, 101, 102), 0.02, True, "objects", photo=True),
    *_family((103, 104, 105), 0.05, False, "objects", photo=True),
    *_family((106, 107, 108), 0.02, True, "far_wall", photo=True),  # the far wall keeps its weak line texture
    *_family((109, 110, 111), 0.02, False, "thin", photo=False),
    *_family((112, 113, 114), 0.05, True, "clutter", photo=False),
)


MOVING_RADIUS = 0.1  # the moving object's radius, share of the image height
MOVING_STEP_PX = 3.0  # how far it moves between frames, pixels


@dataclass(frozen=True)
class MovingObject:
    """A burst with an object moving across it (issue 33's ghost test) and where that object is.

    Attributes:
        burst: the burst, re-noised after the object was drawn into every frame (its depth, poses and
            reference_radiance are the static scene's; clean and reference_at_exposure show the object).
        region: (H, W) bool, the pixels the object covers in any frame (where a merge could leave a ghost).
    """

    burst: SyntheticBurst
    region: np.ndarray


def with_moving_object(burst: SyntheticBurst, seed: int) -> MovingObject:
    """The burst with a photo-textured disc moving in a straight line in front of the scene.

    The disc (radius MOVING_RADIUS of the image height, anti-aliased edge, the same lens blur) crosses the
    image centre at the reference frame and moves MOVING_STEP_PX pixels per frame in a random direction.
    It is drawn into every frame's noise-free linear image at that frame's exposure, then the frames get
    the generator's noise again. The noise-free reference at every exposure shows the disc where the
    reference frame has it: a merge that keeps it there leaves no ghost.
    """
    rng = np.random.default_rng(seed)
    n_frames, height, width = burst.frames.shape[:3]
    radius = MOVING_RADIUS * height
    side = int(np.ceil(2 * radius)) + 8
    texture = real_photo_crops(1, size=side, seed=seed)[0] ** GAMMA
    radiance = texture * np.float32(np.median(burst.reference_radiance) / max(np.median(texture), 1e-6))
    angle = rng.uniform(0.0, 2.0 * np.pi)
    step = MOVING_STEP_PX * np.array([np.cos(angle), np.sin(angle)])
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)

    def drawn(i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame i's disc: its (H, W) coverage and (H, W, 3) radiance."""
        cx, cy = np.array([(width - 1) / 2.0, (height - 1) / 2.0]) + i * step
        coverage = np.clip(radius + 0.5 - np.hypot(xs - cx, ys - cy), 0.0, 1.0)
        shift = np.float32([[1, 0, cx - side / 2.0], [0, 1, cy - side / 2.0]])
        placed = cv2.warpAffine(radiance, shift, (width, height), flags=cv2.INTER_CUBIC,
                                borderMode=cv2.BORDER_REFLECT)
        if burst.lens_blur_px > 0:
            coverage = cv2.GaussianBlur(coverage, (0, 0), burst.lens_blur_px)
            placed = cv2.GaussianBlur(placed, (0, 0), burst.lens_blur_px)
        return np.clip(coverage, 0.0, 1.0), np.maximum(placed, 0.0)  # the blur's rounding: no share below 0

    gains = burst.base_gain * burst.exposure_gain
    reference_coverage, reference_object = drawn(0)
    clean = np.empty_like(burst.clean)
    at_exposure = np.empty_like(burst.reference_at_exposure)
    region = np.zeros((height, width), bool)
    for i in range(n_frames):
        coverage, placed = drawn(i)
        region |= coverage > 0
        for target, source, cover, light in ((clean, burst.clean, coverage, placed),
                                             (at_exposure, burst.reference_at_exposure, reference_coverage,
                                              reference_object)):
            linear = source[i] ** GAMMA
            over = np.clip(light * np.float32(gains[i]), 0.0, 1.0)
            target[i] = (linear * (1 - cover[..., None]) + over * cover[..., None]) ** (1.0 / GAMMA)
    frames = simulate_capture(clean, np.zeros(n_frames), burst.sigma, seed=seed)
    return MovingObject(replace(burst, frames=frames, clean=clean, reference_at_exposure=at_exposure), region)
