"""
``pedmtl soak``: ``detector_node`` under a steady camera stream for minutes, measured.

The bag's images are replayed in a loop at a fixed rate and restamped with the current time,
as a camera that never stops would stamp them. Every second the soak records the node's
resident memory (``/proc/PID/status``), the frames sent and the clouds received, the
pipeline latency of each cloud (its arrival time minus its image stamp), and the CPU time a
hypervisor took from this machine (``steal`` in ``/proc/stat``), which tells a burst of slow
frames caused by the host from one caused by the node. At the end it judges
three bars and writes ``soak.json`` and ``soak.png``:

- memory: the resident set after warm-up grows by less than 5%;
- latency: no queue builds up. The p95 of the last third of the run (after warm-up) is at
  most 1.2 times that of the first third, times the drift of the node's own per-frame
  processing time (from ``/diagnostics``), plus one input period. A queue raises the latency
  while each frame's work stays the same; a machine that slows down raises both, and is
  reported (``latency_drift``, ``processing_drift``) but not judged. The input period is
  the longest an image waits for a busy worker without a queue (the node keeps the newest),
  a wait that appears once the processing time crosses the frame budget;
- the node is still running and exits 0 on SIGTERM.
"""

import json
import math
import os
from pathlib import Path
import tempfile
import time

import cv2
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from pedmtl_ros.errors import InputError
from pedmtl_ros.plotting import line_plot
from pedmtl_ros.ros import conversions
from pedmtl_ros.ros.conversions import stamp_to_seconds
from pedmtl_ros.ros.demo import launch_node, stop_node, wait_for_node
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CompressedImage, Image, PointCloud2

RSS_GROWTH_BAR = 0.05
DRIFT_BAR = 1.2


def rss_mb(pid):
    """
    Read a process's resident set size.

    :param pid: the process id
    :returns: megabytes (MiB), or NaN when the process is gone
    """
    try:
        with open(f'/proc/{pid}/status', encoding='ascii') as handle:
            for line in handle:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return math.nan


def cpu_steal_s(path='/proc/stat'):
    """
    Read the CPU time a hypervisor has taken from this machine since boot.

    On a virtual machine, time the host gives to other guests while this one has work to do
    is counted as ``steal``: the eighth figure (after user, nice, system, idle, iowait, irq
    and softirq) on the first, all-CPU line of ``/proc/stat``, in clock ticks.

    :param path: the kernel's CPU statistics
    :returns: seconds, summed over all CPUs, or ``None`` where the file or the field is
        missing (not Linux, or a kernel without it)
    """
    try:
        with open(path, encoding='ascii') as handle:
            fields = handle.readline().split()
        if fields[0] != 'cpu':
            return None
        return int(fields[8]) / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        return None


