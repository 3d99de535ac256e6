import cv2
import numpy as np

from burstdepth.depth.median_filter import LEVELS, ColourGuidedFilter, MedianConfig, weighted_median


def test_with_a_flat_guide_the_guided_filter_is_a_box_mean_of_box_means():
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 1, (40, 50)).astype(np.float32)
    flat = np.full((40, 50, 3), 0.4, np.float32)
    filtered = ColourGuidedFilter(flat, 3, 1e-4)(image)

    def box(x):
        return cv2.boxFilter(x, cv2.CV_32F, (7, 7), borderType=cv2.BORDER_REFLECT)

    np.testing.assert_allclose(filtered, box(box(image)), atol=1e-5)


def test_a_depth_step_off_the_colour_edge_moves_onto_it():
    """Two textured surfaces meet at x = 320 of a 640 px wide reference (near left, far right); the step of
    w lies 4 px right of it (the far surface's first columns took the near depth, as propagation leaves
    them). The median puts the step on the colour edge and leaves the rest as it was."""
    rng = np.random.default_rng(1)
    image = np.empty((240, 640, 3), np.float32)
    image[:, :320] = rng.uniform(0.6, 0.7, (240, 320, 3))
    image[:, 320:] = rng.uniform(0.1, 0.2, (240, 320, 3))
    columns = np.arange(640)
    truth = np.where(columns < 320, 1.0, 0.5).astype(np.float32)[None].repeat(240, axis=0)
    displaced = np.where(columns < 324, 1.0, 0.5).astype(np.float32)[None].repeat(240, axis=0)
    filtered = weighted_median(displaced, image)
    np.testing.assert_allclose(filtered, truth, rtol=0.05)  # moved pixels: interpolated within a level interval
    away = np.abs(columns - 320) > 30
    np.testing.assert_array_equal(filtered[:, away], displaced[:, away])
    np.testing.assert_array_equal(weighted_median(displaced, image, MedianConfig(iterations=0)), displaced)


def test_a_smooth_surface_moves_by_at_most_about_one_level_interval():
    """A plane whose inverse depth doubles across the image, seen through a noisy smooth texture."""
    rng = np.random.default_rng(2)
    texture = cv2.GaussianBlur(rng.uniform(0, 1, (240, 320, 3)).astype(np.float32), (0, 0), 3)
    image = np.clip(texture + rng.normal(0, 0.02, texture.shape), 0, 1).astype(np.float32)
    ys, xs = np.mgrid[0:240, 0:320]
    slanted = (0.5 + 0.0012 * xs + 0.0006 * ys).astype(np.float32)
    filtered = weighted_median(slanted, image)
    interval = np.log(slanted.max() / slanted.min()) / LEVELS
    assert np.max(np.abs(np.log(filtered / slanted))) <= 1.5 * interval
    assert np.mean(filtered == slanted) > 0.8
    np.testing.assert_array_equal(weighted_median(np.full((240, 320), 0.7, np.float32), image), np.float32(0.7))


def test_unknown_pixels_stay_unknown_and_do_not_spread():
    rng = np.random.default_rng(3)
    image = rng.uniform(0, 1, (120, 160, 3)).astype(np.float32)
    inverse_depth = np.full((120, 160), 0.8, np.float32)
    inverse_depth[:, 80:] = 0.4
    inverse_depth[10:20, 10:20] = 0.0
    inverse_depth[50, 50] = np.nan
    filtered = weighted_median(inverse_depth, image)
    assert np.all(filtered[10:20, 10:20] == 0.0) and np.isnan(filtered[50, 50])
    known = np.isfinite(inverse_depth) & (inverse_depth > 0)
    assert np.all(filtered[known] >= 0.4 * 0.98) and np.all(filtered[known] <= 0.8 * 1.02)
    assert np.all(weighted_median(np.zeros((120, 160), np.float32), image) == 0.0)
