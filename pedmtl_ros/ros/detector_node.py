"""
``detector_node``: camera images in, pedestrians with crossing intention out.

A lifecycle node, kept thin: it declares parameters, picks QoS and leaves the frames to one
worker thread, which owns every torch call. Configure starts the worker, which loads the
checkpoint and warms the engine up; activate subscribes (:mod:`~pedmtl_ros.ros.intake`) and
opens the publishers; deactivate stops taking images; cleanup frees the model. With
``autostart`` (the default) ``ros2 run`` configures and activates it at once.

Each frame the worker takes the newest image due, converts it, runs the per-frame logic
(:class:`~pedmtl_ros.stream.PedestrianStream`) and publishes ``pedestrians/intent``. The
executor serves everything else: camera info, diagnostics, parameters, lifecycle services.
"""

from collections import deque
import math
import os
import sys
import threading
import time

import cv2
from diagnostic_msgs.msg import DiagnosticArray
from pedmtl_ros.checkpoint import default_checkpoint, load_checkpoint
from pedmtl_ros.engine import pin_malloc, StreamingEngine
from pedmtl_ros.errors import MessageError, PedmtlError
from pedmtl_ros.geometry import PIE_SIZE
from pedmtl_ros.ros import conversions
from pedmtl_ros.ros.diagnostics import (diagnostic_array, engine_stage_summary, ENGINE_STAGES,
                                        health, timing_summary, TIMING_WINDOW)
from pedmtl_ros.ros.intake import (FASTDDS_DEFAULT_SEGMENT, ImageIntake,
                                   incompatible_qos_message, large_image_warning)
from pedmtl_ros.ros.parameters import check_choices, descriptor, PARAMETERS, RUNTIME_PARAMETERS
from pedmtl_ros.ros.visualization import annotate, markers
from pedmtl_ros.sampling import RESET
from pedmtl_ros.stream import Camera, PedestrianStream
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from visualization_msgs.msg import MarkerArray

RCLError = _rclpy.RCLError
InvalidHandle = _rclpy.InvalidHandle
SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE
# the output topics, relative to the node's namespace (diagnostics stay global)
INTENT_TOPIC = 'pedestrians/intent'
ANNOTATED_TOPIC = 'pedestrians/image_annotated'
MARKERS_TOPIC = 'pedestrians/markers'
DIAGNOSTICS_TOPIC = '/diagnostics'