def rss_growth(times, rss, warmup_s):
    """
    Measure memory growth after warm-up.

    :param times: ``[S]`` seconds since the start
    :param rss: ``[S]`` resident set sizes
    :param warmup_s: seconds to ignore at the start
    :returns: ``(baseline, final, growth)``: the median of the first 10% of samples after
        warm-up, the median of the last 10%, and ``final / baseline - 1``
    :raises ValueError: when fewer than 2 samples follow the warm-up
    """
    times, rss = np.asarray(times, float), np.asarray(rss, float)
    kept = rss[(times >= warmup_s) & np.isfinite(rss)]
    if len(kept) < 2:
        raise ValueError(f'{len(kept)} memory samples after a {warmup_s:g} s warm-up; need 2')
    tenth = max(1, len(kept) // 10)
    baseline, final = float(np.median(kept[:tenth])), float(np.median(kept[-tenth:]))
    return baseline, final, final / baseline - 1.0


def latency_drift(times, latencies, warmup_s):
    """
    Compare the latency p95 of the last third of the run with the first third.

    Each third's figure is the median over its seconds of each second's p95, so a queue that
    builds up (every late second slower) shows, and a few seconds of outside load do not.

    :param times: ``[L]`` arrival times (seconds since the start)
    :param latencies: ``[L]`` latencies in ms
    :param warmup_s: seconds to ignore at the start
    :returns: ``(first_p95, last_p95, ratio)``
    :raises ValueError: when a third holds no latency
    """
    times, latencies = np.asarray(times, float), np.asarray(latencies, float)
    keep = times >= warmup_s
    times, latencies = times[keep], latencies[keep]
    if not len(times):
        raise ValueError(f'no output after a {warmup_s:g} s warm-up')
    span = (times.max() - warmup_s) / 3.0
    p95 = per_second(times, latencies, int(times.max()) + 1, lambda v: np.percentile(v, 95))
    seconds = np.arange(len(p95))
    first = p95[(seconds < warmup_s + span) & np.isfinite(p95)]
    last = p95[(seconds + 1.0 > times.max() - span) & np.isfinite(p95)]
    if not len(first) or not len(last):
        raise ValueError('too few outputs to compare the first and last thirds')
    a, b = float(np.median(first)), float(np.median(last))
    return a, b, b / a


def per_second(times, values, seconds, reducer):
    """
    Reduce values into one-second bins.

    :param times: ``[L]`` seconds since the start
    :param values: ``[L]``
    :param seconds: the number of bins
    :param reducer: ``array -> float`` (for example the p95)
    :returns: ``[seconds]`` (NaN for empty bins)
    """
    times, values = np.asarray(times, float), np.asarray(values, float)
    out = np.full(seconds, math.nan)
    bins = np.floor(times).astype(int)
    for second in range(seconds):
        chosen = values[bins == second]
        if len(chosen):
            out[second] = reducer(chosen)
    return out


def _image_messages(bag):
    from rosbags.rosbag2 import Reader
    with Reader(bag) as reader:
        images = [c for c in reader.connections if c.topic.startswith('/camera/image_raw')]
        if not images:
            raise InputError(str(bag), 'the bag holds no /camera/image_raw topic')
        kind = CompressedImage if images[0].topic.endswith('/compressed') else Image
        data = [bytes(raw) for _, _, raw in reader.messages(connections=images[:1])]
    if not data:
        raise InputError(str(bag), 'the bag holds no images')
    return images[0].topic, kind, [deserialize_message(raw, kind) for raw in data]


def resize_images(images, size):
    """
    Rescale a bag's images, as a camera of another resolution would send them.

    Compressed images are decoded, resized (bilinear) and encoded again in their own format
    (JPEG at quality 90, or PNG); raw ones come back as ``bgr8``.

    :param images: ``sensor_msgs/CompressedImage`` or ``sensor_msgs/Image`` messages
    :param size: ``(width, height)``
    :returns: new messages of the same type, with the same headers, in order
    :raises ValueError: for a side below 1 or above 8192
    :raises MessageError: for an image the node could not decode either
    """
    if len(size) != 2 or not all(1 <= int(side) <= 8192 for side in size):
        raise ValueError(f'image size {tuple(size)} must be (width, height), each 1 to 8192')
    size = (int(size[0]), int(size[1]))
    out = []
    for msg in images:
        if isinstance(msg, CompressedImage):
            rgb = cv2.resize(conversions.compressed_to_rgb(msg), size,
                             interpolation=cv2.INTER_LINEAR)
            png = 'png' in msg.format.lower()
            data = cv2.imencode('.png' if png else '.jpg', rgb[..., ::-1],
                                [] if png else [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
            out.append(CompressedImage(header=msg.header, format=msg.format,
                                       data=data.tobytes()))
        else:
            rgb = cv2.resize(conversions.image_to_rgb(msg), size, interpolation=cv2.INTER_LINEAR)
            out.append(conversions.rgb_to_image(rgb, msg.header))
    return out


def raw_images(images):
    """
    Decode compressed images into raw ones, as a camera driver without compression sends them.

    :param images: ``sensor_msgs/CompressedImage`` messages (others pass unchanged)
    :returns: ``sensor_msgs/Image`` messages in ``bgr8``, with the same headers, in order
    :raises MessageError: for an image the node could not decode either
    """
    return [conversions.rgb_to_image(conversions.compressed_to_rgb(msg), msg.header)
            if isinstance(msg, CompressedImage) else msg for msg in images]


def parse_node_params(items):
    """
    Read ``NAME:=VALUE`` node parameters, as ``ros2 run ... -p`` takes them.

    :param items: strings such as ``lookahead:=false``
    :returns: ``{name: value}``, the values verbatim (the node parses them)
    :raises ValueError: for an item without ``:=`` or with an empty name
    """
    params = {}
    for item in items:
        name, sep, value = item.partition(':=')
        if not sep or not name.strip():
            raise ValueError(f'node parameter {item!r} is not NAME:=VALUE')
        params[name.strip()] = value
    return params


def run_soak(bag, out_dir, seconds=600.0, rate_hz=30.0, warmup_s=None, checkpoint=None,
             startup_s=90.0, log=print, annotated=False, node_params=None, size=None,
             raw=False):
    """
    Run the soak and write ``soak.json`` and ``soak.png``.

    :param bag: the bag whose images loop
    :param out_dir: where the outputs go
    :param seconds: how long to stream
    :param rate_hz: images per second
    :param warmup_s: seconds not judged at the start (default: 10% of the run, at least 5 s)
    :param checkpoint: the node's checkpoint (default: the shipped demo weights)
    :param startup_s: seconds to wait for the node
    :param log: where a line per minute goes
    :param annotated: also subscribe to ``/pedestrians/image_annotated`` (reliable, depth 10),
        as a viewer such as RViz does, and count the images in ``annotated_images_received``
    :param node_params: further ``{name: value}`` node parameters (``-p name:=value``),
        recorded in the summary as ``node_params``
    :param size: ``(width, height)`` to rescale the bag's images to first
        (:func:`resize_images`; ``None``: as recorded)
    :param raw: send compressed images decoded, as ``sensor_msgs/Image`` on the raw topic
        (:func:`raw_images`); the node takes the raw transport. Frames over 512 KiB need the
        shipped Fast DDS profile in this process's environment, for both ends
    :returns: the summary dict (also in ``soak.json``); ``passed`` says whether all bars held
    :raises InputError: when the bag has no images or the node does not start
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    warmup_s = max(5.0, 0.1 * seconds) if warmup_s is None else warmup_s
    topic, kind, images = _image_messages(bag)
    if size is not None:
        images = resize_images(images, size)
    if raw and kind is CompressedImage:
        images, kind = raw_images(images), Image
        topic = topic[:-len('/compressed')] if topic.endswith('/compressed') else topic
    params = {'transport': 'compressed' if kind is CompressedImage else 'raw'}
    if checkpoint:
        params['checkpoint'] = checkpoint
    params.update(node_params or {})
    process, node_log = launch_node(params)
    context = rclpy.Context()
    # not this command line: rcl would take its --param NAME:=VALUE for remap rules
    rclpy.init(args=[], context=context)
    node = rclpy.create_node('pedmtl_soak', context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    arrivals, latencies, diagnostics = [], [], {}
    processing = {'t': [], 'ms': []}
    start = [math.inf]

    def on_intent(msg):
        now = node.get_clock().now().nanoseconds * 1e-9
        arrivals.append(time.monotonic() - start[0])
        latencies.append((now - stamp_to_seconds(msg.header.stamp)) * 1e3)

    def on_diagnostics(msg):
        for status in msg.status:
            if status.name.startswith('pedmtl_ros'):
                diagnostics.update({kv.key: kv.value for kv in status.values})
                if math.isfinite(start[0]):  # the stream has started
                    processing['t'].append(time.monotonic() - start[0])
                    processing['ms'].append(float(diagnostics.get('processing_ms', 'nan')))

    node.create_subscription(PointCloud2, '/pedestrians/intent', on_intent,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    viewed = [0]
    if annotated:
        node.create_subscription(Image, '/pedestrians/image_annotated',
                                 lambda _: viewed.__setitem__(0, viewed[0] + 1), 10)
    publisher = node.create_publisher(kind, topic, QoSProfile(
        depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    samples = {'t': [], 'rss_mb': [], 'sent': [], 'steal_s': []}
    sent = 0
    alive = True
    try:
        wait_for_node(executor, node, publisher, process, node_log, startup_s)
        start[0] = time.monotonic()
        stolen = cpu_steal_s()
        next_sample = 0.0
        while True:
            elapsed = time.monotonic() - start[0]
            if elapsed >= seconds:
                break
            if elapsed >= next_sample:
                samples['t'].append(elapsed)
                samples['rss_mb'].append(rss_mb(process.pid))
                samples['sent'].append(sent)
                now_stolen = cpu_steal_s()
                samples['steal_s'].append(None if None in (stolen, now_stolen)
                                          else now_stolen - stolen)  # since the last sample
                stolen = now_stolen
                if int(next_sample) % 60 == 0 and next_sample:
                    log(f'soak {next_sample:.0f}/{seconds:.0f} s: rss '
                        f'{samples["rss_mb"][-1]:.0f} MB, {sent} sent, '
                        f'{len(arrivals)} clouds')
                next_sample += 1.0
            message = images[sent % len(images)]
            message.header.stamp = node.get_clock().now().to_msg()
            publisher.publish(message)
            sent += 1
            due = start[0] + sent / rate_hz
            while time.monotonic() < due:
                executor.spin_once(timeout_sec=max(0.0, min(0.005, due - time.monotonic())))
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        alive = process.poll() is None
    finally:
        stop_node(process)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    summary = summarize(samples, arrivals, latencies, sent, seconds, rate_hz, warmup_s,
                        diagnostics, processing)
    # the node's own line on its warm-up: how long, and the order its heads chose
    warm = [line.strip() for line in node_log if 'engine warm in' in line]
    # CPU time the host took, all CPUs together: the whole run, and the most in one second
    steal = [v for v in samples['steal_s'] if v is not None]
    summary.update(steal_cpu_s=sum(steal) if steal else None,
                   steal_cpu_s_max_per_second=max(steal) if steal else None)
    # what the node was sent: the images' size, and their mean size on the wire
    first = images[0]
    shape = conversions.compressed_to_rgb(first).shape if kind is CompressedImage else (
        first.height, first.width)
    summary.update(transport=params['transport'], image_width=int(shape[1]),
                   image_height=int(shape[0]),
                   image_kib_mean=float(np.mean([len(m.data) for m in images])) / 1024.0)
    summary.update(node_alive_at_end=alive, node_exit_code=process.returncode,
                   node_params=dict(node_params or {}),
                   node_warm_up=warm[0][warm[0].index('engine warm in'):] if warm else None)
    if annotated:
        summary['annotated_images_received'] = viewed[0]
    summary['passed'] = bool(summary['rss_ok'] and summary['latency_ok'] and alive and
                             process.returncode == 0)
    seconds_run = len(samples['t'])
    p95 = per_second(arrivals, latencies, seconds_run, lambda v: np.percentile(v, 95))
    work = per_second(processing['t'], processing['ms'], seconds_run, np.median)
    record = {'summary': summary, 'per_second': {
        't': samples['t'], 'rss_mb': samples['rss_mb'], 'sent': samples['sent'],
        'latency_p95_ms': [None if math.isnan(v) else v for v in p95.tolist()],
        'processing_ms': [None if math.isnan(v) else v for v in work.tolist()],
        'steal_cpu_s': samples['steal_s']}}
    (out_dir / 'soak.json').write_text(json.dumps(record, indent=2))
    plot_soak(out_dir / 'soak.png', samples['t'], samples['rss_mb'], p95, work,
              samples['steal_s'])
    return summary


def summarize(samples, arrivals, latencies, sent, seconds, rate_hz, warmup_s, diagnostics,
              processing=None):
    """
    Judge a soak.

    :param samples: ``{'t', 'rss_mb', 'sent'}`` lists, one entry per second
    :param arrivals: seconds since the start of each cloud's arrival
    :param latencies: each cloud's latency in ms
    :param sent: images sent
    :param seconds: the requested duration
    :param rate_hz: the image rate
    :param warmup_s: seconds not judged
    :param diagnostics: the node's last diagnostics ``{key: value}``
    :param processing: ``{'t', 'ms'}`` lists: each diagnostics message's arrival (seconds
        since the start) and the node's processing time of its last frame (engine and output)
    :returns: a JSON-ready dict with the figures, the node's own timings of its last frames
        (``node_latency_ms_p50`` ... ``node_overhead_ms_p50``, the overhead's parts
        ``node_transport_ms_p50`` ... ``node_output_ms_p50``, the engine's stages
        ``node_engine_trunk_ms_p50`` ... where the node reports them, and over the whole run
        ``node_frames_waited_for_steps_ahead`` and ``node_frames_rolled_inline``; all from
        its diagnostics) and
        ``rss_ok`` / ``latency_ok``. ``latency_ok`` holds when the last third's latency p95
        is at most ``latency_bound_ms``: :data:`DRIFT_BAR` times the first third's, times
        ``processing_drift`` (1 when the node's processing times are too few to split into
        thirds), plus ``wait_allowance_ms``, one input period. ``queue_drift`` is the last
        third's p95 over the first's divided by ``processing_drift``, without the allowance
    :raises ValueError: when the run is too short to judge
    """
    baseline, final, growth = rss_growth(samples['t'], samples['rss_mb'], warmup_s)
    first, last, ratio = latency_drift(arrivals, latencies, warmup_s)
    work = None  # the same thirds of the node's processing time, when it reported enough
    if processing:
        times, ms = np.asarray(processing['t'], float), np.asarray(processing['ms'], float)
        try:
            work = latency_drift(times[np.isfinite(ms)], ms[np.isfinite(ms)], warmup_s)
        except ValueError:
            pass
    speed = work[2] if work else 1.0  # the machine's speed, taken out
    # without a queue, an image waits at most one input period for a busy worker
    wait_ms = 1e3 / rate_hz
    bound = DRIFT_BAR * first * speed + wait_ms
    received = int(diagnostics.get('received', 0) or 0)
    dropped = int(diagnostics.get('dropped', 0) or 0)
    # the node's own view of its last frames: publish time minus stamp, and its engine share
    node_timing = {f'node_{key}': float(diagnostics.get(key, 'nan'))
                   for key in ('latency_ms_p50', 'latency_ms_p95', 'engine_ms_p50',
                               'overhead_ms_p50', 'transport_ms_p50', 'handoff_ms_p50',
                               'decode_ms_p50', 'output_ms_p50')}
    # the engine's stages, as the node names them (engine_trunk_ms_p50, ...), and its frames
    # that waited for the steps ahead or took them inline
    node_timing.update({f'node_{key}': float(value) for key, value in diagnostics.items()
                        if key.startswith('engine_') and key.endswith('_ms_p50')})
    node_timing.update({f'node_{key}': int(diagnostics.get(key, 0) or 0)
                        for key in ('frames_waited_for_steps_ahead', 'frames_rolled_inline')})
    return {
        'seconds': seconds, 'rate_hz': rate_hz, 'warmup_s': warmup_s, 'images_sent': sent,
        'clouds_received': len(latencies),
        'node_received_for_processing': received, 'node_dropped_busy': dropped,
        'node_skipped_by_rate': int(diagnostics.get('skipped_by_rate', 0) or 0),
        'drop_rate_busy': dropped / received if received else math.nan,
        'output_fraction': len(latencies) / sent if sent else math.nan,
        'rss_mb_baseline': baseline, 'rss_mb_final': final, 'rss_growth': growth,
        'rss_mb_max': float(np.nanmax(samples['rss_mb'])),
        'latency_ms_p50': float(np.percentile(latencies, 50)),
        'latency_ms_p95': float(np.percentile(latencies, 95)),
        'latency_p95_first_third_ms': first, 'latency_p95_last_third_ms': last,
        'latency_drift': ratio,
        'processing_ms_first_third': work[0] if work else math.nan,
        'processing_ms_last_third': work[1] if work else math.nan,
        'processing_drift': work[2] if work else math.nan,
        'queue_drift': ratio / speed, 'wait_allowance_ms': wait_ms, 'latency_bound_ms': bound,
        **node_timing,
        'rss_ok': growth < RSS_GROWTH_BAR, 'latency_ok': last <= bound}


def plot_soak(path, times, rss, p95, processing=None, steal=None):
    """
    Plot memory, and latency p95 beside the node's processing time, one panel each.

    The host's steal time goes on the latency panel, in CPU-milliseconds a second, where a
    burst of slow frames that it caused lines up with it.

    :param path: the PNG
    :param times: ``[S]`` seconds
    :param rss: ``[S]`` MB
    :param p95: ``[S]`` ms (NaN where no cloud arrived)
    :param processing: ``[S]`` ms, the node's processing time per frame (NaN where its
        diagnostics had none), or ``None``
    :param steal: ``[S]`` CPU-seconds a hypervisor took in each second (``None`` entries
        where unknown), or ``None``
    :returns: the path
    """
    series = {'latency p95': (times, p95)}
    if processing is not None:
        series['node processing'] = (times, processing)
    if steal is not None and any(v is not None for v in steal):
        series['host steal, CPU-ms/s'] = (times, np.array(
            [math.nan if v is None else 1e3 * v for v in steal], dtype=np.float64))
    with tempfile.TemporaryDirectory() as scratch:
        top = line_plot(Path(scratch) / 'rss.png', {'node RSS': (times, rss)}, 'seconds', 'MB',
                        'detector_node resident memory')
        bottom = line_plot(Path(scratch) / 'p95.png', series, 'seconds', 'ms',
                           'pipeline latency p95, processing time and steal per second')
        cv2.imwrite(str(path), np.vstack([cv2.imread(str(top)), cv2.imread(str(bottom))]))
    return path
