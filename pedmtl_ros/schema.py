"""
The ``/pedestrians/intent`` table: one row per pedestrian, packed as ``sensor_msgs/PointCloud2``.

Defined here without ROS so that bags, the node and planners share one schema. ``x y z`` are
ground positions in metres in the camera optical frame (NaN when unknown), ``u_min .. v_max``
the box in source-image pixels, ``p_cross`` NaN while unknown, ``intent`` 0 not crossing, 1
crossing, 255 unknown.
"""

import numpy as np

INTENT_DTYPE = np.dtype({
    'names': ['x', 'y', 'z', 'u_min', 'v_min', 'u_max', 'v_max', 'score', 'p_cross', 'intent',
              'track_id'],
    'formats': ['<f4'] * 9 + ['u1', '<i4'],
    'offsets': [0, 4, 8, 12, 16, 20, 24, 28, 32, 36, 40],
    'itemsize': 44,
})
# sensor_msgs/PointField datatype constants
POINTFIELD_TYPES = {'<f4': 7, 'u1': 2, '<i4': 5}
# (name, offset, datatype, count) of every field, in order
INTENT_FIELDS = tuple((name, INTENT_DTYPE.fields[name][1],
                       POINTFIELD_TYPES[INTENT_DTYPE.fields[name][0].str.replace('|', '')], 1)
                      for name in INTENT_DTYPE.names)


def intent_table(count):
    """
    Allocate a table.

    :param count: the number of pedestrians
    :returns: a zeroed structured array of :data:`INTENT_DTYPE` with positions and
        ``p_cross`` NaN, ``intent`` 255 and ``track_id`` -1
    """
    table = np.zeros(count, dtype=INTENT_DTYPE)
    for name in ('x', 'y', 'z', 'p_cross'):
        table[name] = np.nan
    table['intent'] = 255
    table['track_id'] = -1
    return table
