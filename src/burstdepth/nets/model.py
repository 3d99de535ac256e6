"""The residual-flow network of Im, Jeon and Kweon (CVPR 2018, Table 1), its input and its fast path.

The network sees the reference image, the target image warped onto the
reference by an initial flow, and that initial flow, and predicts the residual
that corrects the initial flow: ``refined = initial + residual``.

Conventions: pixels (x, y), x right, y down, integer coordinates are pixel
centres; flow (dx, dy) in pixels from the reference to the target, so the
target pixel seen at reference pixel p is at p + flow(p). Images are RGB in
[0, 1]. Tensors are (B, C, H, W) float32 at every public boundary; bfloat16
exists only inside :class:`ResidualFlowPredictor`.
"""

import copy

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from ..types import INPUT_NORMALISATIONS

IMAGE_CHANNELS = 3  # RGB
FLOW_CHANNELS = 2  # (dx, dy)
IN_CHANNELS = IMAGE_CHANNELS + IMAGE_CHANNELS + FLOW_CHANNELS  # reference, warped target, initial flow
KERNEL = 7  # every layer: 7x7, stride 1, "same" padding
PADDING = KERNEL // 2
PAPER_PARAMETER_COUNT = 240_050  # weights + biases of Table 1; the paper rounds it to "about 240K"

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # RGB, images in [0, 1]
IMAGENET_STD = (0.229, 0.224, 0.225)
FLOW_SCALE_PX = 10.0  # the flow channels enter the network divided by this, pixels


_MIN_IMAGE_STD = 1e-3  # per-image standardisation: a flat channel is divided by this instead of its spread


def _check_normalisation(mode: str) -> None:
    """Raise ValueError unless ``mode`` is one of INPUT_NORMALISATIONS."""
    if mode not in INPUT_NORMALISATIONS:
        raise ValueError(f"unknown input normalisation {mode!r}: use one of {', '.join(INPUT_NORMALISATIONS)}")


def normalise_input(x: torch.Tensor, mode: str = "per_image") -> torch.Tensor:
    """The network's preprocessing: standardisation of the images, scaling of the flow.

    ``"per_image"`` (the default, beyond the paper): every channel of both images
    becomes ``(I - mean) / std`` with that image's own mean and standard
    deviation over the pixels. An exposure change is a gain on gamma-encoded
    values too (``(g L)^(1/2.2) = g^(1/2.2) L^(1/2.2)``), and colour jitter is
    an offset and a gain per channel, so a bracketed pair enters the network
    much as a constant-exposure pair does (only clipping and noise differ).
    ``"imagenet"``: ``(I - IMAGENET_MEAN) / IMAGENET_STD`` per channel, as in the
    paper; the network must then learn exposure invariance from the data.

    The paper does not say how it scales the flow channels; here they are
    divided by FLOW_SCALE_PX (10 px) so that hand-held flows of a few pixels
    enter at about the images' unit spread. The flow is not shifted: its mean
    carries no information about the residual.

    Args:
        x: (B, 8, H, W) float32: reference RGB in [0, 1], warped target RGB in [0, 1],
            initial flow (dx, dy) in pixels.
        mode: one of INPUT_NORMALISATIONS.

    Returns:
        (B, 8, H, W) float32, a new tensor.
    """
    _check_normalisation(mode)
    batch, images = len(x), x[:, :2 * IMAGE_CHANNELS]
    if mode == "per_image":
        image_shift = images.mean(dim=(-2, -1), keepdim=True)  # (B, 6, 1, 1)
        image_scale = images.std(dim=(-2, -1), keepdim=True).clamp(min=_MIN_IMAGE_STD)
    else:  # "imagenet"
        image_shift = torch.tensor(IMAGENET_MEAN * 2, dtype=x.dtype, device=x.device).view(1, -1, 1, 1)
        image_scale = torch.tensor(IMAGENET_STD * 2, dtype=x.dtype, device=x.device).view(1, -1, 1, 1)
    flow_shift = torch.zeros(1, FLOW_CHANNELS, 1, 1, dtype=x.dtype, device=x.device)
    flow_scale = torch.full((1, FLOW_CHANNELS, 1, 1), FLOW_SCALE_PX, dtype=x.dtype, device=x.device)
    shift = torch.cat([image_shift.expand(batch, -1, -1, -1), flow_shift.expand(batch, -1, -1, -1)], dim=1)
    scale = torch.cat([image_scale.expand(batch, -1, -1, -1), flow_scale.expand(batch, -1, -1, -1)], dim=1)
    return (x - shift) / scale  # in x's memory layout (a concatenation would not keep channels-last)


