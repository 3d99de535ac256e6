import dataclasses

import cv2
import numpy as np
import pytest

from burstdepth.errors import ReconstructionError
from burstdepth.motion.track import TrackConfig, track, tracking_copy, weak_frames
from burstdepth.synth import project_reference_points, random_texture
from burstdepth.types import Burst

K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])


def _shifted_burst(shifts_px: np.ndarray) -> Burst:
    """Frames that are a texture translated by known sub-pixel shifts (dx, dy), (F, 2)."""
    texture = random_texture(np.random.default_rng(2), 512, texel_size=1.0)
    image = texture.image[:300, :400].astype(np.float32)
    frames = []
    for dx, dy in shifts_px:
        # frame(x, y) = image(x - dx, y - dy): content moves by +(dx, dy)
        moved = cv2.warpAffine(image, np.float32([[1, 0, dx], [0, 1, dy]]), (400, 300), flags=cv2.INTER_CUBIC)
        frames.append(np.clip(moved[30:270, 40:360], 0, 1))
    return Burst(np.stack(frames), K, tuple(f"{i}.png" for i in range(len(frames))))


def test_pure_translation_is_recovered_to_a_tenth_of_a_pixel():
    shifts = np.array([[0, 0], [1.3, -0.4], [-2.75, 0.6], [0.2, 3.1], [4.5, 2.25]])
    tracks = track(_shifted_burst(shifts))
    assert tracks.n_points > 50
    measured = np.nanmedian(tracks.xy - tracks.xy[0], axis=1)  # (F, 2)
    np.testing.assert_allclose(measured, shifts, atol=0.1)


def test_tracks_follow_the_true_correspondences_of_a_bracketed_burst(bracketed_burst):
    tracks = track(bracketed_burst.to_burst())
    _, true_xy = project_reference_points(bracketed_burst, tracks.xy[0])
    error_px = np.linalg.norm(tracks.xy - true_xy, axis=-1)[tracks.visible]
    assert tracks.n_points > 150
    assert tracks.visible.mean() > 0.8
    assert np.median(error_px) < 0.1


def test_window_consistency_check_drops_edge_tracks(bracketed_burst):
    burst = bracketed_burst.to_burst()
    checked = track(burst)
    unchecked = track(burst, dataclasses.replace(TrackConfig(), consistency_window_px=0))

    def error_p90(tracks):
        _, true_xy = project_reference_points(bracketed_burst, tracks.xy[0])
        return np.percentile(np.linalg.norm(tracks.xy - true_xy, axis=-1)[tracks.visible], 90)

    assert checked.n_points < unchecked.n_points
    assert error_p90(checked) < 0.8 * error_p90(unchecked)


def test_equalisation_makes_exposures_alike():
    rng = np.random.default_rng(0)
    image = rng.uniform(0.05, 0.6, (60, 80, 3)).astype(np.float32)
    brighter = np.clip(image * 1.5, 0, 1) ** 0.9
    a, b = tracking_copy(image, "global"), tracking_copy(brighter, "global")
    assert np.abs(a.astype(int) - b.astype(int)).mean() < 3.0


def test_a_textureless_burst_is_refused():
    flat = Burst(np.full((4, 120, 160, 3), 0.5, np.float32), K, ("a", "b", "c", "d"))
    with pytest.raises(ReconstructionError, match="too little texture"):
        track(flat)


def test_a_saturated_frame_is_found_weak(bracketed_burst):
    burst = bracketed_burst.to_burst()
    images = burst.images.copy()
    images[5] = 1.0
    assert weak_frames(track(dataclasses.replace(burst, images=images))) == [5]
    assert weak_frames(track(burst)) == []
