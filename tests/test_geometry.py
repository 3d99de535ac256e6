import numpy as np
import pytest

from burstdepth.geometry.camera import intrinsics_matrix, pixel_rays, project
from burstdepth.geometry.rotation import first_order_rotation, rotation_angle, so3_exp, so3_log


def test_exp_is_orthonormal_and_log_inverts_it():
    rng = np.random.default_rng(0)
    r = rng.normal(scale=0.5, size=(100, 3))
    R = so3_exp(r)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(so3_log(R), r, atol=1e-10)


def test_exp_of_tiny_and_zero_vectors():
    assert np.array_equal(so3_exp(np.zeros(3)), np.eye(3))
    r = np.array([1e-10, -2e-10, 3e-10])
    assert np.allclose(so3_log(so3_exp(r)), r, rtol=1e-6, atol=0)


def test_first_order_model_error_grows_quadratically():
    axis = np.array([0.0, 1.0, 0.0])
    errors = [np.abs(first_order_rotation(a * axis) - so3_exp(a * axis)).max() for a in (0.01, 0.02)]
    assert errors[0] == pytest.approx(0.01**2 / 2, rel=1e-3)
    assert errors[1] / errors[0] == pytest.approx(4.0, rel=1e-2)


def test_rotation_angle():
    assert rotation_angle(so3_exp(np.array([0.0, 0.0, 0.3]))) == pytest.approx(0.3)


def test_project_unproject_round_trip():
    K = intrinsics_matrix(525.0, 520.0, 319.5, 239.5)
    xy = np.random.default_rng(1).uniform(0, 640, size=(50, 2))
    depth = np.linspace(1.0, 4.0, 50)[:, None]
    assert np.allclose(project(K, pixel_rays(K, xy) * depth), xy, atol=1e-10)
