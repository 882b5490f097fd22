"""
What ``detector_node`` draws: the annotated image and RViz markers of a frame's table.

Both are built only while someone subscribes to them.
"""

import math

import cv2
from geometry_msgs.msg import Point
import numpy as np
from pedmtl_ros.config import INTENT_CROSSING, INTENT_UNKNOWN
from visualization_msgs.msg import Marker, MarkerArray


def annotate(rgb, table):
    """
    Draw boxes coloured by intention with ``cross 0.87`` labels.

    :param rgb: ``[H, W, 3]`` uint8 RGB
    :param table: the frame's intent table
    :returns: a new ``[H, W, 3]`` uint8 RGB image
    """
    out = np.ascontiguousarray(rgb.copy())
    colours = {INTENT_CROSSING: (230, 40, 40), 0: (40, 200, 40), INTENT_UNKNOWN: (200, 200, 40)}
    for row in table:
        colour = colours.get(int(row['intent']), (200, 200, 200))
        p1 = (int(row['u_min']), int(row['v_min']))
        cv2.rectangle(out, p1, (int(row['u_max']), int(row['v_max'])), colour, 2)
        label = ('? ' if math.isnan(row['p_cross']) else
                 f'{"cross" if row["intent"] == INTENT_CROSSING else "stay"} '
                 f'{row["p_cross"]:.2f}') + f' #{int(row["track_id"])}'
        cv2.putText(out, label, (p1[0], max(p1[1] - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    colour, 1, cv2.LINE_AA)
    return out


def markers(table, header):
    """
    Build RViz markers: a cylinder per pedestrian with a known position, and its label.

    :param table: the frame's intent table
    :param header: the source image's header
    :returns: a ``visualization_msgs/MarkerArray`` (starting with a DELETEALL)
    """
    array = MarkerArray(markers=[Marker(header=header, action=Marker.DELETEALL)])
    for index, row in enumerate(table):
        if not np.isfinite([row['x'], row['y'], row['z']]).all():
            continue
        crossing = int(row['intent']) == INTENT_CROSSING
        body = Marker(header=header, ns='pedestrians', id=2 * index, type=Marker.CYLINDER,
                      action=Marker.ADD)
        body.pose.position = Point(x=float(row['x']), y=float(row['y']) - 0.85,
                                   z=float(row['z']))
        body.pose.orientation.x = 0.7071068
        body.pose.orientation.w = 0.7071068  # the cylinder's axis along optical -y (up)
        body.scale.x = body.scale.y = 0.5
        body.scale.z = 1.7
        body.color.r, body.color.g, body.color.b, body.color.a = \
            ((0.9, 0.15, 0.15, 0.8) if crossing else (0.15, 0.8, 0.15, 0.8))
        text = Marker(header=header, ns='pedestrian_labels', id=2 * index + 1,
                      type=Marker.TEXT_VIEW_FACING, action=Marker.ADD)
        text.pose.position = Point(x=float(row['x']), y=float(row['y']) - 2.0,
                                   z=float(row['z']))
        text.scale.z = 0.4
        text.color.r = text.color.g = text.color.b = text.color.a = 1.0
        text.text = (f'#{int(row["track_id"])} ' +
                     ('?' if math.isnan(row['p_cross']) else f'cross {row["p_cross"]:.2f}'))
        array.markers += [body, text]
    return array
