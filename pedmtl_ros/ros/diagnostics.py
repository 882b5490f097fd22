"""
``/diagnostics`` of ``detector_node``: its summaries of the last frames, and its health.

The node publishes one ``DiagnosticStatus`` a second: processing time, pipeline latency and
its parts, the engine's stages, drops, window resets and frames with unknown intent. Its level
is WARN on stale input or on frequent window resets (:func:`health`).
"""

import math

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np

STATUS_NAME = 'pedmtl_ros: detector_node'
# frames whose timings /diagnostics summarises
TIMING_WINDOW = 600
# the parts of a frame's pipeline latency, in order (see timing_summary)
LATENCY_PARTS = ('transport', 'handoff', 'decode', 'engine', 'output')
# the engine's stages that /diagnostics summarises (see engine_stage_summary)
ENGINE_STAGES = ('trunk', 'heads', 'ahead', 'ahead_wait', 'roll_inline')
# this many window resets within RESETS_WINDOW_S seconds set the level to WARN: after each,
# intention is unknown for a window's length
RESETS_WARN = 3
RESETS_WINDOW_S = 60.0


def timing_summary(timings):
    """
    Summarise the last frames' timings for ``/diagnostics``.

    The node's overhead is what the pipeline latency (publish time minus image stamp) adds to
    the engine's own time. Its parts (:data:`LATENCY_PARTS`) are: ``transport``, the stamp to
    the worker taking the image from the subscription (serialisation, the middleware, the
    wake-up, and any wait while the worker finished the frame before); ``handoff``, that
    take to the start of processing (the rest of the queue's drain); ``decode``, the image
    conversion and sampling; ``engine``; and ``output``, the table, the cloud and its publish.

    :param timings: ``[(latency_ms, transport_ms, handoff_ms, decode_ms, engine_ms,
        output_ms), ...]``, one row per published frame
    :returns: ``{'latency_ms_p50', 'latency_ms_p95', 'engine_ms_p50', 'overhead_ms_p50',
        'transport_ms_p50', 'handoff_ms_p50', 'decode_ms_p50', 'output_ms_p50'}``, NaN
        without frames
    """
    keys = ('latency_ms_p50', 'latency_ms_p95', 'engine_ms_p50', 'overhead_ms_p50') + tuple(
        f'{part}_ms_p50' for part in LATENCY_PARTS if part != 'engine')
    if not timings:
        return dict.fromkeys(keys, math.nan)
    rows = np.array(timings, dtype=np.float64)
    latency, parts = rows[:, 0], dict(zip(LATENCY_PARTS, rows[:, 1:].T))
    summary = {'latency_ms_p50': float(np.percentile(latency, 50)),
               'latency_ms_p95': float(np.percentile(latency, 95)),
               'engine_ms_p50': float(np.percentile(parts['engine'], 50)),
               'overhead_ms_p50': float(np.percentile(latency - parts['engine'], 50))}
    summary.update({f'{part}_ms_p50': float(np.percentile(values, 50))
                    for part, values in parts.items() if part != 'engine'})
    return summary


def engine_stage_summary(stages):
    """
    Summarise the engine's stages of the last frames for ``/diagnostics``.

    They tell a frame that computed longer from one that waited (see
    :class:`~pedmtl_ros.engine.FrameResult`): ``trunk``; ``heads``, the detector's rest and
    the intention stage together; and, with lookahead, ``ahead``, the background steps of the
    windows under way that ran for the frame before it came, and ``ahead_wait``, its wait for
    them; ``roll_inline``, those steps taken inside the intention stage instead. A stage's
    median is over the frames that have it.

    :param stages: ``[{stage: ms}, ...]``, one dict per published frame, with the stages of
        :data:`ENGINE_STAGES` it ran
    :returns: ``{'engine_<stage>_ms_p50': ms}`` for each stage of :data:`ENGINE_STAGES`, NaN
        where no frame had it
    """
    summary = {}
    for stage in ENGINE_STAGES:
        values = [frame[stage] for frame in stages if stage in frame]
        summary[f'engine_{stage}_ms_p50'] = (float(np.percentile(values, 50)) if values
                                             else math.nan)
    return summary


def health(stale, reset_times, now):
    """
    Grade the node's state.

    :param stale: whether no image came within ``stale_after_s``
    :param reset_times: ``time.monotonic()`` of each window reset so far (after the first
        frame)
    :param now: ``time.monotonic()`` now
    :returns: ``(level, message)``: ``DiagnosticStatus.WARN`` with ``stale input`` or with
        the count of recent resets (:data:`RESETS_WARN` within :data:`RESETS_WINDOW_S`),
        else ``DiagnosticStatus.OK`` with ``ok``
    """
    if stale:
        return DiagnosticStatus.WARN, 'stale input'
    recent = sum(1 for t in reset_times if now - t <= RESETS_WINDOW_S)
    if recent >= RESETS_WARN:
        return DiagnosticStatus.WARN, (f'{recent} intention window resets in the last '
                                       f'{RESETS_WINDOW_S:g} s: intention unknown after each')
    return DiagnosticStatus.OK, 'ok'


def diagnostic_array(level, message, values, stamp):
    """
    Build the node's ``/diagnostics`` message.

    :param level: the ``DiagnosticStatus`` level
    :param message: its message
    :param values: ``{key: str}``
    :param stamp: a ``builtin_interfaces/Time``
    :returns: a ``diagnostic_msgs/DiagnosticArray`` of one status
    """
    status = DiagnosticStatus(name=STATUS_NAME, hardware_id='camera', level=level,
                              message=message,
                              values=[KeyValue(key=k, value=v) for k, v in values.items()])
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array