class ResidualFlowNet(nn.Module):
    """Two convolutions and three transposed convolutions, 7x7, stride 1, at full resolution.

    ReLU follows every layer but the last. He initialisation, zero biases; the
    last layer starts at zero, so an untrained network trusts the initial flow
    (residual 0). Receptive field 31x31 px.

    Args:
        input_normalisation: the preprocessing of the images (see :func:`normalise_input`).

    Forward:
        x: (B, 8, H, W) float32 raw input (see :func:`stack_input`); the
            preprocessing :func:`normalise_input` is applied inside.
        Returns (B, 2, H, W) residual flow (dx, dy), pixels, in the dtype of the
            computation (float32, or bfloat16 under autocast).

    >>> net = ResidualFlowNet()
    >>> net(torch.zeros(1, IN_CHANNELS, 16, 20)).shape
    torch.Size([1, 2, 16, 20])
    """

    def __init__(self, input_normalisation: str = "per_image") -> None:
        super().__init__()
        _check_normalisation(input_normalisation)
        self.input_normalisation = input_normalisation
        self.conv1 = nn.Conv2d(IN_CHANNELS, 32, KERNEL, 1, PADDING)
        self.conv2 = nn.Conv2d(32, 64, KERNEL, 1, PADDING)
        self.deconv2 = nn.ConvTranspose2d(64, 32, KERNEL, 1, PADDING)
        self.deconv1 = nn.ConvTranspose2d(32, 16, KERNEL, 1, PADDING)
        self.deconv0 = nn.ConvTranspose2d(16, FLOW_CHANNELS, KERNEL, 1, PADDING)
        for layer in (self.conv1, self.conv2, self.deconv2, self.deconv1):
            # He initialisation for ReLU. A transposed convolution's weight is (in, out, k, k):
            # its fan-in (in * k * k) is what torch calls fan_out.
            mode = "fan_out" if isinstance(layer, nn.ConvTranspose2d) else "fan_in"
            nn.init.kaiming_normal_(layer.weight, mode=mode, nonlinearity="relu")
            nn.init.zeros_(layer.bias)
        nn.init.zeros_(self.deconv0.weight)
        nn.init.zeros_(self.deconv0.bias)
        assert parameter_count(self) == PAPER_PARAMETER_COUNT

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 8, H, W) raw input -> (B, 16, H, W) activations of deconv1 (after its ReLU)."""
        h = functional.relu(self.conv1(normalise_input(x, self.input_normalisation)))
        h = functional.relu(self.conv2(h))
        h = functional.relu(self.deconv2(h))
        return functional.relu(self.deconv1(h))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.deconv0(self.features(x))


def parameter_count(module: nn.Module) -> int:
    """Number of scalar parameters (weights and biases) of a module."""
    return sum(p.numel() for p in module.parameters())


def bfloat16_is_fast(device: torch.device) -> bool:
    """Whether bfloat16 convolutions beat float32 on this device.

    True on CPUs with AMX tiles (Intel Sapphire Rapids and later), where oneDNN
    runs the network several times faster in bfloat16 with channels-last memory;
    False elsewhere (without AMX, bfloat16 is emulated and slower) and on GPUs,
    where float32 is already fast enough for this small network (docs/findings.md).
    """
    if device.type != "cpu" or not torch.backends.mkldnn.is_available():
        return False
    amx = getattr(torch.cpu, "_is_amx_tile_supported", None)  # private API: absent means unknown, so no
    return bool(amx is not None and amx() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


class ResidualFlowPredictor(nn.Module):
    """Inference wrapper: float32 in, float32 out, bfloat16 channels-last inside where that is fast.

    The bfloat16 path runs every layer in bfloat16 with float32 accumulation; on CPUs each hidden
    layer is one oneDNN convolution with its ReLU fused in (bit-identical to a convolution followed by
    a ReLU, and faster). The last layer runs in bfloat16 too, so the residual is rounded to 8 significant
    bits (0.004 px on a 1 px residual): a float32 last layer is slow in oneDNN. The difference to the
    float32 network, measured on held-out generated pairs, is in docs/training.md; speeds in docs/findings.md.

    Args:
        net: the trained network; it is put in eval mode and moved to ``device``.
        device: where to run; CPU by default.
        bfloat16: run the bfloat16 path; default: where :func:`bfloat16_is_fast`.

    Forward:
        x: (B, 8, H, W) float32 raw input (see :func:`stack_input`), any device.
        Returns (B, 2, H, W) float32 residual flow (dx, dy), pixels, on ``device``,
        contiguous; no autograd graph.
    """

    def __init__(self, net: ResidualFlowNet, device: torch.device | None = None, bfloat16: bool | None = None):
        super().__init__()
        self.device = torch.device("cpu") if device is None else device
        self.bfloat16 = bfloat16_is_fast(self.device) if bfloat16 is None else bfloat16
        self.memory_format = torch.channels_last if self.device.type == "cpu" else torch.contiguous_format
        self.net = net.to(self.device)  # the float32 network, as given
        # the same layers as convolutions: oneDNN runs a stride-1 transposed convolution slower than the
        # convolution it equals
        layers = [copy.deepcopy(net.conv1), copy.deepcopy(net.conv2), _as_convolution(net.deconv2),
                  _as_convolution(net.deconv1), _as_convolution(net.deconv0)]  # copies: net stays float32
        dtype = torch.bfloat16 if self.bfloat16 else torch.float32
        self.layers = nn.ModuleList(layers).to(self.device, dtype, memory_format=self.memory_format)
        self.fused_relu = self.bfloat16 and self.device.type == "cpu" and _has_fused_convolution()
        self.eval()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.device, torch.float32, memory_format=self.memory_format)
        *hidden, last = self.layers
        with torch.no_grad():
            h = normalise_input(x, self.net.input_normalisation).to(last.weight.dtype)
            for layer in hidden:
                if self.fused_relu:
                    h = torch.ops.mkldnn._convolution_pointwise(
                        h, layer.weight, layer.bias, layer.padding, layer.stride, layer.dilation, layer.groups,
                        "relu", [], "")
                else:
                    h = functional.relu(layer(h), inplace=True)
            return last(h).float().contiguous()


def _has_fused_convolution() -> bool:
    """Whether oneDNN's bfloat16 convolution with a fused element-wise op runs here.

    It is a private op of torch's compiler back end for CPUs, and it needs a CPU with oneDNN's
    bfloat16 kernels (AVX512-BW/VL/DQ or AVX-NE-CONVERT): elsewhere it raises, while torch's plain
    bfloat16 convolution still runs. Without it the layers run as a convolution and a ReLU.
    """
    return (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
            and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _as_convolution(layer: nn.ConvTranspose2d) -> nn.Conv2d:
    """The convolution equal to a stride-1 transposed convolution: kernel flipped, in and out channels swapped."""
    (kernel,), (padding,) = set(layer.kernel_size), set(layer.padding)
    assert layer.stride == (1, 1) and layer.dilation == (1, 1) and layer.groups == 1
    conv = nn.Conv2d(layer.in_channels, layer.out_channels, kernel, 1, kernel - 1 - padding,
                     device=layer.weight.device)
    with torch.no_grad():
        conv.weight.copy_(layer.weight.transpose(0, 1).flip(-1, -2))
        conv.bias.copy_(layer.bias)
    return conv


def pixel_grid(height: int, width: int, device: torch.device | None = None) -> torch.Tensor:
    """(1, 2, H, W) float32 pixel-centre coordinates (x, y): x = column, y = row, pixels."""
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float32, device=device),
        torch.arange(width, dtype=torch.float32, device=device),
        indexing="ij",
    )
    return torch.stack([xs, ys])[None]


def warp_bilinear(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward warp: ``out(p) = image(p + flow(p))``, bilinear, border pixels repeated outside.

    Warping the target by the reference-to-target flow brings it onto the reference.
    Differentiable with respect to both arguments.

    Args:
        image: (B, C, H, W) float32 or float64, H, W >= 2.
        flow: (B, 2, H, W) same dtype, (dx, dy) in pixels.

    Returns:
        (B, C, H, W), the dtype of ``image``.

    Convention: integer coordinates are pixel centres, so with ``align_corners=True``
    pixel x maps to the normalised coordinate ``2 x / (W - 1) - 1``.

    >>> image = torch.arange(12.0).view(1, 1, 3, 4)
    >>> flow = torch.zeros(1, 2, 3, 4); flow[:, 0] = 1.0  # sample one pixel to the right
    >>> warp_bilinear(image, flow)[0, 0, 0].tolist()
    [1.0, 2.0, 3.0, 3.0]
    """
    batch, _, height, width = image.shape
    if height < 2 or width < 2:
        raise ValueError(f"warp_bilinear needs images of at least 2x2 pixels, got {width}x{height}")
    position = pixel_grid(height, width, image.device).to(image.dtype) + flow  # (B, 2, H, W), pixels
    size = torch.tensor([width - 1, height - 1], dtype=image.dtype, device=image.device).view(1, 2, 1, 1)
    grid = (2.0 * position / size - 1.0).permute(0, 2, 3, 1)  # (B, H, W, 2), normalised (x, y)
    return functional.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)


