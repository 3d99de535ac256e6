"""The synthetic burst generator: geometry, exposure, noise and files against known answers."""

import json

import cv2
import numpy as np
import pytest

from burstdepth.geometry.camera import pixel_rays, project
from burstdepth.geometry.rotation import rotation_angle
from burstdepth.synth import (
    EV_CYCLE,
    Box,
    generate_burst,
    project_reference_points,
    random_texture,
    reference_point_visibility,
)
from burstdepth.synth.textures import photo_albedo

SMALL = dict(n_frames=6, width=160, height=120)


@pytest.fixture(scope="module")
def burst():
    return generate_burst(seed=3, n_frames=7, width=160, height=120, sigma=0.02)


@pytest.fixture(scope="module")
def clean_burst():
    return generate_burst(seed=3, n_frames=7, width=160, height=120, sigma=0.0)


def _interior_pixels(burst, rng, n):
    """Integer reference pixels away from the border and from depth edges, (n, 2) float."""
    depth = burst.depth
    window = np.ones((7, 7), np.uint8)
    ratio = cv2.dilate(depth, window) / cv2.erode(depth, window)
    height, width = depth.shape
    smooth = ratio < 1.01
    smooth[:12] = smooth[-12:] = False
    smooth[:, :12] = smooth[:, -12:] = False
    ys, xs = np.nonzero(smooth)
    pick = rng.choice(len(xs), n, replace=False)
    return np.stack([xs[pick], ys[pick]], axis=1).astype(np.float64)


def test_same_seed_same_burst_other_seed_other_burst():
    a, b, c = generate_burst(seed=5, **SMALL), generate_burst(seed=5, **SMALL), generate_burst(seed=6, **SMALL)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.cam_from_world_t, b.cam_from_world_t)
    assert np.abs(a.depth - c.depth).mean() > 0.05


def test_scene_and_motion_do_not_depend_on_noise_or_exposure():
    a = generate_burst(seed=5, sigma=0.0, bracketed=True, **SMALL)
    b = generate_burst(seed=5, sigma=0.05, bracketed=False, **SMALL)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.cam_from_world_R, b.cam_from_world_R)
    np.testing.assert_array_equal(a.reference_radiance, b.reference_radiance)


@pytest.mark.parametrize("seed", range(6))
def test_small_hand_held_motion_and_depth_range(seed):
    burst = generate_burst(seed=seed, **SMALL)
    np.testing.assert_array_equal(burst.cam_from_world_R[0], np.eye(3))
    np.testing.assert_array_equal(burst.cam_from_world_t[0], np.zeros(3))
    baseline = np.linalg.norm(burst.camera_centres, axis=1).max()
    assert 0.005 <= baseline <= 0.015
    assert np.abs(burst.camera_centres[:, 2]).max() <= 0.005
    assert np.degrees(rotation_angle(burst.cam_from_world_R)).max() <= 0.6
    RRt = burst.cam_from_world_R @ burst.cam_from_world_R.transpose(0, 2, 1)
    np.testing.assert_allclose(RRt, np.broadcast_to(np.eye(3), RRt.shape), atol=1e-12)
    assert 1.0 <= burst.depth.min() and burst.depth.max() <= 4.0
    assert burst.depth.max() - burst.depth.min() > 1.0
    assert burst.depth.dtype == np.float32 and burst.depth.shape == (120, 160)
    assert (burst.clean > 0).all()  # every ray of every frame meets a surface


def test_intrinsics_follow_the_pixel_centre_convention(burst):
    fx, fy, cx, cy = burst.K[0, 0], burst.K[1, 1], burst.K[0, 2], burst.K[1, 2]
    assert fx == fy == pytest.approx(0.82 * 160)
    assert (cx, cy) == (79.5, 59.5)


def test_depth_is_the_ray_cast_through_pixel_centres(burst):
    xs, ys = np.meshgrid(np.arange(160.0), np.arange(120.0))
    xy = np.stack([xs.ravel(), ys.ravel()], axis=1)
    points, _ = project_reference_points(burst, xy)
    np.testing.assert_allclose(points[:, 2].reshape(120, 160), burst.depth, rtol=1e-6)


