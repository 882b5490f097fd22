"""
A camera stream through the engine: sampling by stamp, window resets, tracks and the table.

This is the node's per-frame logic without ROS, so that a bag replayed offline
(:mod:`pedmtl_ros.replay`) goes through exactly what ``detector_node`` runs. Each frame the
sampler (:class:`~pedmtl_ros.sampling.FrameSampler`) takes, bridges, resets on or skips;
taken frames go through the :class:`~pedmtl_ros.engine.StreamingEngine`, get track ids
(:class:`~pedmtl_ros.tracking.IoUTracker`) and ground positions, and come out as a
``/pedestrians/intent`` table (:data:`~pedmtl_ros.schema.INTENT_DTYPE`).
"""

from dataclasses import dataclass
import time

import numpy as np
from pedmtl_ros.geometry import (ground_points, PIE_CAMERA_HEIGHT_M, PIE_CAMERA_PITCH_DEG,
                                 PIE_INTRINSICS, PIE_SIZE, scale_intrinsics)
from pedmtl_ros.sampling import BRIDGE, FrameSampler, MAX_GAP_S, RESET, SKIP
from pedmtl_ros.schema import INTENT_DTYPE
from pedmtl_ros.tracking import IoUTracker


@dataclass(frozen=True)
class Camera:
    """
    What the ground positions need of the camera.

    :param intrinsics: ``(fx, fy, cx, cy)`` in pixels of ``size``
    :param size: ``(height, width)`` the intrinsics refer to
    :param height_m: the camera's height above the ground in metres
    :param pitch_deg: its pitch in degrees, negative tilting it down (PIE's convention)
    """

    intrinsics: tuple = PIE_INTRINSICS
    size: tuple = PIE_SIZE
    height_m: float = PIE_CAMERA_HEIGHT_M
    pitch_deg: float = PIE_CAMERA_PITCH_DEG


@dataclass(frozen=True)
class StreamFrame:
    """
    One frame the stream took.

    :param decision: the sampler's :data:`~pedmtl_ros.sampling.TAKE`, ``BRIDGE`` or ``RESET``
    :param reason: why it bridged or reset (empty for ``TAKE``)
    :param result: the engine's :class:`~pedmtl_ros.engine.FrameResult`
    :param table: the frame's ``/pedestrians/intent`` table
    :param engine_span: ``(start, end)`` of the engine's work on it, ``time.perf_counter()``
        seconds
    """

    decision: str
    reason: str
    result: object
    table: np.ndarray
    engine_span: tuple


def intent_rows(pedestrians, track_ids, camera, size):
    """
    Fill the ``/pedestrians/intent`` table of one frame.

    :param pedestrians: the engine's :class:`~pedmtl_ros.engine.PedestrianRecord` list
    :param track_ids: one track id per pedestrian
    :param camera: the :class:`Camera`
    :param size: ``(height, width)`` of the source image, whose pixels the boxes are in
    :returns: a structured array of :data:`~pedmtl_ros.schema.INTENT_DTYPE`, its padding
        bytes zero
    """
    table = np.zeros(len(pedestrians), dtype=INTENT_DTYPE)  # zeroed: the padding bytes too
    if not len(pedestrians):
        return table
    # filled in one go: right after the network, each numpy call on arrays this small costs
    # more than its arithmetic
    intrinsics = scale_intrinsics(camera.intrinsics, camera.size, size)
    xyz = ground_points([(p.box[0] + p.box[2]) / 2 for p in pedestrians],
                        [p.box[3] for p in pedestrians], intrinsics, camera.height_m,
                        camera.pitch_deg).tolist()
    table[:] = [(*position, *p.box, p.score, p.p_cross, p.intent, int(track_id))
                for p, position, track_id in zip(pedestrians, xyz, track_ids)]
    return table


class PedestrianStream:
    """
    Turn a camera's frames into ``/pedestrians/intent`` tables, as the node does.

    Counts, for diagnostics: ``processed`` frames, ``skipped`` by the rate, ``resets`` of the
    window after the first frame (and the last one's ``reset_reason``), gaps ``bridged``, and
    ``unknown_frames``, frames whose window was not full, so that every pedestrian in them
    has unknown intent.
    """

    def __init__(self, engine, fps, max_gap_s=MAX_GAP_S, tracker=None):
        """
        Start an empty stream.

        :param engine: the :class:`~pedmtl_ros.engine.StreamingEngine`
        :param fps: the rate frames are taken at (the checkpoint's training rate)
        :param max_gap_s: the longest gap the window bridges (:class:`FrameSampler`)
        :param tracker: an :class:`~pedmtl_ros.tracking.IoUTracker` (default: a new one)
        :raises ValueError: for a bad ``fps`` or ``max_gap_s``
        """
        self.engine = engine
        self.sampler = FrameSampler(fps, max_gap_s=max_gap_s)
        self.tracker = IoUTracker() if tracker is None else tracker
        self.processed = self.skipped = self.resets = self.bridged = self.unknown_frames = 0
        self.reset_reason = ''

    def due(self, stamp):
        """
        Tell whether a frame of this stamp would be taken (no state changes).

        :param stamp: the header stamp in seconds
        :returns: ``False`` when the rate would skip it
        """
        return self.sampler.due(stamp)

    def restart(self):
        """Forget the stream (window, sampler, tracks); the counts go on."""
        self.sampler.reset()
        self.engine.reset()
        self.tracker.reset()

    def feed(self, image, size, stamp, camera=Camera()):
        """
        Take one frame, or skip it.

        :param image: ``[H, W, 3]`` uint8 RGB (it may be decoded smaller than ``size``)
        :param size: ``(height, width)`` of the camera's image, whose pixels boxes are in
        :param stamp: its header stamp in seconds
        :param camera: the :class:`Camera` for ground positions
        :returns: a :class:`StreamFrame`, or ``None`` when the rate skips the frame
        """
        decision, reason = self.sampler.decide(stamp, tuple(size))
        if decision == SKIP:
            self.skipped += 1
            return None
        if decision == RESET:
            self.engine.reset()
            if reason != 'first frame':
                self.tracker.reset()
                self.resets += 1
                self.reset_reason = reason
        self.bridged += decision == BRIDGE
        start = time.perf_counter()
        result = self.engine.process(image, size)
        engine_span = (start, time.perf_counter())
        ids = self.tracker.update([p.box for p in result.pedestrians]).tolist()
        table = intent_rows(result.pedestrians, ids, camera, size)
        self.processed += 1
        self.unknown_frames += not result.intent_ready
        return StreamFrame(decision, reason, result, table, engine_span)
