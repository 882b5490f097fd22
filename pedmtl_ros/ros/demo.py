"""
``pedmtl demo``: the product end to end on the shipped bag.

It starts ``detector_node`` from the colcon install, plays the bag in this process (so it
knows when each image went out), runs a planner-style subscriber that prints every
pedestrian's track id, box, ``p_cross`` and intent, and ends with a summary against the bag's
``/pie/ground_truth``. The annotated stream is written to ``OUT/demo_annotated.mp4``.
"""

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time

import cv2
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from pedmtl_ros.config import config_dir, dds_profile_set, LARGE_IMAGES_PROFILE
from pedmtl_ros.data.bags import read_bag, table_from_cloud, TRUTH_TOPIC
from pedmtl_ros.errors import InputError
from pedmtl_ros.replay import match_truth
from pedmtl_ros.ros.conversions import cloud_to_table, image_to_rgb
from pedmtl_ros.ros.player import message_class
from pedmtl_ros.tracking import count_id_switches
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2


def launch_node(params, env=None):
    """
    Start ``detector_node`` (the installed executable beside this one, else the module).

    :param params: ``{name: value}`` passed as ``-p name:=value``
    :param env: the node's environment (default: this process's)
    :returns: ``(process, log)``: the ``Popen`` and a list that collects its output lines
    """
    here = Path(sys.argv[0]).resolve().parent
    candidate = here / 'detector_node'
    command = ([str(candidate)] if candidate.is_file() else
               [sys.executable, '-m', 'pedmtl_ros.ros.detector_node'])
    command += ['--ros-args'] + [arg for name, value in params.items()
                                 for arg in ('-p', f'{name}:={value}')]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, env=env)
    log = []
    threading.Thread(target=lambda: log.extend(process.stdout), daemon=True).start()
    return process, log


def node_environment(environ):
    """
    Give the demo's node the shipped Fast DDS profile for large images, unless one is set.

    The demo subscribes to the raw annotated images (675 KiB a frame), which overflow Fast
    DDS's default shared-memory segment and stall the intent stream
    (:func:`~pedmtl_ros.ros.detector_node.large_image_warning`).

    :param environ: this process's environment
    :returns: the node's environment (a new dict)
    """
    env = dict(environ)
    if not dds_profile_set(env):
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(config_dir() / LARGE_IMAGES_PROFILE)
    return env


def stop_node(process, timeout=20.0):
    """
    Stop a node with SIGTERM (SIGKILL after ``timeout``).

    :param process: the ``Popen``
    :param timeout: seconds to wait for a clean exit
    """
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def wait_for_node(executor, node, image_pub, process, lines, startup_s):
    """
    Spin until the node subscribes to the images and publishes intent.

    :param executor: the executor spinning our node
    :param node: our rclpy node
    :param image_pub: our image publisher
    :param process: the node's ``Popen``
    :param lines: the node's output lines (for the error)
    :param startup_s: seconds to wait
    :raises InputError: when the node exits or does not connect in time
    """
    deadline = time.monotonic() + startup_s
    while image_pub.get_subscription_count() == 0 or \
            node.count_publishers('/pedestrians/intent') == 0:
        if process.poll() is not None or time.monotonic() > deadline:
            raise InputError('detector_node', 'did not start: ' +
                             (''.join(lines).strip().splitlines() or ['no output'])[-1])
        executor.spin_once(timeout_sec=0.05)
    executor.spin_once(timeout_sec=0.5)


def _row_text(row):
    p_cross = '?' if math.isnan(row['p_cross']) else f'{row["p_cross"]:.2f}'
    intent = {255: 'unknown', 1: 'cross'}.get(int(row['intent']), 'stay')
    return (f'#{row["track_id"]} [{row["u_min"]:.0f},{row["v_min"]:.0f},{row["u_max"]:.0f},'
            f'{row["v_max"]:.0f}] p_cross={p_cross} intent={intent}')


def _percentile(values, q):
    return float(np.percentile(values, q)) if values else math.nan


def summarize(outputs, truth, sent, diagnostics):
    """
    Score the node's outputs against the bag's ground truth.

    :param outputs: ``{stamp_ns: (table, receive_wall_time)}``
    :param truth: ``{stamp_ns: table}`` from ``/pie/ground_truth``
    :param sent: ``{stamp_ns: publish_wall_time}`` of the images
    :param diagnostics: the last ``{key: value}`` of the node's diagnostics
    :returns: a JSON-ready dict; ``latency_ms_per_frame`` lists ``[stamp, ms]`` of every
        output frame in stamp order (stamps in seconds), ``slowest_frames`` the five slowest
        of them with their position among the outputs
    """
    detections = matched = correct = known = 0
    id_pairs = []
    latencies = []
    per_frame = []
    for stamp, (table, received) in sorted(outputs.items()):
        if stamp in sent:
            latencies.append((received - sent[stamp]) * 1e3)
            per_frame.append([stamp * 1e-9, latencies[-1]])
        detections += len(table)
        gt = truth.get(stamp)
        pairs = []
        for d, g in ([] if gt is None else match_truth(table, gt)):
            matched += 1
            pairs.append((int(gt['track_id'][g]), int(table['track_id'][d])))
            if table['intent'][d] != 255 and gt['intent'][g] != 255:
                known += 1
                correct += int(table['intent'][d] == gt['intent'][g])
        id_pairs.append(pairs)
    gt_boxes = sum(len(truth[s]) for s in outputs if s in truth)
    return {
        'frames_sent': len(sent), 'frames_out': len(outputs), 'detections': detections,
        'matched_to_truth': matched, 'truth_boxes_in_output_frames': gt_boxes,
        'recall_at_iou50': matched / gt_boxes if gt_boxes else math.nan,
        'intention_scored': known,
        'intention_accuracy': correct / known if known else math.nan,
        'id_switches': count_id_switches(id_pairs),
        'latency_ms_p50': _percentile(latencies, 50), 'latency_ms_p95': _percentile(latencies, 95),
        'slowest_frames': [{'output': int(i), 'stamp': per_frame[i][0],
                            'latency_ms': per_frame[i][1]}
                           for i in np.argsort([-ms for _, ms in per_frame],
                                               kind='stable')[:5]],
        'latency_ms_per_frame': per_frame,
        'node_dropped': diagnostics.get('dropped'), 'node_skipped_by_rate':
            diagnostics.get('skipped_by_rate'), 'node_processing_ms':
            diagnostics.get('processing_ms')}


