"""Integration: the installed detector_node as a subprocess, driven over DDS."""

import math
import os
import re
import signal

from conftest import needs_bf16
import numpy as np
from pedmtl_ros.checkpoint import save_checkpoint
from pedmtl_ros.engine import StreamingEngine
from pedmtl_ros.ros.conversions import (cloud_to_table, INTENT_FIELDS, make_header, rgb_to_image,
                                        stamp_to_seconds)
from pedmtl_ros.ros.parameters import INPUT_DEPTH, PARAMETERS
import pytest
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters
from rclpy.serialization import serialize_message
from ros_harness import Harness, next_domain, NODE, start_node, stop
from sensor_msgs.msg import Image
import torch

pytestmark = pytest.mark.skipif(not NODE.exists(), reason='no colcon install (make install)')
SEQ = 4  # the tiny checkpoint's window
FPS = 10.0


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory):
    from conftest import tiny_config
    from pedmtl_ros.model.multitask import MultitaskNet
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp('ck') / 'tiny.safetensors'
    save_checkpoint(path, MultitaskNet(tiny_config()), fps=FPS)
    return path


_domain = [None]  # the current test's DDS domain


@pytest.fixture
def run(tmp_path, checkpoint):
    """Start a node with parameters and a harness on a fresh domain; stop both afterwards."""
    started = []

    def launch(**params):
        _domain[0] = next_domain()
        values = {'checkpoint': checkpoint, 'reliability': 'reliable', 'conf_threshold': 0.1,
                  'warn_throttle_s': 0.0}
        values.update(params)
        log = tmp_path / f'node{len(started)}.log'
        process = start_node(_domain[0], values, log)
        harness = Harness(_domain[0])
        started.append((process, harness))
        assert harness.wait_connected(process), log.read_text()
        assert harness.prime(lambda t: rgb_to_image(_image(0), make_header(t, 'camera'))), \
            log.read_text()
        return process, harness, log

    yield launch
    hung = []
    for index, (process, harness) in enumerate(started):
        if process.poll() is None and stop(process) is None:
            hung.append((tmp_path / f'node{index}.log').read_text()[-4000:])
        harness.close()
    assert not hung, 'detector_node did not exit within 20 s of SIGTERM:\n' + hung[0]


def _image(seed, size=(120, 200)):
    return np.random.default_rng(seed).integers(0, 256, size + (3,), dtype=np.uint8)


def _send(harness, stamps, bad=None, pause=0.08, log=None):
    """
    Publish one frame per stamp, each after the node has answered the one before.

    The node keeps only the newest frame, so on a loaded machine frames published faster than
    it works are dropped by design; waiting for each cloud (and for each bad message's warning
    in ``log``) makes the tests independent of the machine's speed. ``bad`` maps an index to
    ``(broken message, the warning it causes)``, sent before that frame.
    """
    for index, stamp in enumerate(stamps):
        if bad and index in bad:
            message, problem = bad[index]
            harness.image_pub.publish(message)
            assert harness.wait_for(lambda: problem in log.read_text(), 20), log.read_text()
        count = len(harness.clouds)
        harness.image_pub.publish(rgb_to_image(_image(index), make_header(stamp, 'camera')))
        assert harness.wait_for(lambda: len(harness.clouds) > count, 20), \
            f'no cloud for the frame stamped {stamp}'
        harness.spin(pause)


def _broken():
    good = rgb_to_image(_image(99), make_header(0.0, 'camera'))
    wrong_encoding = Image(header=good.header, height=good.height, width=good.width,
                           encoding='yuv422', step=good.step, data=good.data)
    bad_step = Image(header=good.header, height=good.height, width=good.width,
                     encoding='bgr8', step=good.width, data=good.data)
    truncated = Image(header=good.header, height=good.height, width=good.width,
                      encoding='bgr8', step=good.step, data=bytes(good.data)[:100])
    empty = Image(header=good.header, height=0, width=0, encoding='bgr8', step=0, data=b'')
    cut = serialize_message(good)[:60]  # published as bytes: the CDR ends inside the pixels
    return [wrong_encoding, bad_step, truncated, empty, cut]


