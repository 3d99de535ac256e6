"""The residual-flow network averaged with its own output on the pair rotated by 180 degrees (not in the pipeline).

Rotating both images maps pixel p to p' = (W-1, H-1) - p and the flow to ``v'(p') = -v(p)``, so the network's
output on the rotated input (the images flipped in both axes, the flow channels flipped and negated; bilinear
warping commutes with the rotation), rotated back and negated, estimates the same residual. The network is
not rotation-equivariant, and the part of its error that does not rotate with the images cancels, at twice
the network time. docs/depth.md's ablation "rotation averaging" measures it (findings: docs/findings.md).
"""

from collections.abc import Callable

import torch


class RotationAveraged:
    """A predictor: (B, 8, H, W) float32 network input -> (B, 2, H, W) float32 residual flow, px, the mean of
    ``predictor`` on the input and (rotated back) on the input rotated by 180 degrees. The two run as two calls."""

    def __init__(self, predictor: Callable[[torch.Tensor], torch.Tensor]):
        self.predictor = predictor

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        residual = self.predictor(x).float()
        rotated = torch.cat([x[:, :6].flip(2, 3), -x[:, 6:].flip(2, 3)], dim=1)
        return 0.5 * (residual - self.predictor(rotated).float().flip(2, 3))
