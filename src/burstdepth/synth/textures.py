"""Procedural colour textures for the synthetic scenes.

A texture is a square RGB albedo image whose texels have a known size in metres.
It is sampled bilinearly at surface coordinates in metres, mirror-tiled beyond
its edge, so the pattern is fixed to the surface that carries it.

Textures mix fractal value noise, soft stripes, colour-cell checkers, random
polygons and ellipses: rich in corners for tracking, and low-pass filtered so
that no feature is finer than about two texels (no aliasing when a texel is
rendered at about one pixel). Two other kinds stand in for what real scenes
hold: a weak texture of sparse thin lines on a nearly flat albedo (a far wall),
and photographs (crops of real captures, linearised).
"""

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..types import GAMMA

ALBEDO_MIN = 0.05  # darkest albedo of any texture
ALBEDO_MAX = 0.9  # brightest albedo of any texture
_ANTI_ALIAS_SIGMA = 0.8  # texels, Gaussian low-pass applied to every texture
_DRAW_SHIFT = 4  # fractional bits of the vertex coordinates given to cv2 drawing
_MIN_FEATURE = 4  # texels, smallest polygon / ellipse / noise cell
_REMAP_ROW = 1024  # samples per row of the maps given to cv2.remap
_PHOTO_PREFILTER_SIGMA = 0.7  # texels, Gaussian low-pass of photographs before their bilinear lookup
PHOTO_MIN_SIZE = 8  # texels, the smallest photograph accepted as a texture
_LINE_WALL_GREY = (0.25, 0.6)  # range of the flat albedo of a line texture
_LINE_WALL_TINT = 0.05  # largest per-channel departure of that albedo from grey
_LINE_WALL_NOISE = 0.015  # relative amplitude of the faint fractal noise over it
_LINE_HALF_WIDTH = (0.5, 1.0)  # texels, range of a line's half width (lines 1-2 texels wide)
_LINE_CONTRAST = ((0.45, 0.75), (1.3, 1.7))  # albedo factor of a dark line, of a light line


