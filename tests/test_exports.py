"""Exports other tools read: the COLMAP text model, PFM depth and the binary PLY point cloud."""

import numpy as np
import pytest

from burstdepth.exports import radial_model, read_pfm, write_colmap_model, write_pfm
from burstdepth.geometry.camera import intrinsics_matrix, pixel_rays, project
from burstdepth.geometry.distortion import distort_pixels
from burstdepth.geometry.rotation import so3_exp
from burstdepth.outputs import write_point_cloud
from burstdepth.types import Burst, Reconstruction, Tracks

WIDTH, HEIGHT = 64, 48


@pytest.fixture
def model():
    """A burst of 4 frames, its cameras and 30 tracked points (the last frame does not see point 0)."""
    rng = np.random.default_rng(0)
    K = intrinsics_matrix(60.0, 61.0, 31.5, 23.5)
    R = np.stack([np.eye(3)] + [so3_exp(rng.normal(0, 0.01, 3)) for _ in range(3)])
    t = np.concatenate([np.zeros((1, 3)), rng.normal(0, 0.02, (3, 3))])
    xy = rng.uniform([2, 2], [WIDTH - 3, HEIGHT - 3], (30, 2))
    inverse_depth = rng.uniform(0.3, 1.0, 30)
    world = pixel_rays(K, xy) / inverse_depth[:, None]
    seen = np.stack([project(K, world @ R_i.T + t_i) for R_i, t_i in zip(R, t)])
    inliers = np.ones((4, 30), bool)
    inliers[3, 0] = False
    reconstruction = Reconstruction(R, t, np.arange(30), xy, inverse_depth, inliers, 0.0, 0)
    tracks = Tracks(seen, np.ones((4, 30), bool), 0)
    images = rng.uniform(0, 1, (4, HEIGHT, WIDTH, 3)).astype(np.float32)
    burst = Burst(images, K, tuple(f"{i:03d}.png" for i in range(4)))
    return burst, tracks, reconstruction


def _read_colmap_text(folder):
    """An independent reader of COLMAP's text format (colmap.github.io/format.html): cameras, images, points."""
    def data_lines(name):
        return [line for line in (folder / name).read_text().splitlines() if not line.startswith("#")]

    cameras = {}
    for line in data_lines("cameras.txt"):
        camera_id, model, width, height, *params = line.split()
        cameras[int(camera_id)] = (model, int(width), int(height), [float(p) for p in params])
    images, lines = {}, data_lines("images.txt")
    for header, points in zip(lines[::2], lines[1::2]):
        image_id, qw, qx, qy, qz, tx, ty, tz, camera_id, name = header.split()
        values = points.split()
        observations = [(float(values[k]), float(values[k + 1]), int(values[k + 2])) for k in range(0, len(values), 3)]
        images[int(image_id)] = (np.array([float(q) for q in (qw, qx, qy, qz)]), np.array([float(tx), float(ty),
                                 float(tz)]), int(camera_id), name, observations)
    points = {}
    for line in data_lines("points3D.txt"):
        values = line.split()
        track = [(int(values[k]), int(values[k + 1])) for k in range(8, len(values), 2)]
        points[int(values[0])] = (np.array([float(v) for v in values[1:4]]), [int(v) for v in values[4:7]],
                                  float(values[7]), track)
    return cameras, images, points


