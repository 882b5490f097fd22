"""Stamp-based frame sampling and window resets."""

from pedmtl_ros.sampling import FrameSampler, RESET, SKIP, TAKE
import pytest


def _run(stamps, fps=10.0, size=(360, 640)):
    sampler = FrameSampler(fps)
    return [sampler.decide(s, size)[0] for s in stamps]


def test_sampler_takes_every_third_frame_of_30hz_at_10fps():
    stamps = [i / 30 for i in range(10)]
    assert _run(stamps) == [RESET, SKIP, SKIP, TAKE, SKIP, SKIP, TAKE, SKIP, SKIP, TAKE]


def test_sampler_takes_every_frame_at_training_rate():
    assert _run([1.0 + i / 10 for i in range(4)]) == [RESET, TAKE, TAKE, TAKE]


def test_sampler_resets_on_backwards_stamp_gap_and_resolution():
    sampler = FrameSampler(10.0)
    assert sampler.decide(5.0, (10, 10))[0] == RESET
    assert sampler.decide(5.1, (10, 10))[0] == TAKE
    decision, reason = sampler.decide(4.0, (10, 10))
    assert decision == RESET and 'went back' in reason
    decision, reason = sampler.decide(4.2, (10, 10))
    assert decision == RESET and 'gap' in reason  # 0.2 s > 1.5 x 0.1 s
    assert sampler.decide(4.3, (10, 10))[0] == TAKE
    decision, reason = sampler.decide(4.4, (20, 10))
    assert decision == RESET and 'resolution' in reason


def test_sampler_rejects_bad_rate():
    with pytest.raises(ValueError, match='fps > 0'):
        FrameSampler(0.0)


def test_sampler_due_matches_decide_without_changing_state():
    sampler = FrameSampler(10.0)
    stamps = [0.0, 0.033, 0.066, 0.1, 0.133, 0.2, 0.05, 0.09]
    for stamp in stamps:
        due = sampler.due(stamp)
        assert due == sampler.due(stamp)  # no state change
        assert due == (sampler.decide(stamp, (1, 1))[0] != SKIP)