def test_detector_node_stamps_fields_unknown_then_known(run):
    _, harness, log = run()
    stamps = [100.0 + i / FPS for i in range(10)]
    _send(harness, stamps)
    assert harness.wait_for(lambda: len(harness.clouds) == len(stamps), 20), log.read_text()
    out = [stamp_to_seconds(c.header.stamp) for c in harness.clouds]
    assert out == stamps  # one cloud per processed frame, stamped as its image
    assert all(c.header.frame_id == 'camera' for c in harness.clouds)
    cloud = harness.clouds[-1]
    assert [(f.name, f.datatype) for f in cloud.fields] == \
        [(f.name, f.datatype) for f in INTENT_FIELDS]
    first = cloud_to_table(harness.clouds[0])
    last = cloud_to_table(cloud)
    assert len(first) and (first['intent'] == 255).all() and np.isnan(first['p_cross']).all()
    for cloud_index, c in enumerate(harness.clouds):
        table = cloud_to_table(c)
        assert len(table) > 0
        if cloud_index < SEQ - 1:
            assert (table['intent'] == 255).all()
        else:
            assert ((table['intent'] == 0) | (table['intent'] == 1)).all()
            assert ((table['p_cross'] >= 0) & (table['p_cross'] <= 1)).all()
    assert (last['u_max'] > last['u_min']).all() and (last['track_id'] > 0).all()
    # the engine warmed up (and emptied its window: the first cloud is unknown) before the
    # node subscribed and said it was ready
    text = log.read_text()
    assert -1 < text.find('engine warm in') < text.find('output /pedestrians/intent'), text
    assert re.search(r'engine warm in [0-9.]+ s; [1-9][0-9]* detector convolutions prepacked '
                     r'for oneDNN, and [1-9][0-9]* of the ConvLSTM \(cells and readout\); '
                     r'detector in fp32; heads in ', text), text
    # the bytes between the fields (after ``intent``) are zero, not leftover memory
    padding = INTENT_FIELDS[-2].offset + 1, INTENT_FIELDS[-1].offset
    rows = [bytes(c.data)[i:i + cloud.point_step] for c in harness.clouds
            for i in range(0, len(c.data), cloud.point_step)]
    assert all(row[padding[0]:padding[1]] == bytes(padding[1] - padding[0]) for row in rows)


def test_detector_node_survives_bad_input(run):
    process, harness, log = run()
    stamps = [200.0 + i / FPS for i in range(8)]
    problems = ('unsupported encoding', 'step 200 is less than', 'data has 100 bytes',
                'zero-size image', 'truncated or malformed Image CDR')
    _send(harness, stamps, bad=dict(zip([1, 2, 3, 4, 5], zip(_broken(), problems))), log=log)
    assert process.poll() is None
    assert [stamp_to_seconds(c.header.stamp) for c in harness.clouds] == stamps
    assert log.read_text().count('bad image skipped') == len(problems)


def test_detector_node_resets_window_on_bag_loop(run):
    _, harness, log = run()
    stamps = [300.0 + i / FPS for i in range(6)]
    _send(harness, stamps + stamps[:3])  # the loop: stamps go back
    assert harness.wait_for(lambda: len(harness.clouds) >= 8, 20), log.read_text()
    tables = [cloud_to_table(c) for c in harness.clouds]
    times = [stamp_to_seconds(c.header.stamp) for c in harness.clouds]
    back = next(i for i in range(1, len(times)) if times[i] < times[i - 1])
    assert (tables[back - 1]['intent'] != 255).all()
    assert all((t['intent'] == 255).all() for t in tables[back:])  # fewer than SEQ since
    assert 'window reset: stamp went back' in log.read_text()


def test_detector_node_publishes_empty_frames(run):
    _, harness, log = run(conf_threshold=1.0)
    stamps = [400.0 + i / FPS for i in range(4)]
    _send(harness, stamps)
    assert harness.wait_for(lambda: len(harness.clouds) >= 3, 20), log.read_text()
    assert all(c.width == 0 and len(c.data) == 0 for c in harness.clouds)


def test_detector_node_sigterm_exits_zero(run):
    process, harness, log = run()
    _send(harness, [500.0, 500.1, 500.2])
    assert stop(process) == 0, log.read_text()[-4000:]
    assert 'Traceback' not in log.read_text()


def _call(harness, srv_type, name, request):
    client = harness.node.create_client(srv_type, name)
    assert client.wait_for_service(timeout_sec=10)
    future = client.call_async(request)
    assert harness.wait_for(future.done, 10)
    return future.result()


