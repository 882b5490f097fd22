"""
``detector_node``'s parameters: defaults, descriptions, ranges, choices and their check.

The model's shape comes from the checkpoint; these are the runtime's knobs. Those in
:data:`RUNTIME_PARAMETERS` take effect from the next frame when set on a running node; the
others are read once, at startup, and are read-only after it.
"""

import re

from pedmtl_ros.errors import ConfigError
from pedmtl_ros.geometry import PIE_CAMERA_HEIGHT_M, PIE_CAMERA_PITCH_DEG, PIE_INTRINSICS
from pedmtl_ros.sampling import MAX_GAP_S
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)

# images the input history holds while the worker runs a frame: the worker drains them after
# each frame, keeps the newest and counts the others as dropped (at 70 ms a frame, 10 covers
# cameras up to 140 Hz)
INPUT_DEPTH = 10
TRANSPORTS = ('auto', 'raw', 'compressed')
RELIABILITIES = ('best_effort', 'reliable')
PRECISIONS = ('fp32', 'bf16')
DEVICES = ('cpu', 'cuda', 'cuda:N')

# name -> (default, description, range or choices)
PARAMETERS = {
    'autostart': (True, 'configure and activate at startup; false waits for a lifecycle '
                        'manager', None),
    'checkpoint': ('', 'safetensors checkpoint; empty = the shipped demo weights', None),
    'device': ('cpu', 'torch device', DEVICES),
    'input_topic': ('camera/image_raw', 'camera image topic; the compressed transport adds '
                                        '/compressed', None),
    'transport': ('auto', 'auto = whichever of raw and compressed arrives first', TRANSPORTS),
    'camera_info_topic': ('camera/camera_info', 'sensor_msgs/CameraInfo for intrinsics; '
                                                'empty = the fx/fy/cx/cy parameters', None),
    'reliability': ('best_effort', f'input QoS reliability (keep last {INPUT_DEPTH})',
                    RELIABILITIES),
    'conf_threshold': (0.25, 'minimum detection score', (0.0, 1.0)),
    'nms_threshold': (0.45, 'NMS IoU threshold (1.0 disables suppression)', (0.0, 1.0)),
    'intent_threshold': (0.5, 'p_cross at or above which intent is crossing', (0.0, 1.0)),
    'max_gap_s': (MAX_GAP_S, 'longest gap between frames that keeps the intention window; a '
                             'longer one resets it', (0.01, 60.0)),
    'camera_height': (PIE_CAMERA_HEIGHT_M, 'camera height above the ground in metres',
                      (0.1, 10.0)),
    'camera_pitch': (PIE_CAMERA_PITCH_DEG, 'camera pitch in degrees, negative = down (PIE)',
                     (-45.0, 45.0)),
    'fx': (PIE_INTRINSICS[0], 'focal length x in pixels at 1920x1080 (without CameraInfo)',
           (1.0, 1e5)),
    'fy': (PIE_INTRINSICS[1], 'focal length y in pixels at 1920x1080', (1.0, 1e5)),
    'cx': (PIE_INTRINSICS[2], 'principal point x in pixels at 1920x1080', (0.0, 1e5)),
    'cy': (PIE_INTRINSICS[3], 'principal point y in pixels at 1920x1080', (0.0, 1e5)),
    'processing_rate': (0.0, "frames per second taken by stamp; 0 = the checkpoint's "
                             'training rate', (0.0, 240.0)),
    'optimize': (True, 'the optimized CPU path (folded, prepacked, rolling windows); equal to '
                       'the reference within 1e-4', None),
    'precision': ('fp32', 'with optimize: the detector in fp32, or bf16 on CPUs with AMX or '
                          'AVX-512 BF16', PRECISIONS),
    'lookahead': (True, 'with optimize: advance the windows under way between frames, off '
                        'the latency path', None),
    'reduced_decode': (True, 'decode a large JPEG at 1/2, 1/4 or 1/8 where that still covers '
                             'the network input', None),
    'max_image_side': (8192, 'largest accepted image width or height', (1, 65536)),
    'warn_throttle_s': (5.0, 'seconds between repeated warnings of one kind', (0.0, 3600.0)),
    'stale_after_s': (1.0, 'seconds without input before diagnostics report stale input',
                      (0.01, 3600.0)),
}

# the runtime knobs: `ros2 param set` changes them in a running node, from its next frame
RUNTIME_PARAMETERS = frozenset({
    'conf_threshold', 'nms_threshold', 'intent_threshold', 'max_gap_s', 'camera_height',
    'camera_pitch', 'fx', 'fy', 'cx', 'cy', 'reduced_decode', 'max_image_side',
    'warn_throttle_s', 'stale_after_s'})


def descriptor(name, default, description, limits):
    """
    Build a parameter's descriptor: its type, description, range or choices, read-only flag.

    :param name: the parameter
    :param default: its default (its type is the parameter's)
    :param description: one line
    :param limits: ``(low, high)``, a tuple of choices, or ``None``
    :returns: an ``rcl_interfaces/ParameterDescriptor``
    """
    result = ParameterDescriptor(name=name, description=description,
                                 read_only=name not in RUNTIME_PARAMETERS)
    if isinstance(limits, tuple) and isinstance(limits[0], str):
        result.additional_constraints = 'one of: ' + ', '.join(limits)
    elif isinstance(default, bool):
        pass
    elif isinstance(default, float) and limits:
        result.floating_point_range = [FloatingPointRange(from_value=float(limits[0]),
                                                          to_value=float(limits[1]))]
    elif isinstance(default, int) and limits:
        result.integer_range = [IntegerRange(from_value=limits[0], to_value=limits[1], step=1)]
    result.type = {bool: ParameterType.PARAMETER_BOOL, str: ParameterType.PARAMETER_STRING,
                   float: ParameterType.PARAMETER_DOUBLE,
                   int: ParameterType.PARAMETER_INTEGER}[type(default)]
    return result


def check_choices(values):
    """
    Refuse a parameter set to a value outside its choices.

    :param values: ``{name: value}`` of the node's parameters
    :raises ConfigError: one line naming the parameter, its value and the valid values
    """
    for name, (_, _, limits) in PARAMETERS.items():
        if not (isinstance(limits, tuple) and isinstance(limits[0], str)):
            continue
        value = values[name]
        if name == 'device':  # 'cuda:N' stands for an index
            valid = value in ('cpu', 'cuda') or re.fullmatch(r'cuda:\d+', value)
        else:
            valid = value in limits
        if not valid:
            raise ConfigError(f'parameter {name}', f'{value!r} is not one of '
                                                   f'{", ".join(limits)}')
