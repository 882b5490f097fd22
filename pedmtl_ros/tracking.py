"""A lightweight IoU tracker with a constant-velocity Kalman filter per track (no ROS)."""

import numpy as np


def iou_matrix(a, b):
    """
    Compute pairwise IoU of xyxy boxes.

    :param a: ``[P, 4]``
    :param b: ``[Q, 4]``
    :returns: ``[P, Q]``
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(axis=-1)
    area_a = np.clip(a[:, 2:] - a[:, :2], 0, None).prod(axis=-1)
    area_b = np.clip(b[:, 2:] - b[:, :2], 0, None).prod(axis=-1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


class _Track:
    """Kalman state ``[cx, cy, w, h, vcx, vcy, vw, vh]`` of one track."""

    F = np.eye(8) + np.eye(8, k=4)
    H = np.eye(4, 8)

    def __init__(self, track_id, box):
        x1, y1, x2, y2 = box
        self.id = track_id
        self.x = np.array([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1, 0, 0, 0, 0], float)
        scale = max(self.x[3], 1.0)
        self.P = np.diag([scale, scale, scale, scale, 10 * scale, 10 * scale, scale, scale])
        self.missed = 0
        self.hits = 1

    def _noise(self):
        s = max(self.x[3], 1.0) / 20.0
        return np.diag([s, s, s, s, s / 4, s / 4, s / 4, s / 4]) ** 2

    def predict(self):
        self.x = self.F @ self.x
        self.P = self.F @ self.P @ self.F.T + self._noise()
        self.x[2:4] = np.maximum(self.x[2:4], 1.0)

    def update(self, box):
        x1, y1, x2, y2 = box
        z = np.array([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1])
        r = np.diag([(0.05 * max(z[3], 1.0)) ** 2] * 4)
        s = self.H @ self.P @ self.H.T + r
        k = self.P @ self.H.T @ np.linalg.inv(s)
        self.x = self.x + k @ (z - self.H @ self.x)
        self.P = (np.eye(8) - k @ self.H) @ self.P
        self.missed = 0
        self.hits += 1

    def box(self):
        cx, cy, w, h = self.x[:4]
        return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


class IoUTracker:
    """Give detections stable ids: predict tracks, match greedily by IoU, age out the lost."""

    def __init__(self, iou_threshold=0.3, max_missed=10):
        """
        Create an empty tracker.

        :param iou_threshold: the least IoU between a predicted track and a detection to match
        :param max_missed: frames a track survives without a match
        :raises ValueError: for an IoU threshold outside (0, 1] or a negative ``max_missed``
        """
        if not 0 < iou_threshold <= 1 or max_missed < 0:
            raise ValueError(f'need 0 < iou_threshold <= 1 and max_missed >= 0, got '
                             f'{iou_threshold}, {max_missed}')
        self.iou_threshold = iou_threshold
        self.max_missed = max_missed
        self.tracks = []
        self.next_id = 1

    def reset(self):
        """Drop every track (ids keep counting up, so none is reused)."""
        self.tracks = []

    def update(self, boxes):
        """
        Advance one frame.

        :param boxes: ``[K, 4]`` xyxy detections of this frame
        :returns: ``[K]`` int32 track ids, in the order of ``boxes``
        """
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        for track in self.tracks:
            track.predict()
        ids = np.zeros(len(boxes), dtype=np.int32)
        unmatched = set(range(len(boxes)))
        if self.tracks and len(boxes):
            iou = iou_matrix([t.box() for t in self.tracks], boxes)
            pairs = sorted(((iou[t, d], t, d) for t in range(len(self.tracks))
                            for d in range(len(boxes)) if iou[t, d] >= self.iou_threshold),
                           reverse=True)
            used = set()
            for _, t, d in pairs:
                if t in used or d not in unmatched:
                    continue
                used.add(t)
                unmatched.discard(d)
                self.tracks[t].update(boxes[d])
                ids[d] = self.tracks[t].id
            for t, track in enumerate(self.tracks):
                if t not in used:
                    track.missed += 1
        else:
            for track in self.tracks:
                track.missed += 1
        self.tracks = [t for t in self.tracks if t.missed <= self.max_missed]
        for d in sorted(unmatched):
            track = _Track(self.next_id, boxes[d])
            self.next_id += 1
            self.tracks.append(track)
            ids[d] = track.id
        return ids


def count_id_switches(frames):
    """
    Count identity switches of predicted ids against ground-truth ids (CLEAR-MOT style).

    :param frames: per frame, a list of ``(gt_id, predicted_id)`` pairs of matched objects
    :returns: the number of times a ground-truth object's predicted id changed
    """
    last = {}
    switches = 0
    for pairs in frames:
        for gt_id, predicted in pairs:
            if gt_id in last and last[gt_id] != predicted:
                switches += 1
            last[gt_id] = predicted
    return switches