def test_detector_node_parameters_visible(run, checkpoint):
    _, harness, _ = run()
    names = _call(harness, ListParameters, '/detector_node/list_parameters',
                  ListParameters.Request()).result.names
    assert set(PARAMETERS) <= set(names)
    values = _call(harness, GetParameters, '/detector_node/get_parameters',
                   GetParameters.Request(names=['checkpoint', 'conf_threshold']))
    assert values.values[0].string_value == str(checkpoint)
    assert values.values[1].double_value == pytest.approx(0.1)
    described = _call(harness, DescribeParameters, '/detector_node/describe_parameters',
                      DescribeParameters.Request(names=['nms_threshold', 'transport']))
    nms, transport = described.descriptors
    assert nms.description and nms.floating_point_range[0].to_value == 1.0
    assert 'compressed' in transport.additional_constraints


def test_detector_node_takes_runtime_knobs_and_refuses_the_rest(run, checkpoint):
    from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    def set_one(name, value):
        kind = (ParameterType.PARAMETER_DOUBLE if isinstance(value, float) else
                ParameterType.PARAMETER_STRING)
        field = 'double_value' if isinstance(value, float) else 'string_value'
        request = SetParameters.Request(parameters=[ParameterMsg(
            name=name, value=ParameterValue(type=kind, **{field: value}))])
        return _call(harness, SetParameters, '/detector_node/set_parameters',
                     request).results[0]

    _, harness, log = run()
    _send(harness, [600.0, 600.1])
    assert harness.wait_for(lambda: len(harness.clouds) >= 2, 20), log.read_text()
    assert all(len(cloud_to_table(c)) for c in harness.clouds)  # pedestrians at 0.1
    # a knob: from the next frame on, no detection clears a score of 1
    assert set_one('conf_threshold', 1.0).successful
    harness.clouds.clear()
    _send(harness, [601.0, 601.1, 601.2])
    assert harness.wait_for(lambda: len(harness.clouds) >= 3, 20), log.read_text()
    assert all(c.width == 0 for c in harness.clouds)
    assert 'conf_threshold set to 1.0' in log.read_text()
    # out of its range, and a startup parameter: refused, with the reason
    assert not set_one('conf_threshold', 1.5).successful
    refused = set_one('checkpoint', '/elsewhere.safetensors')
    assert not refused.successful and 'read-only' in refused.reason
    values = _call(harness, GetParameters, '/detector_node/get_parameters',
                   GetParameters.Request(names=['checkpoint', 'conf_threshold']))
    assert values.values[0].string_value == str(checkpoint)
    assert values.values[1].double_value == 1.0


def test_detector_node_use_sim_time(run):
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    process, harness, log = run(use_sim_time=True)
    clock_pub = harness.node.create_publisher(Clock, '/clock', 10)
    diagnostics = []
    harness.node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
    sim = make_header(5000.0, '').stamp

    def sim_stamped():
        return [d for d in diagnostics if stamp_to_seconds(d.header.stamp) >= 5000.0]

    def tick():
        clock_pub.publish(Clock(clock=sim))
        return sim_stamped()

    assert harness.wait_for(tick, 20)
    # the clock stops, as a paused bag's does: diagnostics go on at 1 Hz of steady time, stamped
    # with the frozen sim time, and SIGTERM still ends the node
    seen = len(sim_stamped())
    assert harness.wait_for(lambda: len(sim_stamped()) >= seen + 2, 10)
    assert all(5000.0 <= stamp_to_seconds(d.header.stamp) < 5001.0 for d in sim_stamped())
    assert stop(process) == 0, log.read_text()[-4000:]


def test_spin_until_shutdown_takes_a_racing_shutdown_as_the_end():
    from pedmtl_ros.ros.detector_node import RCLError, spin_until_shutdown
    from rclpy.executors import ExternalShutdownException

    def raising(exc):
        def spin(node):
            raise exc
        return spin

    invalid = RCLError('failed to initialize wait set: the given context is not valid')
    for exc in (ExternalShutdownException(), KeyboardInterrupt(), invalid):
        assert spin_until_shutdown(None, raising(exc), ok=lambda: False) is None
    with pytest.raises(RCLError):  # the context is up: a real rcl failure
        spin_until_shutdown(None, raising(invalid), ok=lambda: True)
    with pytest.raises(ValueError):
        spin_until_shutdown(None, raising(ValueError('x')), ok=lambda: False)


# the installed node's entry point on a CPU where oneDNN has no bfloat16 (AVX2 alone)
WITHOUT_BF16 = ('import sys; from pedmtl_ros.model import onednn; '
                'onednn.bf16_supported = lambda: False; '
                'from pedmtl_ros.ros.detector_node import main; sys.exit(main())')