def stack_input(reference: torch.Tensor, target: torch.Tensor, initial_flow: torch.Tensor) -> torch.Tensor:
    """The 8-channel network input: reference, target warped by the initial flow, initial flow.

    Args:
        reference: (B, 3, H, W) float32 RGB in [0, 1].
        target: (B, 3, H, W) float32 RGB in [0, 1].
        initial_flow: (B, 2, H, W) float32 reference-to-target flow (dx, dy), pixels.

    Returns:
        (B, 8, H, W) float32.
    """
    return torch.cat([reference, warp_bilinear(target, initial_flow), initial_flow], dim=1)


def input_from_numpy(reference: np.ndarray, target: np.ndarray, initial_flow: np.ndarray) -> torch.Tensor:
    """:func:`stack_input` for one pair of pipeline arrays.

    Args:
        reference: (H, W, 3) float32 RGB in [0, 1].
        target: (H, W, 3) float32 RGB in [0, 1], the other frame (not yet warped).
        initial_flow: (H, W, 2) float32 reference-to-target flow (dx, dy), pixels.

    Returns:
        (1, 8, H, W) float32 CPU tensor.

    >>> x = input_from_numpy(np.zeros((4, 5, 3), np.float32), np.ones((4, 5, 3), np.float32),
    ...                      np.zeros((4, 5, 2), np.float32))
    >>> x.shape, float(x[0, 3:6].min())
    (torch.Size([1, 8, 4, 5]), 1.0)
    """
    if reference.shape != target.shape or reference.shape[:2] != initial_flow.shape[:2]:
        raise ValueError(
            f"reference {reference.shape}, target {target.shape} and flow {initial_flow.shape} differ in size"
        )

    def to_tensor(array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32)).permute(2, 0, 1)[None]

    return stack_input(to_tensor(reference), to_tensor(target), to_tensor(initial_flow))
