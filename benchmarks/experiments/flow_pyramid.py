"""The residual-flow network run coarse to fine, at every level of an image pyramid (not in the pipeline).

**Beyond** the paper, which runs the network once at full resolution. On the small flows of propagated bursts
it does worse than one pass, so the pipeline does not use it; bench_net measures it (docs/training.md).
"""

from collections.abc import Callable

import torch
from torch.nn import functional

from burstdepth.nets import stack_input

PYRAMID_COARSEST_PX = 48  # the coarsest pyramid level keeps at least this many pixels on the shorter side
PYRAMID_MOST_LEVELS = 4  # the most levels tried (development pairs of 96-480 px)


def pyramid_levels(height: int, width: int) -> int:
    """Levels of :func:`refine_flow_pyramid` for an image of (height, width) px: halve while the shorter side
    stays at least PYRAMID_COARSEST_PX, at most PYRAMID_MOST_LEVELS levels, at least 1.

    >>> pyramid_levels(96, 96), pyramid_levels(320, 320), pyramid_levels(480, 640), pyramid_levels(40, 40)
    (2, 3, 4, 1)
    """
    levels, size = 1, (height, width)
    while levels < PYRAMID_MOST_LEVELS and min(_half(size)) >= PYRAMID_COARSEST_PX:
        levels, size = levels + 1, _half(size)
    return levels


def _half(size: tuple[int, int]) -> tuple[int, int]:
    """(height, width) px of the next coarser pyramid level: halved, rounded up."""
    return (size[0] + 1) // 2, (size[1] + 1) // 2


def pyramid_sizes(size: tuple[int, int], levels: int) -> list[tuple[int, int]]:
    """(height, width) px of each level of a pyramid, finest (``size``) first, each half the one before, rounded up.

    >>> pyramid_sizes((96, 125), 3)
    [(96, 125), (48, 63), (24, 32)]
    """
    if levels < 1:
        raise ValueError(f"a pyramid has at least 1 level, got {levels}")
    sizes = [(int(size[0]), int(size[1]))]
    for _ in range(levels - 1):
        sizes.append(_half(sizes[-1]))
    if min(sizes[-1]) < 2:
        raise ValueError(f"{levels} pyramid levels leave a {sizes[-1][1]}x{sizes[-1][0]} image; use fewer")
    return sizes


def _flow_scale(source: tuple[int, int], size: tuple[int, int], like: torch.Tensor) -> torch.Tensor:
    """(1, 2, 1, 1) factors (w / W, h / H) that bring a flow from (H, W) px to (h, w) px."""
    factors = [size[1] / source[1], size[0] / source[0]]
    return torch.tensor(factors, dtype=like.dtype, device=like.device).view(1, 2, 1, 1)


def at_size(image: torch.Tensor, size: tuple[int, int], flow: bool = False) -> torch.Tensor:
    """(B, C, H, W) area-averaged to ``size`` = (h, w); with ``flow`` its (dx, dy) also scaled to the new pixels."""
    source = tuple(image.shape[-2:])
    if source == tuple(size):
        return image
    resized = functional.interpolate(image, size=size, mode="area")
    return resized * _flow_scale(source, size, image) if flow else resized


def upsample_flow(flow: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, 2, h, w) flow px brought up to ``size`` = (H, W): bilinear, (dx, dy) scaled to the new pixels."""
    upsampled = functional.interpolate(flow, size=size, mode="bilinear", align_corners=False)
    return upsampled * _flow_scale(tuple(flow.shape[-2:]), size, flow)


def refine_flow_pyramid(predictor: Callable[[torch.Tensor], torch.Tensor], reference: torch.Tensor,
                        target: torch.Tensor, initial_flow: torch.Tensor, levels: int) -> torch.Tensor:
    """The network at every level of an image pyramid, coarse to fine, as optical-flow pyramids run theirs.

    Level k holds the images and the flow area-averaged to 1/2^k of the size, rounded up
    (the flow's pixels scaled with it). From the coarsest level to the finest, the flow so far
    is corrected by the network's residual there, and the correction, upsampled
    (bilinear) and rescaled, is added at the next level. At a coarse level the
    network's 31 px receptive field spans 2^k times as many full-size pixels, so
    it sees errors that are smooth over more than its reach at full size (the
    initial flow bled across an edge, a bias). Costs 1 + 1/4 + 1/16 + ... of one pass.

    Args:
        predictor: (B, 8, H, W) float32 input of :func:`stack_input` -> (B, 2, H, W) float32 residual, px.
        reference, target: (B, 3, H, W) float32 RGB in [0, 1].
        initial_flow: (B, 2, H, W) float32 reference-to-target flow (dx, dy), px.
        levels: pyramid levels, >= 1 (1: a single pass at full size); see :func:`pyramid_levels`.

    Returns:
        (B, 2, H, W) float32 refined flow, px (the initial flow plus the accumulated residuals).
    """
    correction = None  # (B, 2, h, w) residual accumulated at the coarser levels, px of that level
    for size in reversed(pyramid_sizes(tuple(reference.shape[-2:]), levels)):
        ref, tgt, scaled = at_size(reference, size), at_size(target, size), at_size(initial_flow, size, flow=True)
        flow = scaled if correction is None else scaled + upsample_flow(correction, size)
        refined = flow + predictor(stack_input(ref, tgt, flow)).to(flow.device, flow.dtype)
        correction = refined - scaled
    return refined
