"""Flat-ground geometry: a pixel's ground position in the camera optical frame."""

import math

import numpy as np

# PIE's calibration (camera_params/calibration_data.json) for 1920x1080 frames
PIE_INTRINSICS = (1004.8374471951423, 1004.3912782107128, 960.1025514993675, 573.5538287373604)
PIE_SIZE = (1080, 1920)
PIE_CAMERA_HEIGHT_M = 1.27
PIE_CAMERA_PITCH_DEG = -10.0


def scale_intrinsics(intrinsics, from_size, to_size):
    """
    Rescale ``fx, fy, cx, cy`` from one image size to another.

    :param intrinsics: ``(fx, fy, cx, cy)`` in pixels of ``from_size``
    :param from_size: ``(height, width)`` the intrinsics refer to
    :param to_size: ``(height, width)`` of the image in use
    :returns: ``(fx, fy, cx, cy)`` for ``to_size``
    """
    sy, sx = to_size[0] / from_size[0], to_size[1] / from_size[1]
    fx, fy, cx, cy = intrinsics
    return fx * sx, fy * sy, cx * sx, cy * sy


def ground_points(u, v, intrinsics, height_m, pitch_deg):
    """
    Intersect the rays through pixels with a flat ground plane.

    The camera sits ``height_m`` above the ground. ``pitch_deg`` follows PIE's calibration
    convention: negative tilts the optical axis down. Points at or above the horizon get NaN.

    :param u: ``[K]`` pixel columns
    :param v: ``[K]`` pixel rows (a box's bottom edge for a pedestrian's feet)
    :param intrinsics: ``(fx, fy, cx, cy)`` for the image
    :param height_m: camera height above the ground in metres
    :param pitch_deg: camera pitch in degrees (negative = down)
    :returns: ``[K, 3]`` float32 ``x, y, z`` in metres in the camera optical frame (x right,
        y down, z forward)
    """
    fx, fy, cx, cy = intrinsics
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    ray = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)  # [K, 3]
    down = math.radians(-pitch_deg)
    # the ray's downward component in a level frame; the ground lies height_m below
    drop = ray[:, 1] * math.cos(down) + ray[:, 2] * math.sin(down)
    with np.errstate(divide='ignore', invalid='ignore'):
        scale = np.where(drop > 1e-6, height_m / drop, np.nan)
    return (ray * scale[:, None]).astype(np.float32)
