"""Stamp-based frame sampling and window resets."""

from pedmtl_ros.sampling import BRIDGE, FrameSampler, MAX_GAP_S, RESET, SKIP, TAKE
import pytest


def _run(stamps, fps=10.0, size=(360, 640)):
    sampler = FrameSampler(fps)
    return [sampler.decide(s, size)[0] for s in stamps]


def test_sampler_takes_every_third_frame_of_30hz_at_10fps():
    stamps = [i / 30 for i in range(10)]
    assert _run(stamps) == [RESET, SKIP, SKIP, TAKE, SKIP, SKIP, TAKE, SKIP, SKIP, TAKE]


def test_sampler_takes_every_frame_at_training_rate():
    assert _run([1.0 + i / 10 for i in range(4)]) == [RESET, TAKE, TAKE, TAKE]


def test_sampler_resets_on_backwards_stamp_long_gap_and_resolution():
    sampler = FrameSampler(10.0, max_gap_s=0.5)
    assert sampler.decide(5.0, (10, 10))[0] == RESET
    assert sampler.decide(5.1, (10, 10))[0] == TAKE
    decision, reason = sampler.decide(4.0, (10, 10))
    assert decision == RESET and 'went back' in reason
    decision, reason = sampler.decide(4.6, (10, 10))
    assert decision == RESET and reason == 'gap of 0.600 s (> max_gap_s 0.5 s)'
    assert sampler.decide(4.7, (10, 10))[0] == TAKE
    decision, reason = sampler.decide(4.8, (20, 10))
    assert decision == RESET and 'resolution' in reason


def test_sampler_bridges_gaps_up_to_max_gap_s():
    # 10 fps: a frame 0.15 s late is late, not a gap; 0.2 s to 0.5 s are bridged; 0.51 resets
    sampler = FrameSampler(10.0, max_gap_s=0.5)
    stamps = [1.0, 1.15, 1.35, 1.85, 1.95, 2.46]
    decisions = [sampler.decide(s, (4, 4)) for s in stamps]
    assert [d for d, _ in decisions] == [RESET, TAKE, BRIDGE, BRIDGE, TAKE, RESET]
    assert decisions[2][1] == 'gap of 0.200 s bridged'
    assert decisions[3][1] == 'gap of 0.500 s bridged'


def test_sampler_with_a_max_gap_under_one_and_a_half_periods_resets_as_before():
    sampler = FrameSampler(10.0, max_gap_s=0.1)
    assert [sampler.decide(s, (4, 4))[0] for s in (0.0, 0.14, 0.3)] == [RESET, TAKE, RESET]


def test_sampler_default_bridges_half_a_second():
    assert MAX_GAP_S == 0.5
    sampler = FrameSampler(10.0)
    assert [sampler.decide(s, (4, 4))[0] for s in (0.0, 0.5, 1.01)] == [RESET, BRIDGE, RESET]


def test_sampler_rejects_bad_rate():
    with pytest.raises(ValueError, match='fps > 0'):
        FrameSampler(0.0)
    with pytest.raises(ValueError, match='max_gap_s > 0'):
        FrameSampler(10.0, max_gap_s=0.0)


def test_sampler_due_matches_decide_without_changing_state():
    sampler = FrameSampler(10.0)
    stamps = [0.0, 0.033, 0.066, 0.1, 0.133, 0.2, 0.05, 0.09]
    for stamp in stamps:
        due = sampler.due(stamp)
        assert due == sampler.due(stamp)  # no state change
        assert due == (sampler.decide(stamp, (1, 1))[0] != SKIP)


def test_sampler_accepts_the_edges_of_its_arguments_and_refuses_past_them():
    assert FrameSampler(0.5).period == 2.0  # a rate under 1 fps is a rate
    assert FrameSampler(10.0, tolerance=0.0).tolerance == 0.0
    with pytest.raises(ValueError, match='0 <= tolerance < 1'):
        FrameSampler(10.0, tolerance=1.0)


def test_sampler_takes_a_frame_exactly_one_tolerated_period_late_or_early():
    # 4 fps, tolerance 0.5: a frame 0.125 s after the last is due, exactly (binary fractions)
    sampler = FrameSampler(4.0, tolerance=0.5)
    sampler.decide(0.0, (4, 4))
    assert sampler.due(0.125) and sampler.decide(0.125, (4, 4)) == (TAKE, '')
    assert not sampler.due(0.1875) and sampler.decide(0.1875, (4, 4)) == (SKIP, '')


def test_sampler_calls_a_gap_of_exactly_one_and_a_half_periods_late_not_bridged():
    # 4 fps: 1.5 periods is 0.375 s, exactly; max_gap_s under it changes nothing there
    for max_gap_s in (0.25, 1.0):
        sampler = FrameSampler(4.0, max_gap_s=max_gap_s)
        sampler.decide(0.0, (4, 4))
        assert sampler.decide(0.375, (4, 4)) == (TAKE, '')


def test_sampler_skips_a_repeated_stamp_and_resets_on_one_going_back():
    sampler = FrameSampler(10.0)
    sampler.decide(1.0, (4, 4))
    assert not sampler.due(1.0) and sampler.decide(1.0, (4, 4)) == (SKIP, '')
    assert sampler.decide(0.5, (4, 4)) == (RESET, 'stamp went back 0.500 s')


def test_sampler_reset_makes_any_stamp_due_again():
    sampler = FrameSampler(10.0)
    sampler.decide(5.0, (4, 4))
    sampler.reset()
    assert sampler.due(5.01) and sampler.decide(5.01, (8, 8)) == (RESET, 'first frame')