def _startup_failure(domain, *params, without_bf16=False):
    # the node started with these NAME:=VALUE parameters: its exit code and stderr lines
    from ros_harness import ros_env
    import subprocess
    import sys
    node = [sys.executable, '-c', WITHOUT_BF16] if without_bf16 else [str(NODE)]
    args = node + ['--ros-args']
    for param in params:
        args += ['-p', param]
    run = subprocess.run(args, env=ros_env(domain), capture_output=True, text=True, timeout=60)
    return run.returncode, [line for line in run.stderr.splitlines() if line.strip()]


def test_detector_node_bad_checkpoint_stops_with_one_line(tmp_path):
    bad = tmp_path / 'bad.safetensors'
    bad.write_bytes(b'junk')
    assert _startup_failure(next_domain(), f'checkpoint:={bad}') == (
        2, [f'detector_node: error: {bad}: truncated: 4 bytes'])


def test_detector_node_runs_all_its_torch_work_on_the_worker_thread(checkpoint, monkeypatch):
    # one OpenMP pool: a second one, from the checkpoint loaded on the executor's thread, made
    # each frame's trunk about 60% slower (BENCHMARKS.md)
    import threading
    import rclpy
    from pedmtl_ros.ros import detector_node
    calls = []

    def on_thread(function):
        def recorded(*args, **kwargs):
            calls.append((function.__name__, threading.current_thread().name))
            return function(*args, **kwargs)
        return recorded

    monkeypatch.setattr(detector_node, 'load_checkpoint',
                        on_thread(detector_node.load_checkpoint))
    for name in ('__init__', 'warm_up', 'process'):
        monkeypatch.setattr(StreamingEngine, name, on_thread(getattr(StreamingEngine, name)))
    _domain[0] = next_domain()
    rclpy.init(args=['--ros-args', '-p', f'checkpoint:={checkpoint}'], domain_id=_domain[0])
    try:
        node = detector_node.DetectorNode()
        node.autostart()
        node.close()
        node.destroy_node()
    finally:
        rclpy.shutdown()
    assert {name for name, _ in calls} == {'load_checkpoint', '__init__', 'warm_up', 'process'}
    assert {thread for _, thread in calls} == {'pedmtl-worker'}


@needs_bf16
def test_detector_node_runs_its_detector_in_bf16_when_asked(run):
    _, harness, log = run(precision='bf16')
    stamps = [700.0 + i / FPS for i in range(SEQ + 1)]
    _send(harness, stamps)
    assert harness.wait_for(lambda: len(harness.clouds) == len(stamps), 20), log.read_text()
    assert 'detector in bf16' in log.read_text()
    table = cloud_to_table(harness.clouds[-1])
    assert len(table) > 0 and ((table['intent'] == 0) | (table['intent'] == 1)).all()
    assert ((table['p_cross'] >= 0) & (table['p_cross'] <= 1)).all()


def test_detector_node_bf16_without_optimize_stops_with_one_line(checkpoint):
    assert _startup_failure(next_domain(), f'checkpoint:={checkpoint}', 'optimize:=false',
                            'precision:=bf16') == (
        2, ["detector_node: error: precision 'bf16' needs optimize=True (the reference path "
            'is float32)'])


def test_detector_node_bf16_without_onednn_bfloat16_stops_with_one_line(checkpoint):
    assert _startup_failure(next_domain(), f'checkpoint:={checkpoint}', 'precision:=bf16',
                            without_bf16=True) == (
        2, ["detector_node: error: precision 'bf16' needs a CPU on which oneDNN runs bfloat16 "
            '(AVX-512 BW/VL/DQ, AVX-NE-CONVERT or AMX), and this one has none: use fp32'])


def test_detector_node_diagnostics_report_stale_input(run):
    from diagnostic_msgs.msg import DiagnosticArray
    _, harness, _ = run(stale_after_s=0.2)
    diagnostics = []
    harness.node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
    _send(harness, [600.0, 600.1])
    assert harness.wait_for(lambda: len(harness.clouds) == 2, 10)

    def stale_after_frames():
        return [s for d in diagnostics for s in d.status if s.message == 'stale input' and
                {kv.key: kv.value for kv in s.values}['buffer_fill'] == f'2/{SEQ}']

    assert harness.wait_for(stale_after_frames, 10)
    values = {kv.key: kv.value for kv in stale_after_frames()[-1].values}
    assert {'processing_ms', 'pipeline_latency_ms', 'dropped', 'buffer_fill'} <= set(values)
    assert int(values['processed']) >= 2 and values['window_resets'] != '0'
    assert not math.isnan(float(values['processing_ms']))
    # the stamps are 600 s into the epoch, so latencies are huge here; the soak test checks
    # them against live stamps
    for key in ('latency_ms_p50', 'latency_ms_p95', 'engine_ms_p50', 'overhead_ms_p50',
                'handoff_ms_p50', 'decode_ms_p50', 'output_ms_p50'):
        assert math.isfinite(float(values[key]))
    assert 0 < float(values['engine_ms_p50']) < float(values['latency_ms_p50'])
    assert float(values['transport_ms_p50']) > 0.5 * float(values['latency_ms_p50'])


