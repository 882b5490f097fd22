"""The IoU/Kalman tracker and the id-switch count."""

import numpy as np
from pedmtl_ros import tracking
from pedmtl_ros.tracking import coasted_boxes, count_id_switches, iou_matrix, IoUTracker
import pytest


class _FullKalman:
    """The textbook filter: 8x8 state covariance, matrix gain, greedy IoU matching."""

    F = np.eye(8) + np.eye(8, k=4)
    H = np.eye(4, 8)

    def __init__(self, iou_threshold=0.3, max_missed=10):
        self.iou_threshold, self.max_missed = iou_threshold, max_missed
        self.tracks, self.next_id = [], 1

    @staticmethod
    def _z(box):
        x1, y1, x2, y2 = box
        return np.array([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1])

    def boxes(self):
        return np.array([[t['x'][0] - t['x'][2] / 2, t['x'][1] - t['x'][3] / 2,
                          t['x'][0] + t['x'][2] / 2, t['x'][1] + t['x'][3] / 2]
                         for t in self.tracks]).reshape(-1, 4)

    def update(self, boxes):
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        for t in self.tracks:
            t['x'] = self.F @ t['x']
            s = max(t['x'][3], 1.0) / 20.0
            t['P'] = self.F @ t['P'] @ self.F.T + np.diag([s] * 4 + [s / 4] * 4) ** 2
            t['x'][2:4] = np.maximum(t['x'][2:4], 1.0)
            t['missed'] += 1
        ids = np.zeros(len(boxes), np.int32)
        iou = iou_matrix(self.boxes(), boxes)
        pairs = sorted(((iou[t, d], t, d) for t in range(len(self.tracks))
                        for d in range(len(boxes)) if iou[t, d] >= self.iou_threshold),
                       reverse=True)
        used = set()
        for _, t, d in pairs:
            if t in used or ids[d]:
                continue
            used.add(t)
            track, z = self.tracks[t], self._z(boxes[d])
            r = np.eye(4) * (0.05 * max(z[3], 1.0)) ** 2
            k = track['P'] @ self.H.T @ np.linalg.inv(self.H @ track['P'] @ self.H.T + r)
            track['x'] = track['x'] + k @ (z - self.H @ track['x'])
            track['P'] = (np.eye(8) - k @ self.H) @ track['P']
            track['missed'] = 0
            ids[d] = track['id']
        self.tracks = [t for t in self.tracks if t['missed'] <= self.max_missed]
        for d in np.flatnonzero(ids == 0):
            z = self._z(boxes[d])
            scale = max(z[3], 1.0)
            self.tracks.append({'id': self.next_id, 'missed': 0,
                                'x': np.concatenate([z, np.zeros(4)]),
                                'P': np.diag([scale] * 4 + [10 * scale] * 2 + [scale] * 2)})
            ids[d] = self.next_id
            self.next_id += 1
        return ids


def _street(frames, people, seed):
    """Yield detections of people walking, with jitter, misses, and people coming and going."""
    rng = np.random.default_rng(seed)
    start = rng.uniform([0, 100], [600, 200], (people, 2))
    size = rng.uniform([15, 40], [40, 110], (people, 2))
    speed = rng.normal(0, 3, (people, 2))
    span = np.sort(rng.integers(0, frames, (people, 2)), axis=1)
    for f in range(frames):
        live = [p for p in range(people) if span[p, 0] <= f <= span[p, 1] + 3 and
                rng.random() > 0.15]
        xy = start[live] + f * speed[live]
        yield np.concatenate([xy, xy + size[live]], axis=1) + rng.normal(0, 1.5, (len(live), 4))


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


@pytest.mark.parametrize('people,seed', [(4, 0), (6, 1), (40, 2)])
def test_tracker_matches_the_full_kalman_filter(people, seed):
    # 40 people take the numpy IoU path (more than PAIRS_IN_PYTHON pairs), the others Python's
    tracker, reference = IoUTracker(), _FullKalman()
    for boxes in _street(60, people, seed):
        assert tracker.update(boxes).tolist() == reference.update(boxes).tolist()
        np.testing.assert_allclose(tracker.boxes(), reference.boxes(), rtol=1e-9, atol=1e-9)
    assert tracker.next_id == reference.next_id > people // 2


def test_tracker_iou_on_floats_equals_iou_matrix():
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 50, (30, 2))
    a = np.concatenate([a, a + rng.uniform(-5, 30, (30, 2))], axis=1)  # some boxes inverted
    b = a[::-1] + rng.normal(0, 4, a.shape)
    expected = iou_matrix(a, b)
    assert [[tracking._iou(p, q) for q in b.tolist()] for p in a.tolist()] == expected.tolist()


def test_coasted_boxes_follow_a_steady_walker_through_misses():
    # a box 10 px wide moving 2 px right a frame; the filter sees frames 0-5 and 9
    truth = np.array([[2.0 * i, 0, 2.0 * i + 10, 20] for i in range(12)])
    found = np.array([True] * 6 + [False] * 3 + [True] + [False] * 2)
    boxes = np.where(found[:, None], truth, np.nan)
    coasted = coasted_boxes(boxes, found)
    held = truth[[0, 1, 2, 3, 4, 5, 5, 5, 5, 9, 9, 9]]
    missed = ~found
    # through the misses it keeps walking: nearer the truth than holding the last box
    assert np.abs(coasted - truth)[missed].mean() < 0.5 * np.abs(held - truth)[missed].mean()
    assert np.all(np.diff(coasted[5:9, 0]) > 0)
    # before the first box, that box; without any, nothing
    later = np.array([False, False, True, True])
    assert coasted_boxes(truth[:4], later)[:3].tolist() == [truth[2].tolist()] * 3
    assert coasted_boxes(truth[:4], [False] * 4) is None
