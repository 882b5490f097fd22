"""Flat-ground back-projection."""

import math

import numpy as np
from pedmtl_ros.geometry import ground_points, scale_intrinsics
import pytest

K = (1000.0, 1000.0, 960.0, 540.0)


def test_ground_points_level_camera_known_distance():
    # level camera 1.5 m up: a pixel 100 rows below the centre is 15 m ahead
    xyz = ground_points([960.0, 1060.0], [640.0, 640.0], K, 1.5, 0.0)
    np.testing.assert_allclose(xyz[0], [0.0, 1.5, 15.0], rtol=1e-6)
    np.testing.assert_allclose(xyz[1], [1.5, 1.5, 15.0], rtol=1e-6)


def test_ground_points_pitched_camera_principal_ray():
    # pitched 10 degrees down, the optical axis meets the ground at h / sin(10 deg)
    xyz = ground_points([960.0], [540.0], K, 1.27, -10.0)[0]
    assert np.linalg.norm(xyz) == pytest.approx(1.27 / math.sin(math.radians(10)), rel=1e-5)
    assert xyz[0] == pytest.approx(0.0) and xyz[1] == pytest.approx(0.0, abs=1e-5)


def test_ground_points_above_horizon_is_nan():
    xyz = ground_points([960.0], [400.0], K, 1.5, 0.0)
    assert np.isnan(xyz).all()


def test_ground_points_lie_on_their_rays_and_the_ground_for_arrays_and_lists():
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 1920, 50), rng.uniform(0, 1080, 50)
    height, pitch = 1.27, -10.0
    xyz = ground_points(u, v, K, height, pitch)
    assert xyz.shape == (50, 3) and xyz.dtype == np.float32
    np.testing.assert_array_equal(ground_points(u.tolist(), v.tolist(), K, height, pitch), xyz)
    down = math.radians(-pitch)
    found = ~np.isnan(xyz[:, 2])
    assert 0 < found.sum() < 50  # some pixels above the horizon
    x, y, z = xyz[found].T.astype(np.float64)
    np.testing.assert_allclose(x / z, (u[found] - K[2]) / K[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(y / z, (v[found] - K[3]) / K[1], rtol=1e-5, atol=1e-6)
    # height below the camera in a level frame
    np.testing.assert_allclose(y * math.cos(down) + z * math.sin(down), height, rtol=1e-5)
    assert (z > 0).all() and np.isnan(xyz[~found]).all()
    assert ground_points([], [], K, height, pitch).shape == (0, 3)


def test_scale_intrinsics_to_half_size():
    assert scale_intrinsics(K, (1080, 1920), (540, 960)) == (500.0, 500.0, 480.0, 270.0)
