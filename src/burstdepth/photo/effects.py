"""Depth effects on the merged photograph: synthetic refocus (thin lens) and depth-range stylisation.

Refocus: a thin lens focused at inverse depth w_f blurs a point of inverse
depth w into a disc whose radius is proportional to |w - w_f| (the circle of
confusion). Here ``radius_px = aperture_px * |w - w_f| / median(w)``: the
aperture is the blur radius, in pixels, of a point whose inverse depth differs
from the focus plane's by the scene's median inverse depth.

It is rendered in layers of inverse depth, back to front, so that a blurred
near object spreads over what lies behind it and a sharp near object is not
smeared by the blur of the background (no halos). A layer covers its own pixels
and the silhouette of everything in front of it; there the colour of the
hidden surface is guessed by a normalised Gaussian fill from the layer's own
pixels, so that the edge of a blurred near object reveals plausible background
instead of black. Layers blurred by wide discs are rendered at a coarser scale
and upsampled, and a sharp layer in front of which the next layer is sharp too
is only copied (that layer hides the rest of it), so that a 12-megapixel
refocus costs seconds, not minutes.
"""

from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

Effect = Literal["grayscale", "blur", "darken"]
EFFECTS: tuple[str, ...] = ("grayscale", "blur", "darken")


@dataclass(frozen=True)
class RefocusConfig:
    aperture_px: float = 12.0  # blur radius of a point one median inverse depth off the focus plane, px
    layers: int = 24  # inverse-depth layers

    def __post_init__(self):
        if not (np.isfinite(self.aperture_px) and self.aperture_px >= 0):
            raise ValueError(f"the aperture must be a blur radius of at least 0 px, got {self.aperture_px}")
        if self.layers < 1:
            raise ValueError(f"the refocus needs at least 1 layer, got {self.layers}")


_MAX_RADIUS_PX = 40.0  # blur radii are capped at this
_COARSE_BLUR_RADIUS_PX = 4.0  # discs of at least twice this radius are blurred at a coarser scale
_SHARP_RADIUS_PX = 0.5  # layers blurred less than this are not blurred
_THREADS = 2  # layers rendered at once


def _disc(radius_px: float) -> np.ndarray:
    """Normalised disc kernel of the given radius (anti-aliased edge), float32."""
    half = int(np.ceil(radius_px))
    ys, xs = np.mgrid[-half:half + 1, -half:half + 1]
    kernel = np.clip(radius_px + 0.5 - np.hypot(xs, ys), 0.0, 1.0).astype(np.float32)
    return kernel / kernel.sum()


