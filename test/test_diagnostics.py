"""The node's /diagnostics: timing summaries, health, the message."""

import math

from diagnostic_msgs.msg import DiagnosticStatus
from pedmtl_ros.ros.diagnostics import (diagnostic_array, engine_stage_summary, ENGINE_STAGES,
                                        health, RESETS_WARN, RESETS_WINDOW_S, STATUS_NAME,
                                        timing_summary)
import pytest


def test_timing_summary_overhead_is_latency_minus_engine():
    # (latency, transport, handoff, decode, engine, output)
    timings = [(50.0, 4.0, 1.0, 2.0, 40.0, 3.0), (60.0, 9.0, 0.5, 2.5, 45.0, 3.0),
               (100.0, 30.0, 2.0, 4.0, 60.0, 4.0)]
    summary = timing_summary(timings)
    assert summary['latency_ms_p50'] == 60.0 and summary['engine_ms_p50'] == 45.0
    # per-frame overheads 10, 15, 40: the median of the differences, not of each side
    assert summary['overhead_ms_p50'] == 15.0
    assert summary['latency_ms_p95'] == pytest.approx(96.0)
    assert (summary['transport_ms_p50'], summary['handoff_ms_p50'], summary['decode_ms_p50'],
            summary['output_ms_p50']) == (9.0, 1.0, 2.5, 3.0)
    assert all(math.isnan(v) for v in timing_summary([]).values())
    assert timing_summary([]).keys() == summary.keys()


def test_engine_stage_summary_takes_each_stage_over_the_frames_that_ran_it():
    stages = [{'trunk': 20.0, 'heads': 10.0, 'ahead': 30.0},
              {'trunk': 22.0, 'heads': 12.0, 'ahead': 31.0, 'ahead_wait': 5.0},
              {'trunk': 30.0, 'heads': 16.0, 'roll_inline': 6.0}]
    summary = engine_stage_summary(stages)
    assert summary['engine_trunk_ms_p50'] == 22.0 and summary['engine_heads_ms_p50'] == 12.0
    # a frame without a stage does not count as 0 ms of it
    assert summary['engine_ahead_ms_p50'] == 30.5
    assert summary['engine_ahead_wait_ms_p50'] == 5.0
    assert summary['engine_roll_inline_ms_p50'] == 6.0
    assert summary.keys() == {f'engine_{stage}_ms_p50' for stage in ENGINE_STAGES}
    assert all(math.isnan(v) for v in engine_stage_summary([]).values())
    assert engine_stage_summary([]).keys() == summary.keys()


def test_health_warns_on_stale_input_and_on_frequent_resets():
    assert health(False, [], 100.0) == (DiagnosticStatus.OK, 'ok')
    assert health(True, [], 100.0) == (DiagnosticStatus.WARN, 'stale input')
    now = 1000.0
    recent = [now - RESETS_WINDOW_S + 1.0 + i for i in range(RESETS_WARN)]
    level, message = health(False, recent, now)
    assert level == DiagnosticStatus.WARN
    assert message.startswith(f'{RESETS_WARN} intention window resets in the last 60 s')
    # one fewer, or the oldest out of the window: ok again
    assert health(False, recent[1:], now)[0] == DiagnosticStatus.OK
    assert health(False, recent, now + 2.0)[0] == DiagnosticStatus.OK


def test_diagnostic_array_holds_one_named_status_with_its_values():
    from builtin_interfaces.msg import Time
    array = diagnostic_array(DiagnosticStatus.WARN, 'stale input', {'processed': '3'},
                             Time(sec=5, nanosec=6))
    (status,) = array.status
    assert (status.name, status.level, status.message) == (STATUS_NAME, DiagnosticStatus.WARN,
                                                           'stale input')
    assert [(kv.key, kv.value) for kv in status.values] == [('processed', '3')]
    assert (array.header.stamp.sec, array.header.stamp.nanosec) == (5, 6)
