"""The residual-flow network (Im, Jeon, Kweon, CVPR 2018, Table 1): model, training data, training, weights.

``load_default()`` gives the trained network shipped with burstdepth; its
forward maps the (B, 8, H, W) float32 input of :func:`stack_input` (reference
RGB, target RGB warped by the initial flow, initial flow in pixels) to the
(B, 2, H, W) float32 residual flow in pixels. Importing this package imports
torch.
"""

from .data import FINETUNE, PRETRAIN, DataConfig, FlowBatch, PairGenerator, validation_set
from .loading import SHIPPED_WEIGHTS, WeightsError, load_default, load_weights, read_weights, save_weights
from .model import (
    PAPER_PARAMETER_COUNT,
    ResidualFlowNet,
    ResidualFlowPredictor,
    input_from_numpy,
    normalise_input,
    stack_input,
    warp_bilinear,
)
from .train import TrainConfig, train

__all__ = [
    "FINETUNE",
    "PAPER_PARAMETER_COUNT",
    "PRETRAIN",
    "SHIPPED_WEIGHTS",
    "DataConfig",
    "FlowBatch",
    "PairGenerator",
    "ResidualFlowNet",
    "ResidualFlowPredictor",
    "TrainConfig",
    "WeightsError",
    "input_from_numpy",
    "load_default",
    "load_weights",
    "normalise_input",
    "read_weights",
    "save_weights",
    "stack_input",
    "train",
    "validation_set",
    "warp_bilinear",
]
