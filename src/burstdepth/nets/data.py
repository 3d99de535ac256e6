"""Generated training pairs for the residual-flow network, with exact dense flow.

The paper trains on Flying Chairs; here pairs are rendered from procedural
layers instead. A textured background and 1-4 textured foreground layers
(random polygon or ellipse masks) each move by their own affine motion. Each
image is rendered exactly: every layer's texture and mask are inverse-warped
(bilinear, float32) by that layer's affine map and composited back to front,
so the flow of a reference pixel is the motion of the front-most layer there.

The initial flow the network corrects is the ground truth degraded the way
sparse-to-dense propagation degrades it: patches of a neighbouring layer's
flow near discontinuities, a blur that bleeds across layer boundaries, a global
scale and bias error and low-frequency noise.

Augmentation as in the paper: a global rotation (+-17 degrees) and zoom
([1, 2]) of the whole pair, composed into the layer maps so that the flow stays
exact; colour jitter (brightness, contrast, saturation) and Gaussian noise.
Pre-training pairs share one photometric jitter; fine-tuning pairs get
independent jitter and exposure on reference and target (a gain of 2**ev in
linear space, gamma 2.2) and signal-dependent noise, as a bracketed burst has.

Conventions: pixels (x, y), x right, y down, integer coordinates are pixel
centres; flow (dx, dy) in pixels from the reference to the target (the target
shows reference pixel p at p + flow(p)); images RGB, gamma-encoded, in [0, 1].
"""

from dataclasses import dataclass

import cv2
import numpy as np

from ..synth import random_texture
from ..types import GAMMA

PRETRAIN = "pretrain"  # one photometric jitter for both images
FINETUNE = "finetune"  # independent jitter, exposure and noise per image
MODES = (PRETRAIN, FINETUNE)
_EDGE_ALPHA = 0.02  # a pixel with a layer's alpha in (this, 1 - this) is on a soft edge
_LABEL_ALPHA = 0.5  # a layer owns a pixel where its alpha exceeds this
_MASK_SHIFT = 4  # fractional bits of the vertex coordinates given to cv2 drawing
_NOISE_CELLS = (2, 6)  # range of the lattice size of the low-frequency flow noise
_GRAIN_CELL = 3  # texels, cell of the fine grain of the pool textures
_GRAIN_AMPLITUDE = (0.05, 0.3)  # range of the grain's relative amplitude


