"""Self-calibration of the focal length against the generator's true one."""

import numpy as np
import pytest

from burstdepth.motion.calibrate import calibrate_focal
from burstdepth.motion.track import track


@pytest.fixture(scope="module")
def tracks(bracketed_burst):
    return track(bracketed_burst.to_burst())


@pytest.mark.parametrize("start", [0.8, 1.2])
def test_the_focal_length_is_found_from_a_start_20_percent_off(bracketed_burst, tracks, start):
    K = bracketed_burst.K.copy()
    K[0, 0] *= start
    K[1, 1] *= start
    calibration = calibrate_focal(tracks, K)
    assert calibration.K[0, 0] == pytest.approx(bracketed_burst.K[0, 0], rel=0.03)
    assert calibration.K[1, 1] / calibration.K[0, 0] == pytest.approx(1.0)
    np.testing.assert_array_equal(calibration.K[:2, 2], K[:2, 2])  # the principal point is kept
    best = int(np.argmin(calibration.rms_px))
    assert calibration.tried_px[best] == pytest.approx(calibration.K[0, 0])


def test_a_burst_without_motion_fails_with_the_solver_s_reason(bracketed_burst, tracks):
    from burstdepth.errors import ReconstructionError
    from burstdepth.types import Tracks

    static = Tracks(np.repeat(tracks.xy[tracks.reference][None], tracks.xy.shape[0], axis=0),
                    np.ones_like(tracks.visible), tracks.reference)
    with pytest.raises(ReconstructionError, match="barely moved"):
        calibrate_focal(static, bracketed_burst.K)
