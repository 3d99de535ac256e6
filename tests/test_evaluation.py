import numpy as np

from burstdepth.evaluation import bad_pixel_mask, depth_errors


def test_bad_pixel_mask_is_what_depth_errors_counts():
    rng = np.random.default_rng(3)
    truth = rng.uniform(1.0, 4.0, (40, 50))
    depth = 0.5 * truth * rng.normal(1.0, 0.15, truth.shape)  # a scale of 2 and 15 % noise
    depth[:5] = 0.0  # unknown: bad
    valid = rng.random(truth.shape) > 0.2
    mask = bad_pixel_mask(depth, truth, valid)
    assert not mask[~valid].any()
    assert mask[:5][valid[:5]].all()
    errors = depth_errors(depth, truth, valid)
    assert np.isclose(mask[valid].mean(), errors.bad_pixel_rate)
    assert 0.1 < errors.bad_pixel_rate < 0.5  # enough of both kinds for the comparison to mean something