def test_correspondences_are_exact(burst):
    rng = np.random.default_rng(0)
    xy_ref = rng.uniform([0, 0], [159, 119], (500, 2))
    points, xy = project_reference_points(burst, xy_ref)
    np.testing.assert_allclose(xy[0], xy_ref, atol=1e-9)
    for R, t, xy_i in zip(burst.cam_from_world_R, burst.cam_from_world_t, xy):
        np.testing.assert_allclose(project(burst.K, points @ R.T + t), xy_i, atol=1e-9)
    # Independent check: the ray back from frame i's pixel meets the scene at the same point.
    visible = reference_point_visibility(burst, points)
    assert visible[0].all() and 0.7 < visible.mean() < 1.0
    for R, centre, xy_i, seen in zip(burst.cam_from_world_R, burst.camera_centres, xy, visible):
        rays = pixel_rays(burst.K, xy_i[seen]) @ R  # rows R^T d
        t, _ = burst.scene.intersect(centre, rays)
        np.testing.assert_allclose(centre + t[:, None] * rays, points[seen], atol=1e-9)


def test_frames_agree_with_the_reference_at_true_correspondences(clean_burst):
    burst = clean_burst
    xy_ref = _interior_pixels(burst, np.random.default_rng(1), 400)
    points, xy = project_reference_points(burst, xy_ref)
    visible = reference_point_visibility(burst, points)
    col, row = xy_ref[:, 0].astype(int), xy_ref[:, 1].astype(int)
    for i in range(1, burst.n_frames):
        maps = xy[i].astype(np.float32)[:, None, :]
        sampled = cv2.remap(burst.clean[i], maps, None, cv2.INTER_LINEAR)[:, 0]
        expected = burst.reference_at_exposure[i][row, col]
        error = np.abs(sampled - expected)[visible[i]]
        assert np.median(error) < 0.01
        assert np.mean(error) < 0.02


def test_reference_at_exposure_of_frame_0_is_frame_0(clean_burst):
    np.testing.assert_array_equal(clean_burst.reference_at_exposure[0], clean_burst.clean[0])


def test_bracketed_exposure_cycle_and_clipping(clean_burst):
    burst = clean_burst
    np.testing.assert_array_equal(burst.ev, EV_CYCLE[: burst.n_frames])
    linear_median = np.median(burst.clean[0] ** 2.2)
    assert 0.15 < linear_median < 0.25
    brightest = burst.clean[np.argmax(burst.ev)]
    assert 0.0005 < (brightest >= 1.0).mean() < 0.5


def test_constant_exposure():
    burst = generate_burst(seed=2, bracketed=False, **SMALL)
    np.testing.assert_array_equal(burst.ev, np.zeros(6))
    np.testing.assert_array_equal(burst.exposure_gain, np.ones(6))


def test_noise_free_frames_are_the_quantised_clean_frames(clean_burst):
    np.testing.assert_array_equal(clean_burst.frames, np.round(clean_burst.clean * 255))


def test_noise_grows_with_sigma():
    def residual_std(sigma):
        burst = generate_burst(seed=4, sigma=sigma, **SMALL)
        return np.std(burst.frames.astype(np.float64) - np.round(burst.clean * 255))

    quantisation, low, high = residual_std(0.0), residual_std(0.02), residual_std(0.05)
    assert quantisation == 0.0
    assert 1.0 < low < high
    assert 2.0 < high / low < 3.0