@dataclass(frozen=True)
class DataConfig:
    """How training pairs are generated. Lengths in pixels of the output crop."""

    crop: int = 96  # px, side of the square pairs
    n_textures: int = 128  # textures in a generator's pool
    texture_size: int = 256  # texels, side of each pool texture
    max_layers: int = 4  # most foreground layers per pair (at least one)
    layer_radius: tuple[float, float] = (0.12, 0.45)  # range of a layer's mask radius, fraction of crop
    texel_scale: tuple[float, float] = (0.7, 1.4)  # range of texels per pixel before the zoom
    background_motion_px: float = 4.0  # largest background translation before the zoom, px
    relative_motion_px: float = 2.0  # std of a foreground layer's own translation per axis, px
    parallax_probability: float = 0.5  # a foreground layer moves along the background's direction
    affine_sigma: float = 0.02  # std of the linear part of each motion (rotation, scale, shear)
    max_rotation_deg: float = 17.0  # global rotation augmentation, degrees
    zoom: tuple[float, float] = (1.0, 2.0)  # global scale augmentation (magnifies images and flow)
    brightness_sigma: float = 0.1  # std of the additive brightness offset, image units
    contrast_sigma: float = 0.3  # std of the log contrast factor
    saturation_sigma: float = 0.3  # std of the log saturation factor
    noise_sigma_max: float = 0.04  # additive Gaussian noise std, uniform in [0, this], image units
    reference_ev_max: float = 0.5  # fine-tuning: reference exposure offset uniform in [-this, this], stops
    ev_max: float = 2.0  # fine-tuning: target exposure offset uniform in [-this, this], stops
    shot_noise_max: float = 0.05  # fine-tuning: sigma of sigma * sqrt(I) noise on linear I, uniform in [0, this]
    init_blur_px: tuple[float, float] = (2.0, 10.0)  # range of the Gaussian std that bleeds the flow across edges
    init_scale_sigma: float = 0.08  # std of the global relative scale error of the initial flow
    init_bias_px: float = 0.3  # std of the global bias of the initial flow per axis, px
    init_noise_px: float = 0.5  # largest amplitude of the low-frequency noise, px
    wrong_patch_probability: float = 0.4  # per foreground layer: a patch of the neighbour's flow

    def __post_init__(self):
        if min(self.crop, self.texture_size) < 8 or min(self.n_textures, self.max_layers) < 1:
            raise ValueError(f"the training data needs crops and textures of at least 8 px and at least one texture "
                             f"and layer, got crop {self.crop}, texture_size {self.texture_size}, "
                             f"n_textures {self.n_textures}, max_layers {self.max_layers}")
        for name in ("layer_radius", "texel_scale", "zoom", "init_blur_px"):
            low, high = getattr(self, name)
            if not 0 < low <= high:
                raise ValueError(f"{name} must be a range (low, high) with 0 < low <= high, got {(low, high)}")
        for name in ("parallax_probability", "wrong_patch_probability"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        spreads = ("background_motion_px", "relative_motion_px", "affine_sigma", "max_rotation_deg", "brightness_sigma",
                   "contrast_sigma", "saturation_sigma", "noise_sigma_max", "reference_ev_max", "ev_max",
                   "shot_noise_max", "init_scale_sigma", "init_bias_px", "init_noise_px")
        negative = [name for name in spreads if not getattr(self, name) >= 0]
        if negative:
            raise ValueError(f"{', '.join(negative)} must be at least 0")

    @classmethod
    def small_motion(cls) -> "DataConfig":
        """Flows and initial-flow errors of hand-held bursts after sparse-to-dense propagation.

        In the generated 28-frame VGA bursts the flows after de-rotation are
        0.2-2 px and the propagated depth predicts them to within 0.01-0.3 px;
        the default data (motions up to 8 px, initial errors of 0.3-0.7 px)
        teach the network corrections far coarser than that.
        """
        return cls(background_motion_px=1.5, relative_motion_px=0.5, init_blur_px=(2.0, 8.0), init_scale_sigma=0.05,
                   init_bias_px=0.1, init_noise_px=0.2, wrong_patch_probability=0.3)


@dataclass(frozen=True)
class FlowBatch:
    """Pairs with exact flow and the degraded initial flow.

    Attributes:
        reference: (B, H, W, 3) float32 RGB in [0, 1].
        target: (B, H, W, 3) float32 RGB in [0, 1].
        flow: (B, H, W, 2) float32 exact reference-to-target flow (dx, dy), pixels.
        initial_flow: (B, H, W, 2) float32 the degraded flow the network corrects, pixels;
            the training target is ``flow - initial_flow``.
        visible: (B, H, W) bool, reference pixels seen unoccluded in the target,
            inside it and away from soft layer edges.
    """

    reference: np.ndarray
    target: np.ndarray
    flow: np.ndarray
    initial_flow: np.ndarray
    visible: np.ndarray

    @property
    def initial_epe(self) -> float:
        """Mean end-point error of the initial flow, pixels."""
        return float(np.linalg.norm(self.flow - self.initial_flow, axis=-1).mean())


def _similarity(angle: float, scale: float, centre: np.ndarray) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (radians) and scaling about ``centre`` (x, y)."""
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    linear = np.array([[c, -s], [s, c]])
    matrix = np.eye(3)
    matrix[:2, :2] = linear
    matrix[:2, 2] = centre - linear @ centre
    return matrix


def _affine_motion(rng: np.random.Generator, translation: np.ndarray, sigma: float, centre: np.ndarray) -> np.ndarray:
    """(3, 3) ``p -> p + translation + D (p - centre)``, D a random small (2, 2) matrix."""
    linear = np.eye(2) + rng.normal(0.0, sigma, (2, 2))
    matrix = np.eye(3)
    matrix[:2, :2] = linear
    matrix[:2, 2] = translation + centre - linear @ centre
    return matrix


def _warp(image: np.ndarray, dst_to_src: np.ndarray, size: int, border: int) -> np.ndarray:
    """Inverse warp by an affine map (cv2.remap with the affine's maps, bilinear, float32).

    Args:
        image: (h, w[, C]) float32.
        dst_to_src: (3, 3) map from output pixels to ``image`` pixels.
        size: side of the square output, pixels.
        border: cv2 border mode.
    """
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    return cv2.warpAffine(image, dst_to_src[:2], (size, size), flags=flags, borderMode=border, borderValue=0)


def _mask_canvas(rng: np.random.Generator, config: DataConfig, margin: int) -> np.ndarray:
    """An anti-aliased random polygon or ellipse on a (crop + 2 margin)^2 float32 canvas in [0, 1].

    Canvas pixel (x, y) is crop pixel (x - margin, y - margin); the shape's centre lies in the crop.
    """
    crop = config.crop
    side = crop + 2 * margin
    canvas = np.zeros((side, side), np.uint8)
    scale = float(1 << _MASK_SHIFT)
    centre = rng.uniform(0.0, crop - 1.0, 2) + margin
    radius = rng.uniform(*config.layer_radius) * crop
    if rng.random() < 0.5:
        n_vertices = int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0.0, 2.0 * np.pi, n_vertices))
        radii = radius * rng.uniform(0.4, 1.0, n_vertices)
        vertices = centre + np.stack([np.cos(angles), np.sin(angles)], axis=1) * radii[:, None]
        cv2.fillPoly(canvas, [np.round(vertices * scale).astype(np.int32)], 255, cv2.LINE_AA, _MASK_SHIFT)
    else:
        axes = np.round(radius * rng.uniform(0.4, 1.0, 2) * scale).astype(int)
        cv2.ellipse(canvas, tuple(int(c) for c in np.round(centre * scale)), (int(axes[0]), int(axes[1])),
                    rng.uniform(0.0, 180.0), 0.0, 360.0, 255, -1, cv2.LINE_AA, _MASK_SHIFT)
    return canvas.astype(np.float32) / 255.0


def _pool_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A texture rich in fine detail, as photographs are, (S, S, 3) float32 in [0, 1].

    A :func:`~burstdepth.synth.random_texture` rendered at twice the size and
    area-downsampled (features down to 3 texels, still free of aliasing), times
    a fine grain (value noise with 3-texel cells), stretched to a random
    contrast range.
    """
    image = cv2.resize(random_texture(rng, 2 * size, texel_size=1.0).image, (size, size), interpolation=cv2.INTER_AREA)
    cells = max(2, size // _GRAIN_CELL)
    grain = cv2.resize(rng.random((cells, cells), dtype=np.float32), (size, size), interpolation=cv2.INTER_CUBIC)
    image = image * (1.0 + rng.uniform(*_GRAIN_AMPLITUDE) * (2.0 * grain[..., None] - 1.0))
    low, high = np.percentile(image, (1.0, 99.0))
    target_low, target_high = rng.uniform(0.0, 0.3), rng.uniform(0.6, 1.0)
    stretched = target_low + (image - low) * (target_high - target_low) / max(high - low, 1e-3)
    return np.clip(stretched, 0.0, 1.0).astype(np.float32)


class PairGenerator:
    """Renders batches of pairs from a fixed pool of procedural textures.

    Args:
        config: generation settings.
        rng: random generator of the texture pool (consumed here only).

    The pool is built once; every pair then picks
    textures from it and places them with a random rotation, scale and offset.
    """

    def __init__(self, config: DataConfig, rng: np.random.Generator):
        self.config = config
        self.textures = tuple(_pool_texture(rng, config.texture_size) for _ in range(config.n_textures))
        crop = config.crop
        ys, xs = np.mgrid[0:crop, 0:crop].astype(np.float32)
        self._pixels = np.stack([xs, ys, np.ones_like(xs)], axis=-1)  # (H, W, 3) homogeneous pixel centres

    def batch(self, rng: np.random.Generator, size: int, mode: str) -> FlowBatch:
        """``size`` random pairs, a pure function of the generator's state and ``rng``.

        Geometry is drawn first for all pairs, photometry after, so the same
        ``rng`` state gives the same scenes and flows in both modes.

        Args:
            rng: random generator (the only source of randomness).
            size: number of pairs B.
            mode: PRETRAIN (shared photometric jitter) or FINETUNE (independent
                jitter, exposure and signal-dependent noise per image).
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        pairs = [self._geometry(rng) for _ in range(size)]
        reference, target, flow, initial_flow, visible = (np.stack(parts) for parts in zip(*pairs))
        reference, target = _photometric(rng, reference, target, mode == FINETUNE, self.config)
        return FlowBatch(reference, target, flow, initial_flow, visible)

    def _geometry(self, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """One pair's albedo images, exact flow, initial flow and visibility (see FlowBatch)."""
        config = self.config
        crop = config.crop
        centre = np.full(2, (crop - 1) / 2.0)
        n_layers = 1 + int(rng.integers(1, config.max_layers + 1))  # background + foregrounds

        zoom = rng.uniform(*config.zoom)
        scene_from_pixel = _similarity(np.radians(rng.uniform(-1, 1) * config.max_rotation_deg), 1.0 / zoom, centre)
        pixel_from_scene = np.linalg.inv(scene_from_pixel)

        # Motions in scene pixels (before the zoom), reference -> target.
        direction = rng.normal(size=2)
        background_t = direction / np.linalg.norm(direction) * rng.uniform(0.0, config.background_motion_px)
        motions = [_affine_motion(rng, background_t, config.affine_sigma, centre)]
        for _ in range(n_layers - 1):
            if rng.random() < config.parallax_probability:
                translation = background_t * rng.uniform(0.3, 2.0) + rng.normal(0.0, 0.2, 2)
            else:
                translation = background_t + rng.normal(0.0, config.relative_motion_px, 2)
            motions.append(_affine_motion(rng, translation, config.affine_sigma, rng.uniform(0, crop - 1, 2)))
        pixel_motions = np.stack([pixel_from_scene @ m @ scene_from_pixel for m in motions])  # (L, 3, 3)
        displacement = (pixel_motions - np.eye(3))[:, :2].astype(np.float32)  # (L, 2, 3): p -> M p - p
        layer_flows = self._pixels @ displacement.transpose(0, 2, 1)[:, None]  # (L, H, W, 2), pixels

        margin = int(np.ceil(np.abs(layer_flows).max())) + 2
        shift = np.eye(3)
        shift[:2, 2] = margin  # crop pixel -> mask canvas pixel
        reference, target = self._texture_layer(rng, scene_from_pixel, pixel_motions[0])
        label_ref = np.zeros((crop, crop), np.intp)
        label_tgt = np.zeros((crop, crop), np.intp)
        soft_edge_ref = np.zeros((crop, crop), bool)
        soft_edge_tgt = np.zeros((crop, crop), bool)
        for layer in range(1, n_layers):  # back to front over the background
            colour_ref, colour_tgt = self._texture_layer(rng, scene_from_pixel, pixel_motions[layer])
            canvas = _mask_canvas(rng, config, margin)
            alpha_ref = _warp(canvas, shift, crop, cv2.BORDER_CONSTANT)[..., None]
            alpha_tgt = _warp(canvas, shift @ np.linalg.inv(pixel_motions[layer]), crop, cv2.BORDER_CONSTANT)[..., None]
            reference = reference * (1.0 - alpha_ref) + colour_ref * alpha_ref
            target = target * (1.0 - alpha_tgt) + colour_tgt * alpha_tgt
            label_ref[alpha_ref[..., 0] > _LABEL_ALPHA] = layer
            label_tgt[alpha_tgt[..., 0] > _LABEL_ALPHA] = layer
            soft_edge_ref |= np.abs(alpha_ref[..., 0] - 0.5) < 0.5 - _EDGE_ALPHA
            soft_edge_tgt |= np.abs(alpha_tgt[..., 0] - 0.5) < 0.5 - _EDGE_ALPHA

        flow = np.take_along_axis(layer_flows, label_ref[None, ..., None], axis=0)[0]  # (H, W, 2)
        visible = self._visibility(flow, label_ref, label_tgt, soft_edge_ref, soft_edge_tgt)
        initial_flow = self._degrade(rng, flow, layer_flows, label_ref)
        return reference, target, flow.astype(np.float32), initial_flow, visible

    def _texture_layer(self, rng: np.random.Generator, scene_from_pixel: np.ndarray,
                       motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A random pool texture, randomly placed, as seen in the reference and in the target.

        Args:
            rng: random generator.
            scene_from_pixel: (3, 3) global augmentation, crop pixels -> scene pixels.
            motion: (3, 3) the layer's motion in crop pixels, reference -> target.

        Returns:
            Two (H, W, 3) float32 images: the texture at ``T p`` and at ``T motion^-1 p``,
            T = texture_from_reference (a random rotation, scale and offset after the augmentation).
        """
        config = self.config
        texture = self.textures[int(rng.integers(len(self.textures)))]
        texture_centre = rng.uniform(0.0, config.texture_size - 1.0, 2)
        crop_centre = np.full(2, (config.crop - 1) / 2.0)
        texture_from_scene = _similarity(rng.uniform(0.0, 2.0 * np.pi), rng.uniform(*config.texel_scale), np.zeros(2))
        texture_from_scene[:2, 2] += texture_centre - texture_from_scene[:2, :2] @ crop_centre
        texture_from_ref = texture_from_scene @ scene_from_pixel
        texture_from_tgt = texture_from_ref @ np.linalg.inv(motion)
        return (_warp(texture, texture_from_ref, config.crop, cv2.BORDER_REFLECT_101),
                _warp(texture, texture_from_tgt, config.crop, cv2.BORDER_REFLECT_101))

    def _visibility(self, flow: np.ndarray, label_ref: np.ndarray, label_tgt: np.ndarray,
                    soft_edge_ref: np.ndarray, soft_edge_tgt: np.ndarray) -> np.ndarray:
        """(H, W) bool: the same layer is front-most at p in the reference and at p + flow in the
        target, p + flow lies inside the target, and no soft layer edge lies within one pixel of
        p in the reference nor of p + flow in the target."""
        crop = self.config.crop
        landing = np.rint(self._pixels[..., :2] + flow).astype(np.intp)  # (H, W, 2) nearest target pixel
        inside = np.all((landing >= 1) & (landing <= crop - 2), axis=-1)
        x, y = np.clip(landing[..., 0], 0, crop - 1), np.clip(landing[..., 1], 0, crop - 1)
        window = np.ones((3, 3), np.uint8)
        near_edge_ref = cv2.dilate(soft_edge_ref.astype(np.uint8), window) > 0
        near_edge_tgt = cv2.dilate(soft_edge_tgt.astype(np.uint8), window) > 0
        return inside & (label_tgt[y, x] == label_ref) & ~near_edge_ref & ~near_edge_tgt[y, x]

    def _degrade(self, rng: np.random.Generator, flow: np.ndarray, layer_flows: np.ndarray,
                 label: np.ndarray) -> np.ndarray:
        """The initial flow: ground truth with propagation-like errors, (H, W, 2) float32 pixels.

        1. near a random boundary point of some foreground layers, a disc of pixels
           takes the flow of the layer across the boundary (a foreground fattened
           into the background, or the background leaking into the foreground);
        2. a mix of a light and a heavy Gaussian blur bleeds the flow across edges;
        3. a global relative scale error and bias;
        4. smooth low-frequency noise.
        """
        config = self.config
        crop = config.crop
        wrong = flow.copy()
        for layer in range(1, layer_flows.shape[0]):
            inside = label == layer
            if rng.random() >= config.wrong_patch_probability or not inside.any() or inside.all():
                continue
            boundary = inside & ~(cv2.erode(inside.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
            ys, xs = np.nonzero(boundary)
            pick = int(rng.integers(len(xs)))
            radius = rng.uniform(3.0, 0.25 * crop)
            disc = np.hypot(self._pixels[..., 0] - xs[pick], self._pixels[..., 1] - ys[pick]) < radius
            if rng.random() < 0.5:
                wrong[disc & ~inside] = layer_flows[layer][disc & ~inside]  # foreground fattening
            elif (disc & ~inside).any():
                wrong[disc & inside] = np.median(flow[disc & ~inside], axis=0)  # neighbour leaks in
        light = cv2.GaussianBlur(wrong, (0, 0), 1.0, borderType=cv2.BORDER_REFLECT_101)
        heavy = cv2.GaussianBlur(wrong, (0, 0), rng.uniform(*config.init_blur_px), borderType=cv2.BORDER_REFLECT_101)
        sharpness = rng.uniform()
        blurred = sharpness * light + (1.0 - sharpness) * heavy
        biased = blurred * (1.0 + rng.normal(0.0, config.init_scale_sigma)) + rng.normal(0.0, config.init_bias_px, 2)
        cells = int(rng.integers(*_NOISE_CELLS, endpoint=True))
        lattice = rng.normal(0.0, 1.0, (cells, cells, 2)).astype(np.float32)
        amplitude = rng.uniform(0.0, config.init_noise_px)
        noise = cv2.resize(lattice, (crop, crop), interpolation=cv2.INTER_CUBIC) * amplitude
        return (biased + noise).astype(np.float32)


def _jitter_parameters(rng: np.random.Generator, n: int, config: DataConfig) -> np.ndarray:
    """(n, 3, 1, 1, 1) float32 colour-jitter draws: brightness offset, contrast and saturation factors."""
    brightness = rng.normal(0.0, config.brightness_sigma, n)
    contrast = np.exp(rng.normal(0.0, config.contrast_sigma, n))
    saturation = np.exp(rng.normal(0.0, config.saturation_sigma, n))
    return np.stack([brightness, contrast, saturation], axis=1).reshape(n, 3, 1, 1, 1).astype(np.float32)


def _colour_jitter(images: np.ndarray, parameters: np.ndarray) -> np.ndarray:
    """Brightness, contrast (about the image mean) and saturation (about the grey level), clipped to [0, 1].

    Args:
        images: (N, H, W, 3) float32 in [0, 1].
        parameters: (N, 3, 1, 1, 1) from :func:`_jitter_parameters`.
    """
    brightness, contrast, saturation = parameters[:, 0], parameters[:, 1], parameters[:, 2]  # (N, 1, 1, 1)
    mean = images.mean(axis=(1, 2, 3), keepdims=True)
    out = (images - mean) * contrast + mean + brightness
    grey = out.mean(axis=-1, keepdims=True)
    return np.clip(grey + (out - grey) * saturation, 0.0, 1.0)


def _expose(rng: np.random.Generator, images: np.ndarray, ev_max: float, config: DataConfig) -> np.ndarray:
    """Exposure gain 2**ev in linear space and signal-dependent noise, one draw per image.

    The albedo images stand for exposures at 0 EV:
    ``linear = clip(image ** GAMMA * 2**ev, 0, 1)``, then
    ``exposed = clip(linear + s sqrt(linear) N(0, 1), 0, 1) ** (1 / GAMMA)`` with ev
    uniform in [-ev_max, ev_max] stops and s uniform in [0, shot_noise_max].

    Args:
        rng: random generator.
        images: (N, H, W, 3) float32 in [0, 1], gamma-encoded.
        ev_max: largest exposure offset, stops.
        config: generation settings.
    """
    n = images.shape[0]
    gain = (2.0 ** rng.uniform(-ev_max, ev_max, (n, 1, 1, 1))).astype(np.float32)
    sigma = rng.uniform(0.0, config.shot_noise_max, (n, 1, 1, 1)).astype(np.float32)
    linear = np.clip(images**GAMMA * gain, 0.0, 1.0)
    noise = sigma * np.sqrt(linear) * rng.standard_normal(images.shape, dtype=np.float32)
    return np.clip(linear + noise, 0.0, 1.0) ** (1.0 / GAMMA)


def _photometric(rng: np.random.Generator, reference: np.ndarray, target: np.ndarray, independent: bool,
                 config: DataConfig) -> tuple[np.ndarray, np.ndarray]:
    """Exposure (independent mode only), colour jitter (shared or independent) and Gaussian noise.

    Args:
        rng: random generator.
        reference, target: (B, H, W, 3) float32 albedo images in [0, 1].
        independent: FINETUNE photometry if True (reference and target drawn
            separately, with exposure and signal-dependent noise), else PRETRAIN
            (one colour jitter for both images of a pair).
        config: generation settings.

    Returns:
        The reference and target, (B, H, W, 3) float32 in [0, 1]; the noise
        level is shared by the two images of a pair, the noise itself is not.
    """
    batch = reference.shape[0]
    if independent:
        exposed = [_expose(rng, reference, config.reference_ev_max, config),
                   _expose(rng, target, config.ev_max, config)]
        both = _colour_jitter(np.concatenate(exposed), _jitter_parameters(rng, 2 * batch, config))
    else:
        both = np.concatenate([reference, target])  # (2B, H, W, 3)
        both = _colour_jitter(both, np.tile(_jitter_parameters(rng, batch, config), (2, 1, 1, 1, 1)))
    sigma = np.tile(rng.uniform(0.0, config.noise_sigma_max, (batch, 1, 1, 1)), (2, 1, 1, 1)).astype(np.float32)
    noisy = np.clip(both + sigma * rng.standard_normal(both.shape, dtype=np.float32), 0.0, 1.0)
    return noisy[:batch].astype(np.float32), noisy[batch:].astype(np.float32)


TRAIN_TEXTURES, VALIDATION_TEXTURES, VALIDATION_PAIRS, TRAIN_PAIRS = range(4)  # random streams per seed


def training_generator(config: DataConfig, seed: int) -> PairGenerator:
    """The generator of training pairs: texture pool from the stream (seed, TRAIN_TEXTURES)."""
    return PairGenerator(config, np.random.default_rng((seed, TRAIN_TEXTURES)))


def training_rng(seed: int, step: int) -> np.random.Generator:
    """The random generator of training batch ``step``: stream (seed, TRAIN_PAIRS, step).

    Each batch depends on (seed, step) only, so a resumed run sees the same data.
    """
    return np.random.default_rng((seed, TRAIN_PAIRS, step))


def validation_set(config: DataConfig, seed: int, size: int, mode: str) -> FlowBatch:
    """A fixed held-out set, a pure function of (config, seed, size, mode).

    Its textures and pairs come from the streams (seed, VALIDATION_TEXTURES) and
    (seed, VALIDATION_PAIRS), which training never draws from, so no training
    texture appears in it. The same seed gives the same geometry in both modes.
    """
    generator = PairGenerator(config, np.random.default_rng((seed, VALIDATION_TEXTURES)))
    return generator.batch(np.random.default_rng((seed, VALIDATION_PAIRS)), size, mode)
