"""pedmtl replay: a bag through the node's per-frame logic offline, frames dropped."""

import math

import numpy as np
from pedmtl_ros.geometry import PIE_INTRINSICS
from pedmtl_ros.replay import format_rows, match_truth, read_stream, replay, run_replays, score
from pedmtl_ros.schema import intent_table
from pedmtl_ros.stream import PedestrianStream
import pytest
from ros_harness import REPO
from test_stream import FakeEngine

DEMO_BAG = REPO / 'bags' / 'pedmtl_demo'


def _table(boxes, intents):
    table = intent_table(len(boxes))
    for row, (box, intent) in enumerate(zip(boxes, intents)):
        table['u_min'][row], table['v_min'][row], table['u_max'][row], table['v_max'][row] = box
        table['intent'][row] = intent
    return table


def test_match_truth_pairs_best_iou_first_each_truth_once():
    truth = _table([(0, 0, 10, 10), (20, 0, 30, 10)], [1, 0])
    # detection 0 overlaps truth 0 by 80/100 (IoU 0.8); detection 1 overlaps it by 60/100
    # (IoU 0.6) and truth 1 not at all; detection 2 overlaps truth 1 by 40/160 (IoU 0.25)
    table = _table([(0, 0, 10, 8), (0, 0, 10, 6), (24, 0, 36, 10)], [1, 1, 0])
    assert match_truth(table, truth) == [(0, 0)]
    assert match_truth(table, truth, threshold=0.2) == [(0, 0), (2, 1)]
    assert match_truth(table[:0], truth) == [] and match_truth(table, truth[:0]) == []


def test_score_counts_known_intent_after_the_first_window_and_accuracy_on_matches():
    box = (0, 0, 10, 10)
    outputs = {1: _table([box], [255]), 2: _table([box, (50, 50, 60, 60)], [1, 255]),
               3: _table([box], [0])}
    truth = {1: _table([box], [1]), 2: _table([box], [1]), 3: _table([box], [1])}
    result = score(outputs, truth, seq_len=2)
    # frame 1 is inside the first window; of frames 2-3's three pedestrians two are known;
    # the matched known ones: frame 2 right, frame 3 wrong
    assert result == {'frames': 3, 'pedestrians': 3, 'known_share': pytest.approx(2 / 3),
                      'scored': 2, 'accuracy': 0.5}
    assert math.isnan(score({}, truth, 2)['known_share'])


def _frames(count, fps=30.0):
    return [(round(i / fps * 1e9), np.zeros((40, 60, 3), np.uint8)) for i in range(count)]


def test_replay_without_drops_takes_every_due_frame():
    stream = PedestrianStream(FakeEngine(3), fps=10.0)
    outputs, dropped = replay(stream, _frames(30))
    assert dropped == 0 and len(outputs) == 10  # 30 Hz sampled at 10 fps
    assert sorted(outputs) == [round(i / 10 * 1e9) for i in range(10)]


@pytest.mark.parametrize('drop_at', ['bag', 'node'])
def test_replay_drops_are_seeded_and_counted(drop_at):
    frames = _frames(300)
    runs = []
    for seed in (3, 3, 4):
        stream = PedestrianStream(FakeEngine(3), fps=10.0)
        outputs, dropped = replay(stream, frames, 0.3, drop_at, seed)
        # every image was dropped, skipped by the rate or taken
        assert dropped + stream.skipped + stream.processed == len(frames)
        runs.append((sorted(outputs), dropped))
    assert runs[0] == runs[1] != runs[2]
    # at the node, a due frame dropped takes the two images after it (inside the period)
    # along: a third of the images are due, so the share of images is near 0.3 either way
    assert 0.15 < runs[0][1] / len(frames) < 0.45


def test_replay_at_the_node_drops_a_due_frame_with_the_images_until_the_next_is_due():
    # drop every due frame: after a drop the next image is 1/30 s later, inside the period,
    # so it goes too; nothing is ever taken
    stream = PedestrianStream(FakeEngine(3), fps=10.0)
    outputs, dropped = replay(stream, _frames(9), 0.999999, 'node', 0)
    assert outputs == {} and dropped == 9


def test_replay_fill_runs_the_engine_once_per_missed_slot_of_a_bridged_gap():
    # 10 fps frames with 0.3 s and 0.6 s gaps: the first is bridged (2 slots missed), the
    # second resets the window (nothing to fill)
    frames = [(round(t * 1e9), np.zeros((40, 60, 3), np.uint8))
              for t in (0.0, 0.1, 0.4, 0.5, 1.1, 1.2)]
    engine = FakeEngine(3)
    stream = PedestrianStream(engine, fps=10.0, max_gap_s=0.5)
    replay(stream, frames, fill=True)
    assert (stream.processed, stream.bridged, stream.resets) == (6, 1, 1)
    assert engine.frames == 2  # the two frames after the reset
    # the window filled twice over the gap: frame 0.4 s is its fifth frame, not its third
    filled = FakeEngine(3)
    replay(PedestrianStream(filled, fps=10.0, max_gap_s=0.5), frames[:3], fill=True)
    assert filled.frames == 5


def test_replay_refuses_bad_arguments():
    stream = PedestrianStream(FakeEngine(3), fps=10.0)
    with pytest.raises(ValueError, match=r'drop must lie in \[0, 1\)'):
        replay(stream, _frames(3), 1.0)
    with pytest.raises(ValueError, match='drop_at must be one of bag, node'):
        replay(stream, _frames(3), 0.1, 'link')


def test_read_stream_decodes_the_demo_bag():
    frames, truth, camera = read_stream(DEMO_BAG)
    assert len(frames) == 300 and all(rgb.shape == (360, 640, 3) for _, rgb in frames[:3])
    stamps = [stamp for stamp, _ in frames]
    assert stamps == sorted(stamps) and set(truth) == set(stamps)
    # 30 Hz: stamps 1/30 s apart
    assert np.allclose(np.diff(stamps), 1e9 / 30, atol=2)
    # the PIE calibration at a third of 1920x1080
    assert camera.size == (360, 640)
    assert camera.intrinsics == pytest.approx([v / 3 for v in PIE_INTRINSICS])
    assert sum(len(t) for t in truth.values()) > 300  # pedestrians in most frames


def test_run_replays_scores_each_drop_and_seed(tmp_path, tiny_model):
    from pedmtl_ros.data.bags import write_frames_bag
    bag = tmp_path / 'bag'
    rng = np.random.default_rng(0)
    truth = _table([(10, 10, 60, 200)], [1])
    write_frames_bag(bag, [rng.integers(0, 255, (360, 640, 3), np.uint8) for _ in range(12)],
                     truth=lambda index: truth, progress=False)
    loaded = {'model': tiny_model, 'fps': 10.0}
    loaded['config'] = loaded['model'].config
    rows = run_replays(bag, loaded, drops=(0.0, 0.5), seeds=(0, 1))
    assert [(r['drop'], r['seed']) for r in rows] == [(0.0, 0), (0.5, 0), (0.5, 1)]
    assert rows[0]['dropped'] == 0 and rows[0]['frames'] == 4  # 12 at 30 Hz, 10 fps
    assert all(r['dropped'] > 0 for r in rows[1:])
    assert format_rows(rows).count('\n') == len(rows) + 1