def test_textures_are_in_range_and_rich_in_corners(burst):
    texture = random_texture(np.random.default_rng(7), 256, 0.004)
    assert texture.image.dtype == np.float32 and texture.image.shape == (256, 256, 3)
    assert 0.05 <= texture.image.min() and texture.image.max() <= 0.9
    grey = cv2.cvtColor(burst.frames[0], cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(grey, maxCorners=1000, qualityLevel=0.01, minDistance=5)
    assert len(corners) > 60  # of at most about 400 that fit 5 px apart


def test_texture_sampling_is_bilinear_and_mirrored():
    texture = random_texture(np.random.default_rng(8), 64, 0.01)
    image, last = texture.image, 63
    # Texel (col, row) sits at uv = ((col - 31.5) * 0.01, (row - 31.5) * 0.01).
    uv = (np.array([[10.0, 20.0], [10.5, 20.0], [-1.0, 5.0], [64.0, 5.0]]) - last / 2) * 0.01
    albedo = texture.sample(uv)
    np.testing.assert_allclose(albedo[0], image[20, 10], atol=1e-6)
    np.testing.assert_allclose(albedo[1], (image[20, 10] + image[20, 11]) / 2, atol=1e-6)
    np.testing.assert_allclose(albedo[2], image[5, 1], atol=1e-6)  # mirrored about column 0
    np.testing.assert_allclose(albedo[3], image[5, 62], atol=1e-6)  # mirrored about column 63


def test_to_burst_matches_the_frames(burst):
    as_input = burst.to_burst()
    np.testing.assert_allclose(as_input.images * 255, burst.frames, atol=1e-4)
    assert as_input.files[0] == "000.png" and as_input.reference == 0
    np.testing.assert_array_equal(as_input.K, burst.K)


def test_save_writes_frames_intrinsics_and_ground_truth(burst, tmp_path):
    burst.save(tmp_path)
    for i in range(burst.n_frames):
        png = cv2.imread(str(tmp_path / "frames" / f"{i:03d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(cv2.cvtColor(png, cv2.COLOR_BGR2RGB), burst.frames[i])
    intrinsics = json.loads((tmp_path / "intrinsics.json").read_text())
    assert intrinsics == {"fx": burst.K[0, 0], "fy": burst.K[1, 1], "cx": 79.5, "cy": 59.5, "width": 160, "height": 120}
    with np.load(tmp_path / "ground_truth.npz") as gt:
        np.testing.assert_array_equal(gt["depth"], burst.depth)
        np.testing.assert_array_equal(gt["cam_from_world_R"], burst.cam_from_world_R)
        np.testing.assert_array_equal(gt["cam_from_world_t"], burst.cam_from_world_t)
        np.testing.assert_array_equal(gt["ev"], burst.ev)
        np.testing.assert_array_equal(gt["K"], burst.K)
        np.testing.assert_allclose(gt["clean"] / 65535.0, burst.clean, atol=1e-5)
        np.testing.assert_allclose(gt["reference_at_exposure"] / 65535.0, burst.reference_at_exposure, atol=1e-5)
    summary = json.loads((tmp_path / "ground_truth.json").read_text())
    assert summary["seed"] == 3 and summary["sigma"] == 0.02 and len(summary["frames"]) == 7
    assert summary["depth_range_m"] == pytest.approx([burst.depth.min(), burst.depth.max()])


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="frames"):
        generate_burst(n_frames=1)
    with pytest.raises(ValueError, match="sigma"):
        generate_burst(sigma=-0.1, **SMALL)


def test_simulated_capture_doubles_linear_light_per_ev():
    from burstdepth.synth import simulate_capture

    images = np.random.default_rng(0).uniform(0.05, 0.6, (2, 8, 8, 3)).astype(np.float32)
    frames = simulate_capture(images, np.array([0.0, 1.0]), sigma=0.0).astype(np.float32) / 255.0
    np.testing.assert_allclose(frames[0], images[0], atol=0.5 / 255 + 1e-6)
    np.testing.assert_allclose(frames[1] ** 2.2, np.minimum(2.0 * images[1] ** 2.2, 1.0), atol=0.01)


# Scene kinds, photo textures and lens blur.

NEW_KINDS = ("far_wall", "thin", "clutter")


def _primitive_index(burst):
    """(H, W) index of the primitive each reference pixel centre sees (0: the background plane)."""
    width, height = burst.size
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    rays = pixel_rays(burst.K, np.stack([xs.ravel(), ys.ravel()], axis=1))
    return burst.scene.intersect(np.zeros(3), rays)[1].reshape(height, width)


def _steps(image):
    """(H-1, W-1) largest absolute difference of the grey level to the right and downwards neighbour."""
    grey = image.mean(axis=2)
    return np.maximum(np.abs(np.diff(grey, axis=1))[:-1], np.abs(np.diff(grey, axis=0))[:, :-1])


def _orientations(image):
    quarter_turns = [np.rot90(image, k) for k in range(4)]
    return quarter_turns + [turned[:, ::-1] for turned in quarter_turns]


def _photo(rng, size):
    """(S, S, 3) float32 smooth random 'photograph' whose red exceeds its green, its green its blue, everywhere."""
    lattice = rng.random((5, 5), dtype=np.float32)
    value = np.clip(cv2.resize(lattice, (size, size), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)
    return np.stack([0.55 + 0.4 * value, 0.35 + 0.15 * value, 0.05 + 0.1 * value], axis=-1).astype(np.float32)


@pytest.fixture(scope="module")
def kind_bursts():
    return {kind: generate_burst(seed=1, n_frames=2, width=160, height=120, sigma=0.0, scene_kind=kind)
            for kind in NEW_KINDS}


@pytest.fixture(scope="module")
def photos():
    rng = np.random.default_rng(0)
    return [_photo(rng, 64), _photo(rng, 48)]


# The frames and depth made before scene kinds, photo textures and lens blur existed: each frame's channel means
# (8-bit codes) and the depth's mean, least and largest (m). CPUs differ in floating point by an 8-bit rounding
# here and there (a hundredth of a code allows a hundred such pixels); a changed generator moves them by far more.
@pytest.mark.parametrize(("arguments", "channel_means", "depth_mean_min_max"), [
    (dict(seed=0, n_frames=4, width=96, height=72),
     [[122.8478, 115.3984, 118.6069], [89.6991, 84.2613, 86.5462], [168.6081, 158.3436, 162.566],
      [104.8255, 98.462, 101.1593]], (2.95176, 1.16372, 3.85958)),
    (dict(seed=7, n_frames=3, width=160, height=120, sigma=0.05, bracketed=False),
     [[118.553, 126.0744, 117.6208], [118.5961, 126.1257, 117.6511], [118.5797, 126.1553, 117.6859]],
     (3.24781, 1.24786, 3.95321)),
])
def test_default_bursts_are_unchanged(arguments, channel_means, depth_mean_min_max):
    burst = generate_burst(**arguments)
    frames = burst.frames.reshape(len(burst.frames), -1, 3).astype(np.float64)
    np.testing.assert_allclose(frames.mean(axis=1), channel_means, atol=0.01)
    depth = burst.depth
    np.testing.assert_allclose((depth.mean(), depth.min(), depth.max()), depth_mean_min_max, rtol=1e-5)


@pytest.mark.parametrize("kind", NEW_KINDS)
def test_scene_kinds_render_with_depth_in_range(kind_bursts, clean_burst, kind):
    burst = kind_bursts[kind]
    assert burst.scene_kind == kind and burst.depth.shape == (120, 160)
    assert 1.05 <= burst.depth.min() and burst.depth.max() <= 4.0
    assert burst.depth.max() - burst.depth.min() > 1.0
    assert (burst.clean > 0).all()  # every ray of every frame meets a surface
    assert len(np.unique(_primitive_index(burst))) >= 3  # the background and at least two things before it


def test_culling_keeps_every_hit(kind_bursts):
    rng = np.random.default_rng(2)
    for burst in kind_bursts.values():
        rays = pixel_rays(burst.K, rng.uniform([-20, -20], [180, 140], (20000, 2)))
        for origin in (np.zeros(3), burst.camera_centres[-1]):
            t, index = burst.scene.intersect(origin, rays)
            all_t = np.stack([primitive.intersect(origin, rays) for primitive in burst.scene.primitives])
            np.testing.assert_array_equal(t, all_t.min(axis=0))
            np.testing.assert_array_equal(index, all_t.argmin(axis=0))


@pytest.mark.parametrize("seed", range(3))
def test_far_wall_is_a_weakly_textured_wall_behind_near_objects(seed):
    burst = generate_burst(seed=seed, n_frames=2, width=128, height=96, sigma=0.0, scene_kind="far_wall")
    index = _primitive_index(burst)
    wall = index == 0
    assert 0.55 <= wall.mean() <= 0.85  # the near objects cover about 20-40 % of the view
    assert burst.depth[wall].min() > 2.5
    assert 1.1 - 1e-6 <= burst.depth[~wall].min() and burst.depth[~wall].max() <= 2.0 + 1e-6
    inside = cv2.erode(wall.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)[:-1, :-1]
    wall_steps = _steps(burst.clean[0])[inside]
    assert np.median(wall_steps) < 0.001  # flat, but for ...
    assert wall_steps.max() > 0.01  # ... thin lines


def test_thin_scenes_hold_poles_one_to_four_pixels_wide(kind_bursts):
    burst = kind_bursts["thin"]
    focal = burst.K[0, 0]
    poles = [k for k, primitive in enumerate(burst.scene.primitives) if isinstance(primitive, Box)
             and 2.0 * np.sort(primitive.half_size)[1] * focal / primitive.centre[2] <= 4.0 + 1e-6]
    widths = [2.0 * np.sort(burst.scene.primitives[k].half_size)[1] * focal / burst.scene.primitives[k].centre[2]
              for k in poles]
    assert 4 <= len(poles) <= 8 and min(widths) >= 1.0 - 1e-6
    assert np.isin(_primitive_index(burst), poles).sum() > 100  # seen at the pixel centres, over their length


def test_clutter_has_many_small_objects_at_mixed_depths(kind_bursts):
    primitives = kind_bursts["clutter"].scene.primitives[1:]
    assert 8 <= len(primitives) <= 14
    depths = [primitive.centre[2] for primitive in primitives]
    assert max(depths) - min(depths) > 1.0
    assert max(primitive.bounding_radius for primitive in primitives) < 0.5  # objects: up to about 1 m


def test_photo_textures_texture_every_surface(photos):
    arguments = dict(seed=2, n_frames=2, width=128, height=96, sigma=0.0)
    plain = generate_burst(**arguments)
    burst = generate_burst(**arguments, photo_textures=photos)
    assert burst.photo_textured
    np.testing.assert_array_equal(burst.depth, plain.depth)  # the same geometry
    candidates = [oriented for photo in photos for oriented in _orientations(photo_albedo(photo))]
    for primitive, procedural in zip(burst.scene.primitives, plain.scene.primitives):
        assert any(np.array_equal(primitive.texture.image, c) for c in candidates)
        assert primitive.texture.texel_size == procedural.texture.texel_size  # a texel per pixel where nearest
    red, green, blue = np.moveaxis(burst.reference_radiance, -1, 0)
    assert np.mean((red > green) & (green > blue)) > 0.99  # the photographs' colours (the shading is grey)


def test_far_wall_keeps_its_line_texture_with_photos(photos):
    arguments = dict(seed=2, n_frames=2, width=128, height=96, sigma=0.0, scene_kind="far_wall")
    plain = generate_burst(**arguments)
    burst = generate_burst(**arguments, photo_textures=photos)
    wall, *near = burst.scene.primitives
    np.testing.assert_array_equal(wall.texture.image, plain.scene.primitives[0].texture.image)
    candidates = [oriented for photo in photos for oriented in _orientations(photo_albedo(photo))]
    assert all(any(np.array_equal(p.texture.image, c) for c in candidates) for p in near)


def test_photo_albedo_is_linear_and_in_range(photos):
    albedo = photo_albedo(photos[0])
    assert albedo.dtype == np.float32 and albedo.shape == photos[0].shape
    assert 0.05 <= albedo.min() and albedo.max() <= 0.9
    np.testing.assert_allclose(albedo.mean(), (0.05 + 0.85 * photos[0] ** 2.2).mean(), rtol=1e-3)


def test_lens_blur_band_limits_the_images_and_keeps_the_rest():
    arguments = dict(seed=5, n_frames=2, width=128, height=96, sigma=0.0)
    sharp = generate_burst(**arguments)
    blurred = generate_burst(**arguments, lens_blur_px=1.0)
    np.testing.assert_array_equal(blurred.depth, sharp.depth)
    np.testing.assert_array_equal(blurred.cam_from_world_t, sharp.cam_from_world_t)
    expected = cv2.GaussianBlur(sharp.reference_radiance, (9, 9), 1.0)  # a kernel of 4 sigmas' radius
    np.testing.assert_allclose(blurred.reference_radiance[4:-4, 4:-4], expected[4:-4, 4:-4], atol=1e-5)
    assert blurred.reference_radiance.mean() == pytest.approx(sharp.reference_radiance.mean(), rel=0.01)
    for i in range(blurred.n_frames):
        high = [cv2.Laplacian(burst.clean[i], cv2.CV_32F).var() for burst in (sharp, blurred)]
        assert high[1] < 0.5 * high[0]
    np.testing.assert_array_equal(blurred.reference_at_exposure[0], blurred.clean[0])
    np.testing.assert_array_equal(blurred.frames, np.round(blurred.clean * 255))


@pytest.mark.parametrize(("arguments", "message"), [
    (dict(scene_kind="walls"), "objects, far_wall, thin, clutter"),
    (dict(lens_blur_px=-0.5), "lens_blur_px"),
    (dict(lens_blur_px=float("nan")), "lens_blur_px"),
    (dict(photo_textures=[]), "photo textures"),
    (dict(photo_textures=np.zeros((2, 16, 16, 3), np.float32)), "photo textures"),
    (dict(photo_textures=[np.zeros((16, 8, 3), np.float32)]), "square"),
    (dict(photo_textures=[np.zeros((16, 16, 4), np.float32)]), "square"),
    (dict(photo_textures=[np.zeros((4, 4, 3), np.float32)]), "square"),
    (dict(photo_textures=[np.zeros((16, 16, 3))]), "float32"),
    (dict(photo_textures=[np.full((16, 16, 3), 1.5, np.float32)]), r"\[0, 1\]"),
])
def test_bad_scene_arguments_are_refused(arguments, message):
    with pytest.raises(ValueError, match=message):
        generate_burst(**SMALL, **arguments)
