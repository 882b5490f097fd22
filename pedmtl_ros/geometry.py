"""Flat-ground geometry: a pixel's ground position in the camera optical frame."""

import math

import numpy as np

# PIE's calibration (camera_params/calibration_data.json) for 1920x1080 frames
PIE_INTRINSICS = (1004.8374471951423, 1004.3912782107128, 960.1025514993675, 573.5538287373604)
PIE_SIZE = (1080, 1920)
PIE_CAMERA_HEIGHT_M = 1.27
PIE_CAMERA_PITCH_DEG = -10.0
PIE_DISTORTION = (-0.02748054291929438, -0.007055051080370751, -0.039625194298025156,
                  0.019310795479533783)


def read_calibration(path):
    """
    Read a PIE ``calibration_data.json``.

    :param path: the file
    :returns: ``{'intrinsics': (fx, fy, cx, cy), 'size': (height, width), 'distortion':
        (k1..k4), 'height_m': h, 'pitch_deg': p}``
    :raises InputError: when it is missing or lacks a field
    """
    import json
    from pedmtl_ros.errors import InputError
    try:
        data = json.loads(open(path, encoding='utf-8').read())
        k = data['K']
        return {'intrinsics': (float(k[0][0]), float(k[1][1]), float(k[0][2]), float(k[1][2])),
                'size': (int(data['dim'][1]), int(data['dim'][0])),
                'distortion': tuple(float(d[0]) for d in data['D']),
                'height_m': float(data['cam_height_mm']) / 1000.0,
                'pitch_deg': float(data['cam_pitch_deg'])}
    except OSError as exc:
        raise InputError(str(path), f'cannot read calibration ({exc.strerror})') from None
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise InputError(str(path), f'bad calibration JSON ({exc!r})') from None


PIE_CALIBRATION = {'intrinsics': PIE_INTRINSICS, 'size': PIE_SIZE, 'distortion': PIE_DISTORTION,
                   'height_m': PIE_CAMERA_HEIGHT_M, 'pitch_deg': PIE_CAMERA_PITCH_DEG}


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
    # on Python floats: the node calls this right after the network for a few pedestrians,
    # where each numpy call costs more than the arithmetic (0.09 -> 0.03 ms for three)
    fx, fy, cx, cy = intrinsics
    down = math.radians(-pitch_deg)
    cos_down, sin_down = math.cos(down), math.sin(down)
    points = []
    for column, row in zip(np.asarray(u, np.float64).tolist(), np.asarray(v, np.float64).tolist()):
        x, y = (column - cx) / fx, (row - cy) / fy  # the ray (x, y, 1)
        # its downward component in a level frame; the ground lies height_m below
        drop = y * cos_down + sin_down
        scale = height_m / drop if drop > 1e-6 else math.nan
        points.append((x * scale, y * scale, scale))
    return np.array(points, dtype=np.float32).reshape(-1, 3)