def test_detector_node_counts_every_frame_of_a_burst_as_processed_or_dropped(run):
    from diagnostic_msgs.msg import DiagnosticArray
    _, harness, log = run()
    counts = []

    def on_diagnostics(msg):
        values = {kv.key: kv.value for s in msg.status for kv in s.values}
        counts.append({k: int(values[k]) for k in ('received', 'processed', 'dropped',
                                                   'skipped_by_rate')})

    harness.node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    assert harness.wait_for(lambda: len(counts) >= 2, 10)
    before = counts[-1]
    burst = [700.0 + 0.1 * i for i in range(INPUT_DEPTH - 2)]  # all due at 10 fps
    for index, stamp in enumerate(burst):  # faster than the node works
        harness.image_pub.publish(rgb_to_image(_image(index), make_header(stamp, 'camera')))

    def delta():
        return {k: v - before[k] for k, v in counts[-1].items()}

    assert harness.wait_for(lambda: delta()['processed'] + delta()['dropped'] == len(burst),
                            20), (delta(), log.read_text()[-2000:])
    assert delta()['received'] == len(burst) and delta()['skipped_by_rate'] == 0
    # the newest frame is never dropped
    assert harness.wait_for(lambda: any(abs(stamp_to_seconds(c.header.stamp) - burst[-1]) < 1e-6
                                        for c in harness.clouds), 10)