def _coarse_size(width: int, height: int, factor: int) -> tuple[int, int]:
    """(width, height) of an image ``factor`` times coarser, rounded up."""
    return -(-width // factor), -(-height // factor)


def _weigh(image: np.ndarray, weight: np.ndarray, out: np.ndarray) -> None:
    """``out = image * weight[..., None]`` for (H, W, 3) and (H, W) float32 (out may be image).

    OpenCV's product with the weight in three channels: about twice as fast as NumPy's broadcast product."""
    cv2.multiply(image, cv2.merge([weight] * 3), dst=out)


def _fill(colour: np.ndarray, mask: np.ndarray, sigma_px: float, out: np.ndarray) -> None:
    """Normalised Gaussian fill into ``out`` (H, W, 3) float32: the masked pixels' colours spread into the rest.

    The spread is smooth on the scale of ``sigma_px``, so it is computed ``int(sigma_px)`` times coarser
    (a Gaussian of at least 1 px there) and upsampled; the masked pixels keep their own colour.
    """
    height, width = mask.shape
    factor = max(1, int(sigma_px))
    weight = mask.astype(np.float32)
    _weigh(colour, weight, out)
    spread = out
    if factor > 1:
        coarse_size = _coarse_size(width, height, factor)
        weight = cv2.resize(weight, coarse_size, interpolation=cv2.INTER_AREA)
        spread = cv2.resize(out, coarse_size, interpolation=cv2.INTER_AREA)
    cv2.GaussianBlur(weight, (0, 0), sigma_px / factor, dst=weight)
    cv2.GaussianBlur(spread, (0, 0), sigma_px / factor, dst=spread)
    spread /= np.maximum(weight, 1e-6)[..., None]
    if factor > 1:
        cv2.resize(spread, (width, height), dst=out, interpolation=cv2.INTER_LINEAR)
    cv2.copyTo(colour, mask.view(np.uint8), out)  # np.copyto(..., where=) is slower


def focus_at(inverse_depth: np.ndarray, x: int, y: int) -> tuple[float, tuple[int, int]]:
    """The inverse depth to focus on at pixel (x, y): that of the nearest pixel of known (positive) depth.

    Returns:
        The inverse depth and the pixel (x, y) it was taken from.

    Raises:
        ValueError: no pixel has a known depth.
    """
    if inverse_depth[y, x] > 0:
        return float(inverse_depth[y, x]), (int(x), int(y))
    ys, xs = np.nonzero(inverse_depth > 0)
    if len(xs) == 0:
        raise ValueError("the depth map is unknown everywhere: nothing to focus on")
    nearest = int(np.argmin((xs - x) ** 2 + (ys - y) ** 2))
    return float(inverse_depth[ys[nearest], xs[nearest]]), (int(xs[nearest]), int(ys[nearest]))


def _layer(image: np.ndarray, own: np.ndarray, covers: np.ndarray, radius: float, scaled: dict[int, np.ndarray],
           alpha: np.ndarray, premultiplied: np.ndarray) -> None:
    """One layer blurred by its disc, written into ``alpha`` (H, W) and ``premultiplied`` colour (H, W, 3).

    ``covers`` (H, W), bool or float32 in [0, 1], is the layer's coverage before the blur. Discs wider than
    2 * _COARSE_BLUR_RADIUS_PX are blurred at a coarser scale (by an integer factor that brings the radius
    to about that size) and upsampled: what they blur has no fine detail left. ``scaled`` holds the image
    at each coarser scale the layers need.
    """
    height, width = own.shape
    factor = max(1, int(radius // _COARSE_BLUR_RADIUS_PX))
    if factor > 1:
        size = _coarse_size(width, height, factor)
        small_own = cv2.resize(own.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5
        small_covers = cv2.resize(covers.astype(np.float32), size, interpolation=cv2.INTER_AREA)
        small_alpha = np.empty(small_own.shape, np.float32)
        small_premultiplied = np.empty(scaled[factor].shape, np.float32)
        _layer(scaled[factor], small_own, small_covers, radius / factor, {}, small_alpha, small_premultiplied)
        cv2.resize(small_alpha, (width, height), dst=alpha, interpolation=cv2.INTER_LINEAR)
        cv2.resize(small_premultiplied, (width, height), dst=premultiplied, interpolation=cv2.INTER_LINEAR)
        return
    if (covers > own).any():  # the layer's silhouette covers pixels of other layers: guess their colour
        _fill(image, own, max(radius, 2.0), out=premultiplied)
    else:
        np.copyto(premultiplied, image)
    np.copyto(alpha, covers)
    _weigh(premultiplied, alpha, premultiplied)
    if radius >= _SHARP_RADIUS_PX:
        kernel = _disc(radius)
        cv2.filter2D(alpha, -1, kernel, dst=alpha, borderType=cv2.BORDER_REPLICATE)
        cv2.filter2D(premultiplied, -1, kernel, dst=premultiplied, borderType=cv2.BORDER_REPLICATE)


class _LayerBuffers:
    """One layer's full-size work arrays: its own pixels and its coverage (H, W) bool, its alpha (H, W) and
    premultiplied colour (H, W, 3) float32."""

    def __init__(self, shape: tuple[int, int]):
        self.own, self.covers = np.empty(shape, bool), np.empty(shape, bool)
        self.alpha, self.premultiplied = np.empty(shape, np.float32), np.empty((*shape, 3), np.float32)


def refocus(image: np.ndarray, inverse_depth: np.ndarray, focus_inverse_depth: float,
            config: RefocusConfig = RefocusConfig()) -> np.ndarray:
    """Thin-lens refocus of an (H, W, 3) float image in [0, 1] at inverse depth ``focus_inverse_depth``.

    Args:
        image: (H, W, 3) float32 in [0, 1].
        inverse_depth: (H, W); pixels <= 0 (unknown) take the focus plane (stay sharp).
        focus_inverse_depth: inverse depth of the plane in focus, gauge of ``inverse_depth``.

    Returns:
        (H, W, 3) float32 in [0, 1].
    """
    known = inverse_depth > 0
    w = np.where(known, inverse_depth, focus_inverse_depth).astype(np.float64)
    typical = float(np.median(w[known])) if known.any() else 1.0
    edges = np.quantile(w, np.linspace(0.0, 1.0, config.layers + 1))
    layer = np.clip(np.searchsorted(edges, w, side="right") - 1, 0, config.layers - 1).astype(np.uint16)
    image = np.asarray(image, np.float32)
    result = np.zeros_like(image)
    radii = {}  # blur radius of every layer that has pixels, far (small w) to near
    own = np.empty(w.shape, bool)
    for k in range(config.layers):
        np.equal(layer, k, out=own)
        if own.any():
            radii[k] = min(config.aperture_px * abs(float(np.median(w[own])) - focus_inverse_depth) / typical,
                           _MAX_RADIUS_PX)
    present = list(radii)
    # sharp layers in front of a sharp layer: that one hides all of their silhouettes but their own pixels, which
    # show as they are (the fill and the composite would give exactly this)
    copied = {k for k, nearer in zip(present, present[1:]) if max(radii[k], radii[nearer]) < _SHARP_RADIUS_PX}
    factors = {max(1, int(radii[k] // _COARSE_BLUR_RADIUS_PX)) for k in present if k not in copied}
    height, width = w.shape
    scaled = {factor: cv2.resize(image, _coarse_size(width, height, factor), interpolation=cv2.INTER_AREA)
              for factor in factors if factor > 1}
    # _THREADS layers are rendered at once, each into its own set of full-size buffers (a fresh 12-megapixel
    # array costs more than filling one), and composited back to front, the farthest layer rendered first

    def rendered(k: int, buffers: _LayerBuffers) -> _LayerBuffers:
        np.equal(layer, k, out=buffers.own)
        if k not in copied:
            np.greater_equal(layer, k, out=buffers.covers)  # the layer and the silhouette of all in front of it
            _layer(image, buffers.own, buffers.covers, radii[k], scaled, buffers.alpha, buffers.premultiplied)
            np.subtract(1.0, buffers.alpha, out=buffers.alpha)  # what the layer lets through of those behind it
        return buffers

    def composite(k: int, buffers: _LayerBuffers) -> None:
        if k in copied:
            cv2.copyTo(image, buffers.own.view(np.uint8), result)
        else:
            _weigh(result, buffers.alpha, result)  # result * (1 - alpha) + premultiplied
            np.add(result, buffers.premultiplied, out=result)

    spare = [_LayerBuffers(w.shape) for _ in range(min(_THREADS, len(present)))]
    rendering: deque[tuple[int, Future]] = deque()
    with ThreadPoolExecutor(max_workers=_THREADS) as pool:
        for k in present:
            if not spare:  # the farthest layer in progress is composited first, which frees its buffers
                done, future = rendering.popleft()
                composite(done, future.result())
                spare.append(future.result())
            rendering.append((k, pool.submit(rendered, k, spare.pop())))
        for done, future in rendering:
            composite(done, future.result())
    return np.clip(result, 0.0, 1.0, out=result)


def stylize(image: np.ndarray, depth: np.ndarray, near: float, far: float, effect: Effect = "grayscale",
            outside: bool = False, feather_px: float = 1.5) -> np.ndarray:
    """Apply an effect to the pixels whose depth lies in [near, far] (or outside it), (H, W, 3) in [0, 1].

    Unknown depth (0) counts as outside the range. The selection is feathered by
    ``feather_px`` so that its border does not alias.
    """
    if not 0 <= near < far:
        raise ValueError(f"the depth range needs 0 <= near < far, got near {near}, far {far}")
    if effect not in EFFECTS:
        raise ValueError(f"unknown effect {effect!r}: use one of {', '.join(EFFECTS)}")
    image = image.astype(np.float32)
    inside = (depth >= near) & (depth <= far) & (depth > 0)
    selected = ~inside if outside else inside
    weight = cv2.GaussianBlur(selected.astype(np.float32), (0, 0), feather_px) if feather_px > 0 else selected
    if effect == "grayscale":
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        styled = np.repeat(grey[..., None], 3, axis=-1)
    elif effect == "blur":
        styled = cv2.GaussianBlur(image, (0, 0), 6.0)
    else:  # darken
        styled = image * np.float32(0.35)
    return np.clip(weight[..., None] * styled + (1.0 - weight[..., None]) * image, 0.0, 1.0)
