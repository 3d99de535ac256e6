"""The Python API end to end: estimate_depth on a generated burst."""

import numpy as np
import pytest
import torch

from burstdepth import estimate_depth
from burstdepth.evaluation import depth_errors
from burstdepth.outputs import depth_from_inverse_depth


def _wild_network(x: torch.Tensor) -> torch.Tensor:
    """A 'network' whose residuals are 3 px of noise: every frame disagrees with every other."""
    generator = torch.Generator().manual_seed(0)
    return 3.0 * torch.randn((x.shape[0], 2, x.shape[2], x.shape[3]), generator=generator)


@pytest.fixture(scope="module")
def burst(bracketed_burst):
    return bracketed_burst.to_burst()


def test_propagation_and_dmvs_share_the_cameras_and_the_initial_depth(bracketed_burst, burst):
    propagated = estimate_depth(burst, method="propagation")
    refined = estimate_depth(burst)
    assert propagated.confidence is None and refined.confidence is not None
    np.testing.assert_array_equal(propagated.inverse_depth, refined.initial.inverse_depth)
    assert list(refined.timings_s)[-2:] == ["derotate", "refine"] and refined.warnings == ()
    for result in (propagated, refined):
        assert depth_errors(depth_from_inverse_depth(result.inverse_depth), bracketed_burst.depth).bad_pixel_rate < 0.3


def test_a_depth_map_that_no_frame_supports_is_flagged(burst):
    result = estimate_depth(burst, predictor=_wild_network)
    assert np.mean(result.confidence >= 0.3) < 0.2
    assert len(result.warnings) == 1 and "unreliable almost everywhere" in result.warnings[0]


def test_an_unknown_method_is_refused(burst):
    with pytest.raises(ValueError, match="unknown method"):
        estimate_depth(burst, method="magic")