@dataclass(frozen=True, eq=False)
class Texture:
    """An albedo image with a metric texel size.

    Attributes:
        image: (S, S, 3) float32 RGB albedo in [ALBEDO_MIN, ALBEDO_MAX].
        texel_size: edge length of one texel, metres.

    Convention: surface coordinates (u, v) = (0, 0) fall on the image centre,
    u runs along texel columns and v along rows; beyond the image the pattern is
    mirrored (continuous, period 2 (S - 1) texels).
    """

    image: np.ndarray
    texel_size: float

    def sample(self, uv: np.ndarray) -> np.ndarray:
        """Bilinear albedo at surface coordinates.

        Args:
            uv: (P, 2) float64 surface coordinates, metres.

        Returns:
            (P, 3) float32 RGB albedo.
        """
        n_samples = len(uv)
        if n_samples == 0:
            return np.zeros((0, 3), np.float32)
        last = self.image.shape[0] - 1
        texel = uv / self.texel_size + last / 2.0
        period = 2.0 * last
        mirrored = (last - np.abs(np.mod(texel, period) - last)).astype(np.float32)  # (P, 2) in [0, S-1]
        rows = -(-n_samples // _REMAP_ROW)  # cv2.remap needs maps of fewer than 2**15 rows and columns
        padded = np.zeros((rows * _REMAP_ROW, 2), np.float32)
        padded[:n_samples] = mirrored
        maps = padded.reshape(rows, _REMAP_ROW, 2)
        albedo = cv2.remap(self.image, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return albedo.reshape(-1, 3)[:n_samples]


def fractal_noise(rng: np.random.Generator, size: int, octaves: int = 5, persistence: float = 0.55) -> np.ndarray:
    """Multi-octave value noise (bicubic upsampled random lattices).

    Args:
        rng: random generator.
        size: side S of the square output, texels.
        octaves: number of lattices, each with twice the cells of the previous.
        persistence: amplitude ratio between successive octaves.

    Returns:
        (S, S) float32 in [0, 1].
    """
    base_cells = int(rng.integers(2, 6))
    total = np.zeros((size, size), np.float32)
    amplitude = 1.0
    for octave in range(octaves):
        cells = base_cells * 2**octave
        if size / cells < _MIN_FEATURE:
            break
        lattice = rng.random((cells + 1, cells + 1), dtype=np.float32)
        total += amplitude * cv2.resize(lattice, (size, size), interpolation=cv2.INTER_CUBIC)
        amplitude *= persistence
    low, high = total.min(), total.max()
    return (total - low) / max(high - low, 1e-6)


def random_colours(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) float32 random RGB albedos in [ALBEDO_MIN, ALBEDO_MAX], of varied saturation."""
    grey = rng.uniform(0.05, 0.85, (n, 1))
    tint = rng.uniform(-1.0, 1.0, (n, 3)) * rng.uniform(0.05, 0.35, (n, 1))
    return np.clip(grey + tint, ALBEDO_MIN, ALBEDO_MAX).astype(np.float32)


def _colourise(values: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """Map (S, S) values in [0, 1] through a piecewise-linear palette of (n, 3) colours."""
    stops = np.linspace(0.0, 1.0, len(colours))
    channels = [np.interp(values, stops, colours[:, c]) for c in range(3)]
    return np.stack(channels, axis=-1).astype(np.float32)


def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, S) float32 texel column and row coordinates."""
    axis = np.arange(size, dtype=np.float32)
    return np.meshgrid(axis, axis)


def noise_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Fractal noise through a random palette, (S, S, 3) float32."""
    n_colours = int(rng.integers(2, 5))
    return _colourise(fractal_noise(rng, size), random_colours(rng, n_colours))


def stripe_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Soft-edged stripes, bent by fractal noise, (S, S, 3) float32."""
    x, y = _grid(size)
    angle = rng.uniform(0.0, np.pi)
    period = rng.uniform(4.0, 12.0) * _MIN_FEATURE  # texels
    bend = rng.uniform(0.0, 4.0 * np.pi)  # radians of phase at full noise
    phase = (x * np.cos(angle) + y * np.sin(angle)) * (2.0 * np.pi / period) + bend * fractal_noise(rng, size)
    stripes = 0.5 + 0.5 * np.tanh(3.0 * np.sin(phase))
    a, b = random_colours(rng, 2)
    return (a + stripes[..., None] * (b - a)).astype(np.float32)


def cell_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Rotated checker whose cells take random colours, (S, S, 3) float32."""
    x, y = _grid(size)
    angle = rng.uniform(0.0, np.pi / 2)
    cell = rng.uniform(3.0, 12.0) * _MIN_FEATURE  # texels
    p = (x * np.cos(angle) + y * np.sin(angle)) / cell
    q = (-x * np.sin(angle) + y * np.cos(angle)) / cell
    table_side = 17
    table = random_colours(rng, table_side * table_side).reshape(table_side, table_side, 3)
    rows = np.floor(q).astype(np.intp) % table_side
    cols = np.floor(p).astype(np.intp) % table_side
    return table[rows, cols]


def _draw_shapes(rng: np.random.Generator, image: np.ndarray, kind: str, density: float) -> np.ndarray:
    """Random filled polygons or ellipses drawn (anti-aliased) over an image.

    Args:
        rng: random generator.
        image: (S, S, 3) float32 RGB in [0, 1].
        kind: "polygons" or "ellipses".
        density: shapes per (64 texel)^2 of area.

    Returns:
        (S, S, 3) float32, a new image.
    """
    size = image.shape[0]
    canvas = np.ascontiguousarray(np.round(image * 255.0).astype(np.uint8))
    n_shapes = max(1, int(density * (size / 64.0) ** 2))
    scale = float(1 << _DRAW_SHIFT)
    colours = np.round(random_colours(rng, n_shapes) * 255.0).astype(int)
    for colour in colours:
        centre = rng.uniform(0, size, 2)
        radius = np.exp(rng.uniform(np.log(_MIN_FEATURE), np.log(size / 10.0)))  # texels
        colour_tuple = tuple(int(c) for c in colour)
        if kind == "polygons":
            n_vertices = int(rng.integers(3, 7))
            angles = np.sort(rng.uniform(0.0, 2.0 * np.pi, n_vertices))
            radii = radius * rng.uniform(0.5, 1.0, n_vertices)
            vertices = centre + np.stack([np.cos(angles), np.sin(angles)], axis=1) * radii[:, None]
            cv2.fillPoly(canvas, [np.round(vertices * scale).astype(np.int32)], colour_tuple, cv2.LINE_AA, _DRAW_SHIFT)
        else:
            axes = np.round(radius * rng.uniform(0.4, 1.0, 2) * scale).astype(int)
            cv2.ellipse(
                canvas,
                tuple(int(c) for c in np.round(centre * scale)),
                (int(axes[0]), int(axes[1])),
                rng.uniform(0.0, 180.0),
                0.0,
                360.0,
                colour_tuple,
                -1,
                cv2.LINE_AA,
                _DRAW_SHIFT,
            )
    return canvas.astype(np.float32) / 255.0


def random_texture(rng: np.random.Generator, size: int, texel_size: float) -> Texture:
    """A random mixture: a base pattern, shapes over it, a fractal shading of its brightness.

    Args:
        rng: random generator (the only source of randomness).
        size: side S of the texture image, texels.
        texel_size: edge length of one texel, metres.

    Returns:
        The texture, low-pass filtered and clipped to [ALBEDO_MIN, ALBEDO_MAX].

    >>> texture = random_texture(np.random.default_rng(0), 64, 0.01)
    >>> texture.image.shape, texture.image.dtype.name
    ((64, 64, 3), 'float32')
    """
    base_patterns = (noise_texture, stripe_texture, cell_texture)
    image = base_patterns[int(rng.integers(len(base_patterns)))](rng, size)
    image = _draw_shapes(rng, image, "polygons", rng.uniform(2.0, 6.0))  # always: corners to track
    if rng.random() < 0.3:
        image = _draw_shapes(rng, image, "ellipses", rng.uniform(0.5, 2.0))
    brightness = 0.7 + 0.6 * fractal_noise(rng, size)
    image = cv2.GaussianBlur(image * brightness[..., None], (0, 0), _ANTI_ALIAS_SIGMA)
    return Texture(np.clip(image, ALBEDO_MIN, ALBEDO_MAX).astype(np.float32), float(texel_size))


def _segment_mask(size: int, start: np.ndarray, end: np.ndarray, half_width: float) -> np.ndarray:
    """(S, S) coverage in [0, 1] of a segment (end points in texels, x then y) of ``half_width`` texels: a box
    profile, anti-aliased."""
    x, y = _grid(size)
    direction = end - start
    along = np.clip(((x - start[0]) * direction[0] + (y - start[1]) * direction[1]) / (direction @ direction), 0, 1)
    distance = np.hypot(x - start[0] - along * direction[0], y - start[1] - along * direction[1])
    return np.clip(half_width + 0.5 - distance, 0.0, 1.0)


def line_texture(rng: np.random.Generator, size: int, texel_size: float) -> Texture:
    """A weak texture: a nearly flat albedo, very faint noise and a few sparse thin dark or light lines.

    Most lines cross the whole image (seams, cables), some are shorter segments;
    all pass near the image centre, where the view sees the surface.

    Args:
        rng: random generator (the only source of randomness).
        size: side S of the texture image, texels.
        texel_size: edge length of one texel, metres.

    Returns:
        The texture, low-pass filtered as :func:`random_texture` and clipped to [ALBEDO_MIN, ALBEDO_MAX].
    """
    grey = rng.uniform(*_LINE_WALL_GREY)
    base = grey + rng.uniform(-_LINE_WALL_TINT, _LINE_WALL_TINT, 3)
    noise = 1.0 + _LINE_WALL_NOISE * (2.0 * fractal_noise(rng, size) - 1.0)
    factor = np.ones((size, size), np.float32)
    for _ in range(int(rng.integers(3, 9))):
        middle = size / 2.0 + rng.uniform(-size / 4.0, size / 4.0, 2)
        angle = rng.uniform(0.0, np.pi)
        half_length = size if rng.random() < 0.7 else rng.uniform(0.1, 0.3) * size
        reach = half_length * np.array([np.cos(angle), np.sin(angle)])
        mask = _segment_mask(size, middle - reach, middle + reach, rng.uniform(*_LINE_HALF_WIDTH))
        contrast = rng.uniform(*_LINE_CONTRAST[int(rng.integers(2))])
        factor = factor * (1.0 + (contrast - 1.0) * mask)
    image = (base * (noise * factor)[..., None]).astype(np.float32)
    image = cv2.GaussianBlur(image, (0, 0), _ANTI_ALIAS_SIGMA)
    return Texture(np.clip(image, ALBEDO_MIN, ALBEDO_MAX).astype(np.float32), float(texel_size))


def check_photos(photos: Sequence[np.ndarray]) -> None:
    """Refuse anything but a non-empty sequence of (S, S, 3) float32 RGB images in [0, 1] (S may differ).

    Raises:
        ValueError: naming the first image that is not one.
    """
    if isinstance(photos, np.ndarray) or len(photos) == 0:
        raise ValueError("photo textures must be a non-empty sequence of (S, S, 3) images")
    for i, photo in enumerate(photos):
        if not isinstance(photo, np.ndarray) or photo.dtype != np.float32:
            raise ValueError(f"photo texture {i} must be a float32 numpy array, got {getattr(photo, 'dtype', photo)}")
        square = photo.ndim == 3 and photo.shape[0] == photo.shape[1] >= PHOTO_MIN_SIZE
        if not square or photo.shape[2] != 3:
            raise ValueError(f"photo texture {i} must be a square RGB image (S, S, 3) with S >= {PHOTO_MIN_SIZE}, "
                             f"got shape {photo.shape}")
        if not np.isfinite(photo).all() or photo.min() < 0.0 or photo.max() > 1.0:
            raise ValueError(f"photo texture {i} must hold gamma-encoded values in [0, 1]")


def photo_albedo(photo: np.ndarray) -> np.ndarray:
    """The albedo a photograph gives a surface: linearised, scaled into [ALBEDO_MIN, ALBEDO_MAX], low-pass filtered.

    The low-pass (a Gaussian of under a texel) keeps the bilinear lookup of a
    texel rendered at about one pixel from aliasing.

    Args:
        photo: (S, S, 3) float32 RGB in [0, 1], gamma-encoded (see types.GAMMA).

    Returns:
        (S, S, 3) float32 linear RGB albedo.
    """
    linear = np.power(photo, np.float32(GAMMA), dtype=np.float32)
    albedo = np.float32(ALBEDO_MIN) + np.float32(ALBEDO_MAX - ALBEDO_MIN) * linear
    return cv2.GaussianBlur(albedo, (0, 0), _PHOTO_PREFILTER_SIGMA, borderType=cv2.BORDER_REFLECT)


def photo_texture(rng: np.random.Generator, albedos: Sequence[np.ndarray], texel_size: float) -> Texture:
    """One of the photographs' albedos, picked at random, randomly rotated by a multiple of 90 degrees and flipped.

    Args:
        rng: random generator.
        albedos: (S, S, 3) float32 images from :func:`photo_albedo`.
        texel_size: edge length of one texel, metres.
    """
    image = np.rot90(albedos[int(rng.integers(len(albedos)))], int(rng.integers(4)))
    if rng.random() < 0.5:
        image = image[:, ::-1]
    return Texture(np.ascontiguousarray(image), float(texel_size))
