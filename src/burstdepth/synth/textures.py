"""Procedural colour textures for the synthetic scenes.

A texture is a square RGB albedo image whose texels have a known size in metres.
It is sampled bilinearly at surface coordinates in metres, mirror-tiled beyond
its edge, so the pattern is fixed to the surface that carries it.

Textures mix fractal value noise, soft stripes, colour-cell checkers, random
polygons and ellipses: rich in corners for tracking, and low-pass filtered so
that no feature is finer than about two texels (no aliasing when a texel is
rendered at about one pixel).
"""

from dataclasses import dataclass

import cv2
import numpy as np

ALBEDO_MIN = 0.05  # darkest albedo of any texture
ALBEDO_MAX = 0.9  # brightest albedo of any texture
_ANTI_ALIAS_SIGMA = 0.8  # texels, Gaussian low-pass applied to every texture
_DRAW_SHIFT = 4  # fractional bits of the vertex coordinates given to cv2 drawing
_MIN_FEATURE = 4  # texels, smallest polygon / ellipse / noise cell
_REMAP_ROW = 1024  # samples per row of the maps given to cv2.remap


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
