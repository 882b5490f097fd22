"""The node's per-frame logic without ROS: sampling, resets, tracks and the intent table."""

import math

from pedmtl_ros.engine import FrameResult, PedestrianRecord
from pedmtl_ros.sampling import BRIDGE, RESET, TAKE
from pedmtl_ros.schema import INTENT_DTYPE
from pedmtl_ros.stream import Camera, intent_rows, PedestrianStream
from pedmtl_ros.tracking import IoUTracker
import pytest


def _record(box, p_cross=0.8, intent=1, score=0.9):
    return PedestrianRecord(tuple(box), score, p_cross, intent, (0, 0, 0))


def test_intent_rows_put_the_feet_on_the_ground_by_hand():
    # fx = fy = 100, principal point (50, 50), camera 1 m up, level: a foot ray through row
    # v meets the ground at z = 100 / (v - 50), x = z (u - 50) / 100, y = 1
    camera = Camera((100.0, 100.0, 50.0, 50.0), (100, 100), 1.0, 0.0)
    peds = [_record((40, 20, 60, 150)), _record((70, 10, 90, 100), math.nan, 255, 0.5)]
    table = intent_rows(peds, [7, 9], camera, (100, 100))
    assert table.dtype == INTENT_DTYPE
    assert [tuple(map(float, row[['x', 'y', 'z']].item())) for row in table] == \
        [pytest.approx((0.0, 1.0, 1.0)), pytest.approx((0.6, 1.0, 2.0))]
    assert table['u_min'].tolist() == [40, 70] and table['v_max'].tolist() == [150, 100]
    assert table['score'].tolist() == pytest.approx([0.9, 0.5])
    assert table['p_cross'][0] == pytest.approx(0.8) and math.isnan(table['p_cross'][1])
    assert table['intent'].tolist() == [1, 255] and table['track_id'].tolist() == [7, 9]
    # the three bytes after intent are padding, and zero
    raw = table.tobytes()
    assert raw[37:40] == raw[44 + 37:44 + 40] == bytes(3)


def test_intent_rows_scale_the_intrinsics_to_the_image():
    # the same camera, its image twice the size the intrinsics were given at
    camera = Camera((100.0, 100.0, 50.0, 50.0), (100, 100), 1.0, 0.0)
    table = intent_rows([_record((80, 40, 120, 300))], [1], camera, (200, 200))
    assert tuple(map(float, table[0][['x', 'y', 'z']].item())) == pytest.approx((0.0, 1.0, 1.0))


def test_intent_rows_of_no_pedestrians_is_an_empty_table():
    table = intent_rows([], [], Camera(), (360, 640))
    assert table.dtype == INTENT_DTYPE and len(table) == 0


class FakeEngine:
    """An engine whose window fills after ``length`` frames: one pedestrian a frame."""

    def __init__(self, length):
        self.length = length
        self.frames = self.resets = 0
        self.calls = []  # (image, size) of every frame processed

    def reset(self):
        self.frames = 0
        self.resets += 1

    def process(self, image, size):
        self.calls.append((image, size))
        self.frames += 1
        ready = self.frames >= self.length
        record = _record((10, 10, 20, 40), 0.7 if ready else math.nan, 1 if ready else 255)
        return FrameResult((record,), None, ready, self.frames, {})


def test_pedestrian_stream_bridges_short_gaps_and_resets_on_long_ones():
    engine = FakeEngine(length=3)
    stream = PedestrianStream(engine, fps=10.0, max_gap_s=0.5)
    stamps = [0.0, 0.1, 0.2, 0.5, 0.533, 0.6, 1.3, 1.4, 1.5]
    frames = [stream.feed(None, (40, 60), stamp) for stamp in stamps]
    decisions = [None if f is None else f.decision for f in frames]
    assert decisions == [RESET, TAKE, TAKE, BRIDGE, None, TAKE, RESET, TAKE, TAKE]
    assert frames[6].reason == 'gap of 0.700 s (> max_gap_s 0.5 s)'
    assert (stream.processed, stream.skipped, stream.resets, stream.bridged) == (8, 1, 1, 1)
    assert stream.reset_reason == frames[6].reason
    # the bridged gap kept the window: intent stays known; the reset empties it for 2 frames
    intents = [int(f.table['intent'][0]) for f in frames if f is not None]
    assert intents == [255, 255, 1, 1, 1, 255, 255, 1]
    assert stream.unknown_frames == 4
    # the first frame and the long gap reset the engine; the long gap the tracks too
    ids = [int(f.table['track_id'][0]) for f in frames if f is not None]
    assert engine.resets == 2 and ids == [1] * 5 + [2] * 3
    span = frames[0].engine_span
    assert span[0] <= span[1]


def test_pedestrian_stream_restart_forgets_window_and_tracks():
    engine = FakeEngine(length=2)
    stream = PedestrianStream(engine, fps=10.0)
    for stamp in (5.0, 5.1):
        stream.feed(None, (40, 60), stamp)
    stream.restart()
    frame = stream.feed(None, (40, 60), 5.2)  # after a restart: a first frame again
    assert frame.decision == RESET and frame.reason == 'first frame'
    assert int(frame.table['track_id'][0]) == 2 and stream.resets == 0


def test_pedestrian_stream_counts_and_passes_on_what_it_was_given():
    engine, tracker = FakeEngine(length=2), IoUTracker()
    stream = PedestrianStream(engine, fps=10.0, max_gap_s=0.3, tracker=tracker)
    assert stream.tracker is tracker and stream.reset_reason == ''
    assert stream.due(1.0) == stream.sampler.due(1.0) is True
    image = object()
    first = stream.feed(image, (40, 60), 1.0)
    assert engine.calls == [(image, (40, 60))] and first.result.buffer_fill == 1
    assert not stream.due(1.01)  # a frame 10 ms later is not due at 10 fps
    # two skips; a 0.4 s gap resets under max_gap_s 0.3 (not under the default 0.5); a new
    # size resets too
    assert stream.feed(image, (40, 60), 1.01) is None
    assert stream.feed(image, (40, 60), 1.02) is None
    decisions = [stream.feed(image, size, stamp)
                 for size, stamp in (((40, 60), 1.4), ((40, 60), 1.5), ((30, 60), 1.6))]
    assert [(f.decision, f.reason) for f in decisions] == [
        (RESET, 'gap of 0.400 s (> max_gap_s 0.3 s)'), (TAKE, ''),
        (RESET, 'resolution changed from (40, 60) to (30, 60)')]
    assert (stream.processed, stream.skipped, stream.resets) == (4, 2, 2)
    # frames with an unknown window: the first and each first after a reset (3 of 4)
    assert stream.unknown_frames == 3