def test_detector_node_with_real_player_loop(run, tmp_path):
    import subprocess
    from pedmtl_ros.data.bags import write_frames_bag
    from ros_harness import INSTALL, ros_env
    bag = tmp_path / 'loop_bag'
    write_frames_bag(bag, [_image(i, (360, 640)) for i in range(15)], progress=False)
    _, harness, log = run()
    command = [str(INSTALL / 'lib' / 'pedmtl_ros' / 'pedmtl'), 'play', str(bag), '--loop']
    player = subprocess.Popen(command, env=ros_env(_domain[0]), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    try:
        # 15 frames at 30 Hz, sampled at 10 fps: 5 per pass; wait for two loops
        assert harness.wait_for(lambda: len(harness.clouds) >= 11, 30), log.read_text()
    finally:
        assert stop(player, signal.SIGINT) is not None, 'pedmtl play ignored SIGINT for 20 s'
    stamps = [stamp_to_seconds(c.header.stamp) for c in harness.clouds]
    from pedmtl_ros.data.bags import BAG_EPOCH_S
    bag_stamps = {round(i / 30, 6) for i in range(15)}
    assert {round(s - BAG_EPOCH_S, 6) for s in stamps} <= bag_stamps
    back = [i for i in range(1, len(stamps)) if stamps[i] < stamps[i - 1]]
    assert back, stamps
    for i in back:
        assert (cloud_to_table(harness.clouds[i])['intent'] == 255).all()
    assert 'window reset: stamp went back' in log.read_text()


def test_detector_node_decodes_a_large_jpeg_reduced_with_boxes_in_its_pixels(
        tmp_path, checkpoint):
    import cv2
    from pedmtl_ros.checkpoint import load_checkpoint
    from pedmtl_ros.ros.conversions import decode_compressed
    from sensor_msgs.msg import CompressedImage
    # 4x the tiny network's 64x96 input: decoded at a quarter, boxes in the 256x384 frame
    y, x = np.mgrid[0:256, 0:384]
    frame = np.stack([x % 97 * 2, y % 61 * 4, (x + y) % 255], -1).astype(np.uint8)
    data = cv2.imencode('.jpg', frame[..., ::-1])[1].tobytes()

    def jpeg(stamp):
        return CompressedImage(header=make_header(stamp, 'camera'), format='jpeg', data=data)

    _domain[0] = next_domain()
    log = tmp_path / 'node.log'
    params = {'checkpoint': checkpoint, 'reliability': 'reliable', 'conf_threshold': 0.0,
              'transport': 'compressed'}
    process = start_node(_domain[0], params, log)
    harness = Harness(_domain[0], '/camera/image_raw/compressed', CompressedImage)
    try:
        assert harness.wait_connected(process), log.read_text()
        assert harness.prime(jpeg), log.read_text()
        harness.image_pub.publish(jpeg(5.0))
        assert harness.wait_for(lambda: harness.clouds, 30), log.read_text()
        table = cloud_to_table(harness.clouds[-1])
    finally:
        assert stop(process) == 0, log.read_text()
        harness.close()
    rgb, size = decode_compressed(jpeg(5.0), min_size=(64, 96))
    assert rgb.shape[:2] == (64, 96) and size == (256, 384)
    with StreamingEngine(load_checkpoint(checkpoint)['model'], conf_threshold=0.0,
                         optimize=True) as engine:
        want = sorted(p.box for p in engine.process(rgb, size).pedestrians)
    got = sorted(zip(*(table[k].tolist() for k in ('u_min', 'v_min', 'u_max', 'v_max'))))
    assert want and len(got) == len(want)
    np.testing.assert_allclose(got, want, atol=1e-2)
    assert max(box[2] for box in got) > 96  # in the frame's pixels, not the decoded image's


def _diagnostics(harness):
    from diagnostic_msgs.msg import DiagnosticArray
    received = []
    harness.node.create_subscription(DiagnosticArray, '/diagnostics', received.append, 10)
    return received


def _intents(clouds):
    return [cloud_to_table(c)['intent'] for c in clouds]


def test_detector_node_camera_stop_then_resume_refills_window(run):
    _, harness, log = run(stale_after_s=0.5)
    diagnostics = _diagnostics(harness)
    first = [700.0 + i / FPS for i in range(SEQ + 2)]
    _send(harness, first)
    assert harness.wait_for(lambda: len(harness.clouds) == len(first), 20), log.read_text()
    assert all(((t == 0) | (t == 1)).all() for t in _intents(harness.clouds[SEQ - 1:]))
    # the camera stops: diagnostics turn stale while nothing arrives
    assert harness.wait_for(lambda: any(s.message == 'stale input' for d in diagnostics
                                        for s in d.status), 10)
    stale_seen = len(diagnostics)
    harness.clouds.clear()
    resumed = [first[-1] + 5.0 + i / FPS for i in range(2 * SEQ + 2)]
    _send(harness, resumed, pause=0.25)  # 2.5 s of frames: diagnostics tick meanwhile
    assert harness.wait_for(lambda: len(harness.clouds) == len(resumed), 20), log.read_text()
    intents = _intents(harness.clouds)
    assert all((t == 255).all() for t in intents[:SEQ - 1])
    assert all(((t == 0) | (t == 1)).all() for t in intents[SEQ - 1:])
    assert 'window reset: gap of 5.' in log.read_text()
    assert any(s.message == 'ok' for d in diagnostics[stale_seen:] for s in d.status)


def test_detector_node_reports_incompatible_qos_once(run):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    process, harness, log = run(reliability='reliable')
    best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    for _ in range(2):  # two incompatible publishers, one report
        publisher = harness.node.create_publisher(Image, '/camera/image_raw', best_effort)
        assert harness.wait_for(lambda: 'incompatible QoS' in log.read_text(), 20), \
            log.read_text()
        harness.spin(1.0)
        harness.node.destroy_publisher(publisher)
    text = log.read_text()
    assert text.count('incompatible QoS') == 1, text
    assert 'set -p reliability:=best_effort' in text
    _send(harness, [800.0, 800.1])  # the compatible publisher still gets through
    assert harness.wait_for(lambda: len(harness.clouds) == 2, 20), text
    assert process.poll() is None


def test_detector_node_warns_once_about_large_raw_input_under_fastdds_defaults(run):
    import rclpy
    from pedmtl_ros.config import dds_profile_set
    if rclpy.get_rmw_implementation_identifier() != 'rmw_fastrtps_cpp':
        pytest.skip('the warning is about Fast DDS')
    if dds_profile_set(os.environ):  # the node inherits this environment
        pytest.skip('a Fast DDS profile is set: the warning does not apply')
    process, harness, log = run()
    assert 'frames are' not in log.read_text()  # the small priming frames: no warning
    big = (360, 640)  # 675 KiB of bgr8, above the 512 KiB default segment
    for index, stamp in enumerate([900.0, 900.1]):
        count = len(harness.clouds)
        harness.image_pub.publish(rgb_to_image(_image(index, big), make_header(stamp, 'camera')))
        assert harness.wait_for(lambda: len(harness.clouds) > count, 30), log.read_text()
    text = log.read_text()
    assert text.count('/camera/image_raw frames are 675 KiB') == 1, text
    assert process.poll() is None


def test_detector_node_keeps_checkpoint_replaced_while_running(run, checkpoint, tmp_path):
    import shutil
    copy = tmp_path / 'replaced.safetensors'
    shutil.copy(checkpoint, copy)
    process, harness, log = run(checkpoint=copy)
    columns = ('u_min', 'v_min', 'u_max', 'v_max', 'score')

    def boxes():
        return [np.stack([cloud_to_table(c)[k] for k in columns]) for c in harness.clouds]

    _send(harness, [900.0 + i / FPS for i in range(3)])
    assert harness.wait_for(lambda: len(harness.clouds) == 3, 20), log.read_text()
    before = boxes()
    copy.write_bytes(b'not a checkpoint any more')
    harness.clouds.clear()
    _send(harness, [900.3 + i / FPS for i in range(3)])  # the same images, later stamps
    assert harness.wait_for(lambda: len(harness.clouds) == 3, 20), log.read_text()
    for a, b in zip(before, boxes()):
        np.testing.assert_array_equal(a, b)
    assert process.poll() is None
    assert 'error' not in log.read_text().lower()


def test_detector_node_sigterm_during_inference_exits_zero(run):
    # the shipped weights at 640x360 take tens of ms per frame: SIGTERM lands mid-frame
    from pedmtl_ros.checkpoint import default_checkpoint
    process, harness, log = run(checkpoint=default_checkpoint(), processing_rate=30.0)
    big = [rgb_to_image(_image(i, (360, 640)), make_header(1000.0 + i / 30, 'camera'))
           for i in range(40)]
    for msg in big[:20]:
        harness.image_pub.publish(msg)
        harness.spin(1 / 30)
    assert harness.wait_for(lambda: len(harness.clouds) >= 3, 30), log.read_text()
    for msg in big[20:23]:
        harness.image_pub.publish(msg)
        harness.spin(0.005)
    assert stop(process) == 0, log.read_text()[-4000:]
    assert 'Traceback' not in log.read_text()


def _jpeg(stamp, seed=0):
    import cv2
    from sensor_msgs.msg import CompressedImage
    data = cv2.imencode('.jpg', _image(seed)[..., ::-1])[1].tobytes()
    return CompressedImage(header=make_header(stamp, 'camera'), format='jpeg', data=data)


def _started(tmp_path, params, remaps=(), **harness_args):
    # a node and a harness on a fresh domain; the caller stops both
    _domain[0] = next_domain()
    log = tmp_path / 'node.log'
    values = {'reliability': 'reliable', 'conf_threshold': 0.1, 'warn_throttle_s': 0.0}
    values.update(params)
    process = start_node(_domain[0], values, log, remaps)
    return process, Harness(_domain[0], **harness_args), log


def test_detector_node_takes_the_demo_bags_compressed_images_with_the_defaults(
        tmp_path, checkpoint):
    from sensor_msgs.msg import CompressedImage
    process, harness, log = _started(tmp_path, {'checkpoint': checkpoint},
                                     image_topic='/camera/image_raw/compressed',
                                     image_type=CompressedImage)
    try:
        assert harness.wait_connected(process), log.read_text()
        assert harness.prime(_jpeg), log.read_text()
        stamps = [50.0 + i / FPS for i in range(SEQ)]
        for stamp in stamps:
            harness.image_pub.publish(_jpeg(stamp))
            harness.spin(0.15)
        assert harness.wait_for(lambda: len(harness.clouds) >= SEQ, 20), log.read_text()
        assert len(cloud_to_table(harness.clouds[-1])) > 0
        assert 'transport auto: taking compressed images from /camera/image_raw/compressed' \
            in log.read_text()
        # the raw subscription is gone once compressed images came
        raw = harness.node.count_subscribers('/camera/image_raw')
        assert harness.wait_for(lambda: harness.node.count_subscribers('/camera/image_raw') == 0,
                                10), raw
    finally:
        assert stop(process) == 0, log.read_text()
        harness.close()


def test_detector_node_in_a_namespace_moves_its_topics_but_not_diagnostics(tmp_path, checkpoint):
    process, harness, log = _started(tmp_path, {'checkpoint': checkpoint}, ['__ns:=/front'],
                                     image_topic='/front/camera/image_raw',
                                     intent_topic='/front/pedestrians/intent')
    try:
        diagnostics = _diagnostics(harness)
        assert harness.wait_connected(process), log.read_text()
        assert harness.prime(lambda t: rgb_to_image(_image(0), make_header(t, 'camera'))), \
            log.read_text()
        _send(harness, [60.0, 60.1])
        text = log.read_text()
        assert 'input /front/camera/image_raw (raw), /front/camera/image_raw/compressed ' \
               '(compressed), reliable; output /front/pedestrians/intent, ' \
               '/front/pedestrians/image_annotated, /front/pedestrians/markers' in text, text
        assert harness.node.count_publishers('/pedestrians/intent') == 0
        assert harness.wait_for(lambda: diagnostics, 10)
    finally:
        assert stop(process) == 0, log.read_text()
        harness.close()


@pytest.mark.parametrize('param,line', [
    ('transport:=foo', "parameter transport: 'foo' is not one of auto, raw, compressed"),
    ('reliability:=RELIABLE',
     "parameter reliability: 'RELIABLE' is not one of best_effort, reliable")])
def test_detector_node_refuses_an_unknown_choice_with_one_line(param, line):
    _domain[0] = next_domain()
    assert _startup_failure(_domain[0], param) == (2, [f'detector_node: error: {line}'])


def _change_state(harness, transition):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    request = ChangeState.Request(transition=Transition(
        id=getattr(Transition, f'TRANSITION_{transition.upper()}')))
    return _call(harness, ChangeState, '/detector_node/change_state', request).success


def _state(harness):
    from lifecycle_msgs.srv import GetState
    return _call(harness, GetState, '/detector_node/get_state',
                 GetState.Request()).current_state.label


def test_detector_node_lifecycle_configure_activate_deactivate_cleanup(tmp_path, checkpoint):
    process, harness, log = _started(tmp_path, {'checkpoint': checkpoint, 'autostart': False})
    try:
        assert _state(harness) == 'unconfigured'
        assert harness.image_pub.get_subscription_count() == 0
        assert _change_state(harness, 'configure') and _state(harness) == 'inactive'
        assert 'engine warm in' in log.read_text()
        assert harness.image_pub.get_subscription_count() == 0  # inactive: not subscribed
        assert _change_state(harness, 'activate') and _state(harness) == 'active'
        assert harness.wait_connected(process), log.read_text()
        assert harness.prime(lambda t: rgb_to_image(_image(0), make_header(t, 'camera')))
        _send(harness, [70.0 + i / FPS for i in range(SEQ)])
        assert (cloud_to_table(harness.clouds[-1])['intent'] != 255).all()
        # inactive: unsubscribed, and images sent now come back as nothing
        assert _change_state(harness, 'deactivate') and _state(harness) == 'inactive'
        assert harness.wait_for(lambda: harness.image_pub.get_subscription_count() == 0, 10)
        harness.clouds.clear()
        harness.image_pub.publish(rgb_to_image(_image(1), make_header(80.0, 'camera')))
        harness.spin(1.0)
        assert harness.clouds == []
        # active again: a new window, so intent is unknown until it refills
        assert _change_state(harness, 'activate')
        assert harness.wait_for(lambda: harness.image_pub.get_subscription_count() > 0, 10)
        harness.spin(0.5)
        _send(harness, [80.1 + i / FPS for i in range(SEQ)])
        intents = _intents(harness.clouds[-SEQ:])
        assert (intents[0] == 255).all() and (intents[-1] != 255).all()
        # cleanup frees the model and the publishers; configure builds them again
        assert _change_state(harness, 'deactivate') and _change_state(harness, 'cleanup')
        assert _state(harness) == 'unconfigured'
        assert harness.wait_for(lambda: harness.cloud_sub.get_publisher_count() == 0, 10)
        assert _change_state(harness, 'configure') and _state(harness) == 'inactive'
    finally:
        assert stop(process) == 0, log.read_text()[-4000:]
        harness.close()
    assert 'Traceback' not in log.read_text()


def test_detector_node_bridges_a_short_gap_and_counts_it(run):
    _, harness, log = run()
    diagnostics = _diagnostics(harness)
    stamps = [90.0 + i / FPS for i in range(SEQ)]
    stamps += [stamps[-1] + 0.3 + i / FPS for i in range(3)]  # two frames missed
    _send(harness, stamps)
    intents = _intents(harness.clouds)
    assert all((t != 255).all() for t in intents[SEQ - 1:]), intents
    assert 'gap of 0.3' not in log.read_text()

    def bridged():
        values = [{kv.key: kv.value for kv in s.values} for d in diagnostics for s in d.status]
        return values and int(values[-1]['gaps_bridged']) >= 1 and values[-1]

    assert harness.wait_for(bridged, 10)
    assert int(bridged()['frames_with_unknown_intent']) >= SEQ - 1