def run_demo(bag, out_dir, checkpoint=None, rate=1.0, quiet=False, startup_s=90.0):
    """
    Run the demo.

    :param bag: the bag directory
    :param out_dir: where the annotated video and ``demo_summary.json`` go
    :param checkpoint: the node's checkpoint (default: the shipped demo weights)
    :param rate: playback speed
    :param quiet: print only the summary
    :param startup_s: seconds to wait for the node
    :returns: the summary dict
    :raises InputError: when the bag is unreadable or the node does not start
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    messages = read_bag(bag)
    if not messages:
        raise InputError(str(bag), 'the bag holds no messages')
    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        raw = [(c.topic, t, bytes(d)) for c, t, d in reader.messages()]
    truth = {}
    for topic, _, msg in messages:
        if topic == TRUTH_TOPIC:
            truth[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = \
                table_from_cloud(msg)
    image_topic = next(t for t in types if t.startswith('/camera/image_raw'))
    domain = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    params = {'reliability': 'reliable'}  # the default transport takes either
    if checkpoint:
        params['checkpoint'] = checkpoint
    node, node_log = launch_node(params, node_environment(os.environ))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    demo = rclpy.create_node('pedmtl_demo_planner', context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(demo)
    outputs, frames, diagnostics = {}, [], {}

    def on_intent(msg):
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        table = cloud_to_table(msg)
        outputs[stamp] = (table, time.monotonic())
        if not quiet:
            rows = ', '.join(_row_text(r) for r in table)
            print(f't={(stamp - raw[0][1]) * 1e-9:6.3f}s {len(table)} pedestrians' +
                  (f': {rows}' if rows else ''))

    def on_diagnostics(msg):
        for status in msg.status:
            if status.name.startswith('pedmtl_ros'):
                diagnostics.update({kv.key: kv.value for kv in status.values})

    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    demo.create_subscription(PointCloud2, '/pedestrians/intent', on_intent, qos)
    demo.create_subscription(Image, '/pedestrians/image_annotated',
                             lambda m: frames.append(image_to_rgb(m)), 10)
    demo.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    publishers = {topic: demo.create_publisher(message_class(kind), topic, qos)
                  for topic, kind in types.items() if topic != TRUTH_TOPIC}
    sent = {}
    try:
        wait_for_node(executor, demo, publishers[image_topic], node, node_log, startup_s)
        start = time.monotonic()
        first = raw[0][1]
        for topic, timestamp, data in raw:
            if topic == TRUTH_TOPIC:
                continue
            due = start + (timestamp - first) / 1e9 / rate
            while time.monotonic() < due:
                executor.spin_once(timeout_sec=max(0.0, min(0.005, due - time.monotonic())))
            publishers[topic].publish(data)
            if topic == image_topic:
                sent[timestamp] = time.monotonic()
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    finally:
        stop_node(node)
        executor.shutdown()
        demo.destroy_node()
        rclpy.shutdown(context=context)
    summary = summarize(outputs, truth, sent, diagnostics)
    summary['node_exit_code'] = node.returncode
    if frames:
        path = out_dir / 'demo_annotated.mp4'
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*'mp4v'), 10.0,
                                 frames[0].shape[1::-1])
        for rgb in frames:
            writer.write(np.ascontiguousarray(rgb[..., ::-1]))
        writer.release()
        cv2.imwrite(str(out_dir / 'demo_frame.png'), frames[len(frames) // 2][..., ::-1])
        summary['annotated_video'] = str(path)
    (out_dir / 'demo_summary.json').write_text(json.dumps(summary, indent=2))
    return summary


def format_summary(summary, title='demo summary'):
    """
    Render a summary dict, one ``key: value`` line each (per-frame lists stay in the JSON).

    :param summary: the dict of :func:`summarize` (or of the soak)
    :param title: the first line
    :returns: a multi-line string
    """
    def fmt(value):
        if isinstance(value, float):
            return f'{value:.3f}'
        if isinstance(value, list) and value and isinstance(value[0], dict):
            return '; '.join(', '.join(f'{k} {fmt(v)}' for k, v in item.items())
                             for item in value)
        return str(value)
    shown = {k: v for k, v in summary.items() if k != 'latency_ms_per_frame'}
    return '\n'.join([title] + [f'  {k}: {fmt(v)}' for k, v in shown.items()])
