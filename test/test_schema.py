"""The /pedestrians/intent table: its layout pinned by hand, by the README, and on the wire."""

import contextlib
import io
import math
import re
import struct

import numpy as np
from pedmtl_ros.ros.conversions import make_header, table_to_cdr, table_to_cloud
from pedmtl_ros.schema import INTENT_DTYPE, INTENT_FIELDS, intent_table
from ros_harness import REPO

# written out by hand: (name, offset, PointField datatype: FLOAT32 7, UINT8 2, INT32 5)
PINNED = [('x', 0, 7), ('y', 4, 7), ('z', 8, 7), ('u_min', 12, 7), ('v_min', 16, 7),
          ('u_max', 20, 7), ('v_max', 24, 7), ('score', 28, 7), ('p_cross', 32, 7),
          ('intent', 36, 2), ('track_id', 40, 5)]
ROW = struct.Struct('<9fB3xi')  # 44 bytes, little-endian, 3 bytes of padding after intent
README_TYPES = {'float32': 7, 'uint8': 2, 'int32': 5}


def _golden_table():
    table = intent_table(2)
    table[0] = (1.5, 0.25, 12.0, 10, 20, 30, 90, 0.75, 0.875, 1, 7)
    table[1] = (math.nan, math.nan, math.nan, 100, 5, 140, 60, 0.5, math.nan, 255, -3)
    return table


def test_schema_fields_are_the_pinned_layout():
    assert [(n, o, d, c) for n, o, d, c in INTENT_FIELDS] == [p + (1,) for p in PINNED]
    assert INTENT_DTYPE.itemsize == ROW.size == 44


def test_schema_matches_the_readme_table():
    text = (REPO / 'README.md').read_text()
    section = text[text.index('### `/pedestrians/intent`'):]
    section = section[:section.index('Python (numpy only')]
    assert 'point_step` 44' in section and 'little-endian' in section
    rows = re.findall(r'^\| ((?:`\w+` ?)+) \| ([\d, ]+) \| (\w+) \|', section, re.M)
    documented = [(name, int(offset), README_TYPES[kind])
                  for names, offsets, kind in rows
                  for name, offset in zip(re.findall(r'`(\w+)`', names), offsets.split(','))]
    assert documented == PINNED


def test_schema_table_bytes_decode_with_the_pinned_struct():
    table = _golden_table()
    rows = list(ROW.iter_unpack(table.tobytes()))
    assert rows[0] == (1.5, 0.25, 12.0, 10.0, 20.0, 30.0, 90.0, 0.75, 0.875, 1, 7)
    assert rows[1][3:8] == (100.0, 5.0, 140.0, 60.0, 0.5) and rows[1][9:] == (255, -3)
    assert all(math.isnan(v) for v in rows[1][:3] + rows[1][8:9])
    raw = table.tobytes()
    assert raw[37:40] == raw[44 + 37:44 + 40] == bytes(3)  # intent_table zeroes the padding


def test_schema_intent_table_starts_unknown():
    table = intent_table(3)
    assert np.isnan(table['x']).all() and np.isnan(table['p_cross']).all()
    assert (table['intent'] == 255).all() and (table['track_id'] == -1).all()
    assert (table['u_min'] == 0).all() and (table['score'] == 0).all()


def test_schema_cloud_on_the_wire_is_the_golden_table():
    # the node's serialised cloud, read back by rosbags (an independent CDR reader)
    from rosbags.typesys import get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    table = _golden_table()
    cloud = store.deserialize_cdr(bytes(table_to_cdr(table, make_header(3.25, 'cam'))),
                                  'sensor_msgs/msg/PointCloud2')
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == \
        [p + (1,) for p in PINNED]
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step) == (1, 2, 44, 88)
    assert not cloud.is_bigendian and not cloud.is_dense
    assert (cloud.header.stamp.sec, cloud.header.stamp.nanosec) == (3, 250_000_000)
    assert cloud.header.frame_id == 'cam'
    assert bytes(cloud.data) == table.tobytes()


def test_schema_readme_planner_snippet_reads_the_nodes_cloud():
    text = (REPO / 'README.md').read_text()
    section = text[text.index('Python (numpy only'):]
    code = section[section.index('```python') + len('```python'):section.index('```\n', 10)]
    scope = {}
    exec(compile(code, 'README.md', 'exec'), scope)
    cloud = table_to_cloud(_golden_table(), make_header(1.0, 'cam'))
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        scope['on_intent'](cloud)
    assert printed.getvalue().split() == ['7', '12.0', '0.875']  # the one crossing pedestrian
