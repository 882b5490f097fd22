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


def test_scale_intrinsics_to_half_size():
    assert scale_intrinsics(K, (1080, 1920), (540, 960)) == (500.0, 500.0, 480.0, 270.0)
