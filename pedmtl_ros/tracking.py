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


# track-detection pairs up to which IoU is computed on Python floats, not with numpy
PAIRS_IN_PYTHON = 64


def _iou(a, b):
    # the IoU of two xyxy boxes, as iou_matrix computes it
    inter = max(min(a[2], b[2]) - max(a[0], b[0]), 0.0) * max(min(a[3], b[3]) -
                                                              max(a[1], b[1]), 0.0)
    union = (max(a[2] - a[0], 0.0) * max(a[3] - a[1], 0.0) +
             max(b[2] - b[0], 0.0) * max(b[3] - b[1], 0.0) - inter)
    return inter / max(union, 1e-12) if union > 0 else 0.0


class _Track:
    """
    One track: a constant-velocity Kalman filter over ``cx, cy, w, h``.

    The motion model moves each coordinate by its own velocity, and the process and
    measurement noises are diagonal, so the track's 8x8 covariance stays four independent
    2x2 blocks (a coordinate and its velocity); the track keeps just those.
    """

    __slots__ = ('id', 'missed', 'x', 'v', 'pp', 'pv', 'vv')

    def __init__(self, track_id, z):
        scale = max(z[3], 1.0)
        self.id = track_id
        self.missed = 0
        self.x = list(z)  # cx, cy, w, h
        self.v = [0.0] * 4  # their velocities per frame
        self.pp = [scale] * 4  # var(position)
        self.pv = [0.0] * 4  # cov(position, velocity)
        self.vv = [10 * scale, 10 * scale, scale, scale]  # var(velocity)

    def predict(self):
        x, v, pp, pv, vv = self.x, self.v, self.pp, self.pv, self.vv
        for i in range(4):
            x[i] += v[i]
        q = (max(x[3], 1.0) / 20.0) ** 2  # process noise of the positions (velocities: /16)
        for i in range(4):
            pp[i] += 2 * pv[i] + vv[i] + q
            pv[i] += vv[i]
            vv[i] += q / 16
        x[2], x[3] = max(x[2], 1.0), max(x[3], 1.0)

    def correct(self, z):
        x, v, pp, pv, vv = self.x, self.v, self.pp, self.pv, self.vv
        r = (0.05 * max(z[3], 1.0)) ** 2  # measurement noise
        for i in range(4):
            gain_p, gain_v = pp[i] / (pp[i] + r), pv[i] / (pp[i] + r)
            innovation = z[i] - x[i]
            x[i] += gain_p * innovation
            v[i] += gain_v * innovation
            vv[i] -= gain_v * pv[i]
            pp[i] *= 1 - gain_p
            pv[i] *= 1 - gain_p
        self.missed = 0

    def box(self):
        cx, cy, w, h = self.x
        return (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2)


class IoUTracker:
    """
    Give detections stable ids: predict tracks, match greedily by IoU, age out the lost.

    The node runs it on every frame right after the network. A street scene has a few tracks,
    and numpy calls on arrays that small cost several times the arithmetic, so the filters
    work on Python floats, and IoU goes to numpy only beyond :data:`PAIRS_IN_PYTHON` pairs.
    """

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

    def boxes(self):
        """
        Give the tracks' current boxes.

        :returns: ``[T, 4]`` xyxy
        """
        return np.array([t.box() for t in self.tracks], dtype=np.float64).reshape(-1, 4)

    def _candidates(self, predicted, boxes):
        # (iou, track, detection) of every pair at or above the threshold
        if len(predicted) * len(boxes) <= PAIRS_IN_PYTHON:
            return [(iou, t, d) for t, a in enumerate(predicted) for d, b in enumerate(boxes)
                    for iou in (_iou(a, b),) if iou >= self.iou_threshold]
        iou = iou_matrix(predicted, boxes)  # [T, K]
        t, d = np.nonzero(iou >= self.iou_threshold)
        return list(zip(iou[t, d].tolist(), t.tolist(), d.tolist()))

    def update(self, boxes):
        """
        Advance one frame.

        :param boxes: ``[K, 4]`` xyxy detections of this frame
        :returns: ``[K]`` int32 track ids, in the order of ``boxes``
        """
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4).tolist()
        z = [((x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1) for x1, y1, x2, y2 in boxes]
        for track in self.tracks:
            track.predict()
            track.missed += 1
        ids = [0] * len(boxes)
        pairs = sorted(self._candidates([t.box() for t in self.tracks], boxes), reverse=True)
        used = set()
        for _, t, d in pairs:
            if t in used or ids[d]:
                continue
            used.add(t)
            self.tracks[t].correct(z[d])
            ids[d] = self.tracks[t].id
        self.tracks = [t for t in self.tracks if t.missed <= self.max_missed]
        for d in range(len(boxes)):
            if not ids[d]:
                self.tracks.append(_Track(self.next_id, z[d]))
                ids[d] = self.next_id
                self.next_id += 1
        return np.array(ids, dtype=np.int32)


def coasted_boxes(boxes, found):
    """
    Run one known track's filter over its frames, coasting through those without a box.

    The track is the one :class:`IoUTracker` keeps, its identity given (an oracle's): each
    frame predicts, and a frame with a box corrects. Frames before the first box take it.

    :param boxes: ``[n, 4]`` xyxy, read where ``found``
    :param found: ``[n]`` bool, the frames that have a box
    :returns: ``[n, 4]`` xyxy, the filter's box after each frame, or ``None`` when no frame
        has one
    """
    found = np.asarray(found, dtype=bool)
    if not found.any():
        return None
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    z = [((x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1) for x1, y1, x2, y2 in boxes.tolist()]
    first = int(np.argmax(found))
    out = np.empty_like(boxes)
    out[:first + 1] = boxes[first]
    track = _Track(0, z[first])
    for i in range(first + 1, len(boxes)):
        track.predict()
        if found[i]:
            track.correct(z[i])
        out[i] = track.box()
    return out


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
