"""Weights files of the residual-flow network: writing, reading, and the file shipped in the package.

A weights file is ``torch.save({"state_dict": ..., "metadata": ...})``: the
float32 state dict of :class:`~.model.ResidualFlowNet` (about 1 MB) and a small
dict of plain values (format tag, the input normalisation the network was
trained with, training stage, steps, validation errors, training
configuration). It is read with ``weights_only=True``, so loading never runs
code from the file.
"""

import os
import pickle
import zipfile
from pathlib import Path

from ..errors import BurstDepthError
from ..torch_loading import torch
from ..types import INPUT_NORMALISATIONS
from .model import ResidualFlowNet, ResidualFlowPredictor

WEIGHTS_FORMAT = "burstdepth.residual_flow/1"  # the "format" entry of every weights file's metadata
SHIPPED_WEIGHTS = Path(__file__).parent / "weights" / "residual_flow.pt"
_TRAIN_HINT = "train them with `burstdepth train` and copy the resulting residual_flow.pt to"


class WeightsError(BurstDepthError, RuntimeError):
    """The network weights (or a training checkpoint) are missing, unreadable or of another kind."""


def _first_words(error: Exception, limit: int = 120) -> str:
    """An error's first line, cut at a word boundary to at most ``limit`` characters."""
    line = (str(error).strip().splitlines() or [type(error).__name__])[0]
    if len(line) <= limit:
        return line
    return line[:limit].rsplit(" ", 1)[0] + " …"


def save_weights(net: ResidualFlowNet, path: Path, metadata: dict) -> None:
    """Write ``net``'s parameters as float32 with ``metadata``; atomic (a temporary file is renamed).

    Args:
        net: the network (any device, any memory format).
        path: the file to write; its folder must exist.
        metadata: plain values only (str, int, float, bool, None, and lists, tuples,
            dicts of them); the "format" entry is set here.
    """
    state = {name: value.detach().to("cpu", torch.float32).contiguous() for name, value in net.state_dict().items()}
    temporary = path.with_name(path.name + ".part")
    metadata = {**metadata, "format": WEIGHTS_FORMAT, "input_normalisation": net.input_normalisation}
    torch.save({"state_dict": state, "metadata": metadata}, temporary)
    os.replace(temporary, path)


def read_weights(path: Path) -> tuple[ResidualFlowNet, dict]:
    """The float32 network stored in a weights file, in eval mode on the CPU, and its metadata.

    Raises:
        WeightsError: the file is missing, unreadable, corrupt, or not a weights file of this network.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"the network weights {path} are missing"
                           + (f"; {_TRAIN_HINT} {SHIPPED_WEIGHTS}" if path.resolve() == SHIPPED_WEIGHTS.resolve() else ""))
    hint = f"; {_TRAIN_HINT} {SHIPPED_WEIGHTS}" if path.resolve() == SHIPPED_WEIGHTS.resolve() else ""
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive
        raise WeightsError(f"the network weights {path} are corrupt or not a PyTorch weights file{hint}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise WeightsError(f"{path} holds objects other than tensors and plain values: not loaded, as loading "
                           f"them could run code{hint}") from None
    except Exception as error:  # malformed bytes raise EOFError, RuntimeError, IndexError ...
        raise WeightsError(f"the network weights {path} are corrupt or unreadable ({_first_words(error)}){hint}") from error
    if not isinstance(blob, dict) or not isinstance(blob.get("metadata"), dict) \
            or blob["metadata"].get("format") != WEIGHTS_FORMAT or not isinstance(blob.get("state_dict"), dict):
        raise WeightsError(f"{path} is not a burstdepth residual-flow weights file (expected format {WEIGHTS_FORMAT})")
    # files written before the choice existed were trained on ImageNet-normalised images
    normalisation = blob["metadata"].get("input_normalisation", "imagenet")
    if normalisation not in INPUT_NORMALISATIONS:
        raise WeightsError(f"{path} needs the input normalisation {normalisation!r}, which this burstdepth "
                           f"does not know (it knows {', '.join(INPUT_NORMALISATIONS)})")
    net = ResidualFlowNet(normalisation)
    try:
        net.load_state_dict(blob["state_dict"])
    except RuntimeError as error:
        raise WeightsError(f"the network weights {path} do not fit the network ({error})") from error
    return net.eval(), blob["metadata"]


def load_weights(path: Path, device: torch.device | None = None) -> ResidualFlowPredictor:
    """The network of a weights file, ready for inference (see :class:`~.model.ResidualFlowPredictor`).

    Args:
        path: a weights file written by :func:`save_weights` (e.g. by training).
        device: where to run; CPU by default.

    Raises:
        WeightsError: the file is missing, unreadable, corrupt, or not a weights file of this network.
    """
    net, _ = read_weights(path)
    return ResidualFlowPredictor(net, device)


def load_default(device: torch.device | None = None) -> ResidualFlowPredictor:
    """The network shipped with burstdepth (SHIPPED_WEIGHTS), ready for inference, in eval mode.

    Its forward takes (B, 8, H, W) float32 (see :func:`~.model.stack_input`) and
    returns the (B, 2, H, W) float32 residual flow in pixels, running bfloat16
    channels-last inside on CPUs where that is fast.

    Raises:
        WeightsError: the shipped weights are missing (not trained yet) or corrupt.
    """
    return load_weights(SHIPPED_WEIGHTS, device)