class DetectorNode(LifecycleNode):
    """Subscribe to a camera, publish pedestrians with crossing intention."""

    def __init__(self, **kwargs):
        """
        Declare and check the parameters; nothing is loaded until configure.

        :param kwargs: passed to ``rclpy.lifecycle.LifecycleNode``
        :raises ConfigError: for a choice parameter set to an unknown value
        """
        super().__init__('detector_node', **kwargs)
        for name, (default, description, limits) in PARAMETERS.items():
            self.declare_parameter(name, default, descriptor(name, default, description, limits))
        self.params = {name: self.get_parameter(name).value for name in PARAMETERS}
        check_choices(self.params)
        self.add_post_set_parameters_callback(self.on_parameters_set)
        self.engine = self.stream = self.intake = self._worker = None
        self._running = self._autostarting = False
        self.startup_error = None
        self.camera_info = None
        self._publishers_made = ()
        self._active = threading.Event()
        # held by the worker while it takes and runs a frame; deactivate takes it to know that
        # no frame is under way
        self._frame_lock = threading.Lock()
        self._warned = {}
        self._large_reported = set()  # 'input', 'annotated': each warned about once
        self._qos_reported = False
        self.stats = {'bad': 0, 'ahead_waits': 0, 'inline_rolls': 0,
                      'processing_ms': math.nan, 'latency_ms': math.nan}
        self.reset_times = deque(maxlen=100)  # monotonic times of the window's resets
        # (pipeline latency, its parts) and the engine's stages of the last frames, for
        # percentiles: bounded
        self.timings = deque(maxlen=TIMING_WINDOW)
        self.engine_stages = deque(maxlen=TIMING_WINDOW)
        self._timings_lock = threading.Lock()  # the worker appends, the timer reads

    # --- lifecycle ----------------------------------------------------------------------------
    def on_configure(self, state):
        """
        Start the worker: it loads the checkpoint and warms the engine; then the publishers.

        :param state: the state before
        :returns: ``SUCCESS``, or ``FAILURE`` with :attr:`startup_error` set and logged
        """
        p = self.params
        # Every torch call of the node runs on the worker thread: the checkpoint's load, the
        # engine's preparation, its warm-up, then the frames. OpenMP keeps a pool of threads
        # for each thread that runs parallel work. With a second pool libgomp manages more
        # threads than there are cores, cuts its barriers' spin-wait and sleeps on a futex
        # instead: every frame's trunk was about 60% slower (BENCHMARKS.md).
        self._running = True
        self._warm = threading.Event()
        self._startup = {}
        self._worker = threading.Thread(target=self._work, name='pedmtl-worker', daemon=True)
        self._worker.start()
        self._warm.wait()
        if 'error' in self._startup:
            self._worker.join()
            self._worker = None
            self.startup_error = self._startup['error']
            if not self._autostarting:  # autostart's caller says it, once
                self.get_logger().error(f'configure failed: {self.startup_error}')
            return FAILURE
        loaded = self._startup.pop('loaded')  # not kept: the engine runs an optimized copy
        fps = p['processing_rate'] or loaded['fps']
        if p['processing_rate'] and abs(p['processing_rate'] - loaded['fps']) > 1e-6:
            self.get_logger().warning(
                f'processing_rate {p["processing_rate"]} differs from the checkpoint\'s '
                f'training rate {loaded["fps"]}: the intention window changes meaning')
        self.stream = PedestrianStream(self.engine, fps, p['max_gap_s'])
        self.model_text = (f'{loaded["config"].name} model, window {loaded["config"].seq_len} '
                           f'frames at {fps:g} fps')
        self.intent_pub = self.create_lifecycle_publisher(PointCloud2, INTENT_TOPIC, 10)
        self.image_pub = self.create_lifecycle_publisher(Image, ANNOTATED_TOPIC, 1)
        self.marker_pub = self.create_lifecycle_publisher(MarkerArray, MARKERS_TOPIC, 1)
        self.diag_pub = self.create_lifecycle_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        self._publishers_made = (self.intent_pub, self.image_pub, self.marker_pub,
                                 self.diag_pub)
        self.info_sub = self.create_subscription(
            CameraInfo, p['camera_info_topic'], self.on_camera_info,
            qos_profile_sensor_data) if p['camera_info_topic'] else None
        # Steady time, not the node's clock: diagnostics keep their 1 Hz while a bag's /clock
        # is paused, and the timer keeps the executor from blocking for ever. rclpy's signal
        # thread wakes the executor before it shuts the context down; an executor that wakes
        # in between waits again, and with use_sim_time and a still /clock nothing else would
        # wake it, so SIGINT/SIGTERM could leave the node running.
        self.diag_timer = self.create_timer(1.0, self.publish_diagnostics,
                                            clock=Clock(clock_type=ClockType.STEADY_TIME))
        return SUCCESS

    def on_activate(self, state):
        """
        Subscribe to the camera and open the publishers.

        :param state: the state before
        :returns: ``SUCCESS``
        """
        p = self.params
        self.intake = ImageIntake(self, p['input_topic'], p['transport'], p['reliability'],
                                  self.on_incompatible_qos)
        result = super().on_activate(state)
        self._active.set()
        inputs = ', '.join(f'{topic} ({name})' for name, topic in self.intake.topics().items())
        self.get_logger().info(
            f'{self.model_text}, input {inputs}, {p["reliability"]}; output '
            f'{self.intent_pub.topic_name}, {self.image_pub.topic_name}, '
            f'{self.marker_pub.topic_name}')
        return result

    def on_deactivate(self, state):
        """
        Stop taking images; the next activation starts a new window.

        :param state: the state before
        :returns: ``SUCCESS``
        """
        self._stop_intake()
        self._restart = True  # the worker forgets the stream before its next frame
        return super().on_deactivate(state)

    def on_cleanup(self, state):
        """
        Stop the worker, which frees the model, and remove the publishers.

        :param state: the state before
        :returns: ``SUCCESS``
        """
        self._stop_worker()
        for publisher in self._publishers_made:
            self.destroy_lifecycle_publisher(publisher)
        self._publishers_made = ()
        if self.info_sub is not None:
            self.destroy_subscription(self.info_sub)
        self.destroy_timer(self.diag_timer)
        self.stream = None
        return SUCCESS

    def autostart(self):
        """
        Configure and activate, as a lifecycle manager would (``autostart``, the default).

        :raises PedmtlError: the configure step's error (a bad checkpoint, say)
        :raises ValueError: for engine parameters that do not go together
        """
        self._autostarting = True  # the caller reports a failure, so configure stays quiet
        try:
            configured = self.trigger_configure()
        finally:
            self._autostarting = False
        if configured != SUCCESS:
            raise self.startup_error or PedmtlError('configure failed')
        self.trigger_activate()

    def on_shutdown(self, state):
        """
        Stop whatever runs, from any state.

        :param state: the state before
        :returns: ``SUCCESS``
        """
        self.close()
        return SUCCESS

    def close(self):
        """Stop taking images and stop the worker (the engine closes on it)."""
        self._stop_intake()
        self._stop_worker()

    def _stop_intake(self):
        self._active.clear()
        with self._frame_lock:  # no frame under way
            if self.intake is not None:
                self.intake.close()
                self.intake = None

    def _stop_worker(self):
        if self._worker is not None:
            self._running = False
            self._worker.join(timeout=10.0)
            self._worker = None

    # --- callbacks: never block -------------------------------------------------------------
    def on_incompatible_qos(self, topic, event):
        """
        Report, once, a publisher whose QoS cannot reach an image subscription.

        :param topic: the subscription's topic
        :param event: ``rmw_requested_qos_incompatible_event_status_t``
        """
        if self._qos_reported:
            return
        self._qos_reported = True
        self.get_logger().error(incompatible_qos_message(
            topic, event.last_policy_kind, self.params['reliability']))

    def on_parameters_set(self, parameters):
        """
        Take runtime knobs set on the running node (their ranges are checked before).

        :param parameters: the ``rclpy.Parameter`` list just set
        """
        for parameter in parameters:
            if parameter.name not in RUNTIME_PARAMETERS:
                continue  # read-only: a set was refused before it came here
            self.params[parameter.name] = parameter.value
            if self.engine is not None and parameter.name in (
                    'conf_threshold', 'nms_threshold', 'intent_threshold'):
                setattr(self.engine, parameter.name, parameter.value)  # read every frame
            if self.stream is not None and parameter.name == 'max_gap_s':
                self.stream.sampler.max_gap_s = parameter.value
            self.get_logger().info(f'{parameter.name} set to {parameter.value!r}')

    def on_camera_info(self, msg):
        """
        Keep the latest intrinsics.

        :param msg: ``sensor_msgs/CameraInfo``
        """
        if msg.k[0] > 0 and msg.k[4] > 0 and msg.width > 0 and msg.height > 0:
            self.camera_info = ((msg.k[0], msg.k[4], msg.k[2], msg.k[5]),
                                (msg.height, msg.width))

    def warn(self, kind, message):
        """
        Log a warning at most once per ``warn_throttle_s`` for each kind.

        :param kind: the warning's kind
        :param message: the text
        """
        now = time.monotonic()
        if now - self._warned.get(kind, -math.inf) >= self.params['warn_throttle_s']:
            self._warned[kind] = now
            self.get_logger().warning(message)

    # --- the worker ---------------------------------------------------------------------------
    def _build_engine(self):
        p = self.params
        loaded = load_checkpoint(p['checkpoint'] or default_checkpoint(), 'cpu')
        self.engine = StreamingEngine(loaded['model'], p['device'], p['conf_threshold'],
                                      p['nms_threshold'], p['intent_threshold'],
                                      optimize=p['optimize'],
                                      lookahead=p['optimize'] and p['lookahead'],
                                      precision=p['precision'])
        return loaded

    def _warm_up(self):
        # working memory and kernels now, not at the camera's first frames, and from this
        # thread, the one that runs them
        start = time.monotonic()
        heads = self.engine.warm_up(choose_heads=True, choose_layout=True)
        layout = self.engine.layout_ms
        packed, cells = self.engine.packed_layers, self.engine.packed_intent_layers
        chosen = f'; {packed} detector convolutions prepacked for oneDNN' if packed else ''
        chosen += f', and {cells} of the ConvLSTM (cells and readout)' if cells else ''
        chosen += f'; detector in {self.engine.precision}'
        chosen += '' if layout is None else (
            f'; ConvLSTM {self.engine.intent_layout.replace("_", "-")} (intention '
            f'{layout["nchw"]:.1f} ms a frame nchw, {layout["channels_last"]:.1f} '
            'channels-last)')
        chosen += '' if heads is None else (
            f'; heads {"in parallel" if self.engine.heads_parallel else "in series"} '
            f'({heads["parallel_ms"]:.1f} ms a frame in parallel, {heads["serial_ms"]:.1f} '
            'in series; rechecked as frames come)')
        self.get_logger().info(f'engine warm in {time.monotonic() - start:.2f} s{chosen}')

    def _work(self):
        try:
            self._startup['loaded'] = self._build_engine()
        except Exception as exc:  # configure reports it, on the executor's thread
            self._startup['error'] = exc
            self._warm.set()
            return
        try:
            self._warm_up()
        except Exception as exc:  # the frames will say what is wrong, throttled
            self.get_logger().error(f'engine warm-up failed: {exc.__class__.__name__}: {exc}')
        finally:
            self._warm.set()
        self._restart = False
        try:
            while self._running:
                if not self._active.wait(timeout=0.1):
                    continue
                with self._frame_lock:
                    self._next_frame()
        finally:
            self.engine.close()  # its threads; the model goes with the engine
            self.engine = None

    def _next_frame(self):
        # under the frame lock, while active
        if self.intake is None:
            return
        if self._restart:
            self._restart = False
            self.stream.restart()
        try:
            item = self.intake.next_image(self._due, self.get_clock())
        except (RCLError, InvalidHandle) as exc:
            if not self._running or not self.context.ok():
                return  # shutting down: the context or the subscription is gone
            self.warn('take', f'taking an image failed: {exc}')
            time.sleep(0.1)
            return
        if item is None:
            return
        try:
            self.process_frame(*item)
        except Exception as exc:  # a frame must never take the node down
            self.stats['bad'] += 1
            self.warn('frame', f'frame skipped: {exc.__class__.__name__}: {exc}')

    def _due(self, item):
        stamp = conversions.cdr_stamp(item[0])
        return stamp is None or self.stream.due(stamp)  # unreadable: process_frame says why

    def _camera(self):
        p = self.params
        if self.camera_info is not None:
            intrinsics, size = self.camera_info
        else:
            # the fx..cy parameters are in pixels of PIE's 1920x1080
            intrinsics, size = (p['fx'], p['fy'], p['cx'], p['cy']), PIE_SIZE
        return Camera(intrinsics, size, p['camera_height'], p['camera_pitch'])

    def process_frame(self, data, reader, received, received_perf):
        """
        Process one frame: read, sample, convert, infer, publish.

        :param data: the serialised image message, as the subscription takes it raw
        :param reader: the function that reads it (``image_from_cdr`` or
            ``compressed_from_cdr``)
        :param received: ROS time in seconds at which the worker took it from the subscription
        :param received_perf: ``time.perf_counter()`` then
        """
        taken = time.perf_counter()
        try:
            msg = reader(data)
            if isinstance(msg, conversions.CompressedView):
                # a large JPEG decoded at a fraction of its size that still covers the input
                needed = self.engine.detector.input_size if self.params['reduced_decode'] \
                    else None
                rgb, size = conversions.decode_compressed(msg, self.params['max_image_side'],
                                                          needed)
            else:
                rgb = conversions.image_to_rgb(msg, self.params['max_image_side'])
                size = rgb.shape[:2]
        except MessageError as exc:
            self.stats['bad'] += 1
            self.warn('input', f'bad image skipped: {exc}')
            return
        if isinstance(msg, conversions.ImageView):
            self.report_large_image('input', len(msg.data),
                                    self.intake.topics().get('raw', ''))
        stamp = conversions.stamp_to_seconds(msg.header.stamp)
        frame = self.stream.feed(rgb, size, stamp, self._camera())
        if frame is None:
            return  # skipped by the rate
        if frame.decision == RESET and frame.reason != 'first frame':
            self.reset_times.append(time.monotonic())
            self.warn('reset', f'window reset: {frame.reason}; intention unknown for the '
                               f'next {self.engine.ring.capacity} frames')
        result = frame.result
        start, engine_end = frame.engine_span
        self.intent_pub.publish(conversions.table_to_cdr(frame.table, msg.header))
        published = time.perf_counter()
        self.stats['processing_ms'] = (published - start) * 1e3
        now = self.get_clock().now().nanoseconds * 1e-9
        self.stats['latency_ms'] = (now - stamp) * 1e3
        parts = ((received - stamp) * 1e3, (taken - received_perf) * 1e3,
                 (start - taken) * 1e3, (engine_end - start) * 1e3,
                 (published - engine_end) * 1e3)
        stages = {name: (end - begin) * 1e3 for name, (begin, end) in result.timings.items()
                  if name in ENGINE_STAGES}
        with self._timings_lock:
            self.timings.append((self.stats['latency_ms'],) + parts)
            self.engine_stages.append(stages)
        self.stats['ahead_waits'] += 'ahead_wait' in stages
        self.stats['inline_rolls'] += 'roll_inline' in stages
        if self.image_pub.get_subscription_count():
            if rgb.shape[:2] != tuple(size):  # decoded reduced: drawn at the camera's size
                rgb = cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
            image = conversions.rgb_to_image(annotate(rgb, frame.table), msg.header)
            self.report_large_image('annotated', len(image.data))
            self.image_pub.publish(image)
        if self.marker_pub.get_subscription_count():
            self.marker_pub.publish(markers(frame.table, msg.header))

    def report_large_image(self, kind, nbytes, input_topic=None):
        """
        Warn once per kind about raw images too large for Fast DDS's default segment.

        :param kind: ``'input'`` or ``'annotated'``
        :param nbytes: the image's data size
        :param input_topic: the camera topic, for input images
        """
        if kind in self._large_reported or nbytes <= FASTDDS_DEFAULT_SEGMENT:
            return
        self._large_reported.add(kind)  # the first large frame of its kind
        text = large_image_warning(nbytes, rclpy.get_rmw_implementation_identifier(),
                                   os.environ, input_topic)
        if text:
            self.get_logger().warning(text)

    def publish_diagnostics(self):
        """Publish processing time, latency, drops, resets and buffer fill on ``/diagnostics``."""
        if not self._active.is_set() or self.stream is None:
            return
        s, stream, intake = self.stats, self.stream, self.intake
        if intake is None:
            return
        last = intake.last_input
        stale = last is None or time.monotonic() - last > self.params['stale_after_s']
        level, message = health(stale, list(self.reset_times), time.monotonic())
        counts = intake.counts
        values = {'processing_ms': f'{s["processing_ms"]:.2f}',
                  'pipeline_latency_ms': f'{s["latency_ms"]:.2f}',
                  'transport': intake.chosen or 'auto (none yet)',
                  'received': str(counts.received), 'dropped': str(counts.dropped),
                  'processed': str(stream.processed),
                  'skipped_by_rate': str(counts.skipped + stream.skipped),
                  'bad_input': str(s['bad']), 'window_resets': str(stream.resets),
                  'gaps_bridged': str(stream.bridged),
                  'frames_with_unknown_intent': str(stream.unknown_frames),
                  'frames_waited_for_steps_ahead': str(s['ahead_waits']),
                  'frames_rolled_inline': str(s['inline_rolls']),
                  'buffer_fill': f'{len(self.engine.ring)}/{self.engine.ring.capacity}'
                  if self.engine is not None else 'n/a'}
        with self._timings_lock:
            recent, stages = list(self.timings), list(self.engine_stages)
        values.update({k: f'{v:.2f}' for k, v in timing_summary(recent).items()})
        values.update({k: f'{v:.2f}' for k, v in engine_stage_summary(stages).items()})
        self.diag_pub.publish(diagnostic_array(level, message, values,
                                               self.get_clock().now().to_msg()))


def spin_until_shutdown(node, spin=rclpy.spin, ok=rclpy.ok):
    """
    Spin a node until SIGINT, SIGTERM or another shutdown of its context.

    rclpy's signal thread shuts the context down while the executor runs, so the shutdown can
    surface as ``ExternalShutdownException``, ``KeyboardInterrupt`` or, when it lands between
    the executor's check and its next wait set, as an ``RCLError`` about an invalid context.
    An ``RCLError`` while the context is still up is a real error and propagates.

    :param node: the node
    :param spin: ``rclpy.spin`` (a parameter for tests)
    :param ok: ``rclpy.ok`` (a parameter for tests)
    :raises RCLError: for an rcl failure that is not the shutdown
    """
    try:
        spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RCLError:
        if ok():
            raise


def main(args=None):
    """
    Run the node until SIGINT or SIGTERM; exit 0 then, 2 on a startup error.

    :param args: ROS arguments (default: ``sys.argv``)
    :returns: the exit code
    """
    pin_malloc()
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = DetectorNode()
        if node.params['autostart']:
            node.autostart()
        spin_until_shutdown(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (PedmtlError, ValueError) as exc:
        print(f'detector_node: error: {exc}', file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