def _quaternion_matrix(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_colmap_model_reads_back_with_the_same_poses_and_points(model, tmp_path):
    burst, tracks, reconstruction = model
    write_colmap_model(tmp_path, burst, tracks, reconstruction)
    cameras, images, points = _read_colmap_text(tmp_path)
    assert cameras == {1: ("PINHOLE", WIDTH, HEIGHT, [60.0, 61.0, 31.5, 23.5])}
    assert [images[i + 1][3] for i in range(4)] == list(burst.files)
    for i in range(4):
        q, t, camera_id, _, observations = images[i + 1]
        assert camera_id == 1
        np.testing.assert_allclose(_quaternion_matrix(q), reconstruction.cam_from_world_R[i], atol=1e-9)
        np.testing.assert_allclose(t, reconstruction.cam_from_world_t[i], atol=1e-12)
        assert len(observations) == (29 if i == 3 else 30)
        for x, y, point_id in observations:
            np.testing.assert_allclose((x, y), tracks.xy[i, point_id - 1], atol=1e-9)
    world = pixel_rays(burst.K, reconstruction.reference_xy) / reconstruction.inverse_depth[:, None]
    assert sorted(points) == list(range(1, 31))
    for point_id, (X, colour, error, track) in points.items():
        np.testing.assert_allclose(X, world[point_id - 1], rtol=1e-12)
        assert error < 1e-6  # the observations are exact projections
        assert len(track) == (3 if point_id == 1 else 4)
        for image_id, index in track:  # each track entry points at an observation of this point
            assert images[image_id][4][index][2] == point_id


def test_colmap_model_loads_in_pycolmap(model, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    burst, tracks, reconstruction = model
    write_colmap_model(tmp_path, burst, tracks, reconstruction)
    loaded = pycolmap.Reconstruction(str(tmp_path))
    assert (len(loaded.images), len(loaded.points3D)) == (4, 30)
    for i in range(4):
        pose = loaded.images[i + 1].cam_from_world()
        np.testing.assert_allclose(pose.rotation.matrix(), reconstruction.cam_from_world_R[i], atol=1e-9)
        np.testing.assert_allclose(pose.translation, reconstruction.cam_from_world_t[i], atol=1e-9)
    assert loaded.compute_mean_reprojection_error() < 1e-6


def test_radial_model_matches_our_distortion_within_its_stated_error():
    K = intrinsics_matrix(500.0, 500.0, 319.5, 239.5)
    distortion = (-0.12, 0.05)
    k1, k2, error_px = radial_model(K, distortion, (640, 480))
    assert error_px < 0.5
    pinhole = np.random.default_rng(1).uniform([0, 0], [639, 479], (200, 2))
    x, y = (pinhole[:, 0] - K[0, 2]) / K[0, 0], (pinhole[:, 1] - K[1, 2]) / K[1, 1]
    r2 = x * x + y * y
    factor = 1 + k1 * r2 + k2 * r2 * r2  # COLMAP RADIAL: pinhole -> distorted
    colmap = np.stack([K[0, 0] * x * factor + K[0, 2], K[1, 1] * y * factor + K[1, 2]], axis=1)
    assert np.abs(colmap - distort_pixels(K, distortion, pinhole)).max() <= error_px + 1e-9


def test_distorted_model_uses_radial_and_distorted_observations(model, tmp_path):
    burst, tracks, reconstruction = model
    distortion = (-0.1, 0.02)
    write_colmap_model(tmp_path, burst, tracks, reconstruction, distortion)
    cameras, images, _ = _read_colmap_text(tmp_path)
    assert cameras[1][0] == "RADIAL" and len(cameras[1][3]) == 5
    x, y, point_id = images[2][4][0]
    np.testing.assert_allclose((x, y), distort_pixels(burst.K, distortion, tracks.xy[1, point_id - 1]), atol=1e-9)


def test_pfm_round_trip_keeps_every_value(tmp_path):
    depth = np.random.default_rng(2).uniform(0.5, 4.0, (7, 5)).astype(np.float32)
    depth[0, 0] = 0.0
    write_pfm(tmp_path / "depth.pfm", depth)
    assert (tmp_path / "depth.pfm").read_bytes().startswith(b"Pf\n5 7\n-1.0\n")
    np.testing.assert_array_equal(read_pfm(tmp_path / "depth.pfm"), depth)


def test_point_cloud_reads_in_plyfile(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    K = intrinsics_matrix(50.0, 50.0, 3.5, 2.5)
    depth = np.full((6, 8), 2.0, np.float32)
    depth[0, 0] = 0.0  # unknown: skipped
    colours = np.random.default_rng(3).uniform(0, 1, (6, 8, 3)).astype(np.float32)
    keep = np.ones((6, 8), bool)
    keep[5, 7] = False
    n_points = write_point_cloud(tmp_path / "points.ply", depth, K, colours, keep)
    vertex = plyfile.PlyData.read(str(tmp_path / "points.ply"))["vertex"]
    assert n_points == len(vertex) == 46
    rows, cols = np.nonzero(keep & (depth > 0))
    expected = pixel_rays(K, np.stack([cols, rows], axis=1).astype(float)) * 2.0
    np.testing.assert_allclose(np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1), expected, rtol=1e-6)
    np.testing.assert_array_equal(vertex["red"], np.rint(colours[rows, cols, 0] * 255).astype(np.uint8))
