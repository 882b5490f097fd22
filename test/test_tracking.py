"""The IoU/Kalman tracker and the id-switch count."""

import numpy as np
from pedmtl_ros.tracking import count_id_switches, iou_matrix, IoUTracker
import pytest


def test_tracker_keeps_ids_of_moving_boxes():
    tracker = IoUTracker()
    ids = []
    for t in range(20):
        boxes = [[10 + 3 * t, 50, 40 + 3 * t, 120], [300 - 2 * t, 40, 330 - 2 * t, 110]]
        ids.append(tracker.update(boxes).tolist())
    assert all(frame == ids[0] for frame in ids)
    assert len(set(ids[0])) == 2


def test_tracker_bridges_short_misses_and_forgets_long_ones():
    tracker = IoUTracker(max_missed=2)
    first = tracker.update([[0, 0, 10, 20]])[0]
    tracker.update(np.zeros((0, 4)))
    assert tracker.update([[0, 0, 10, 20]])[0] == first
    for _ in range(3):
        tracker.update(np.zeros((0, 4)))
    assert tracker.update([[0, 0, 10, 20]])[0] != first


def test_tracker_new_ids_after_reset():
    tracker = IoUTracker()
    a = tracker.update([[0, 0, 10, 20]])[0]
    tracker.reset()
    assert tracker.update([[0, 0, 10, 20]])[0] != a


def test_count_id_switches():
    frames = [[('a', 1), ('b', 2)], [('a', 1), ('b', 3)], [('a', 1), ('b', 3)], [('a', 4)]]
    assert count_id_switches(frames) == 2


def test_iou_matrix_values():
    assert iou_matrix([[0, 0, 2, 2]], [[1, 1, 3, 3], [4, 4, 5, 5]]).tolist() == \
        [[pytest.approx(1 / 7), 0.0]]
