"""
``detector_node``: camera images in, pedestrians with crossing intention out.

The node stays thin: it declares parameters, picks QoS, and leaves the images to a worker
thread. The worker takes them from the subscription itself, keeps the newest frame due by
stamp, converts it, runs the streaming engine (:mod:`pedmtl_ros.engine`) and publishes
``/pedestrians/intent``. The executor serves everything else (camera info, diagnostics,
parameters, QoS events).
"""

from collections import deque
import math
import os
import sys
import threading
import time

import cv2
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
import numpy as np
from pedmtl_ros.checkpoint import default_checkpoint, load_checkpoint
from pedmtl_ros.config import (dds_profile_set, INTENT_CROSSING, INTENT_UNKNOWN,
                               LARGE_IMAGES_PROFILE)
from pedmtl_ros.engine import pin_malloc, StreamingEngine
from pedmtl_ros.errors import MessageError, PedmtlError
from pedmtl_ros.geometry import (ground_points, PIE_CAMERA_HEIGHT_M, PIE_CAMERA_PITCH_DEG,
                                 PIE_INTRINSICS, PIE_SIZE, scale_intrinsics)
from pedmtl_ros.ros import conversions
from pedmtl_ros.sampling import FrameSampler, RESET, SKIP
from pedmtl_ros.schema import INTENT_DTYPE
from pedmtl_ros.tracking import IoUTracker
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, qos_profile_sensor_data,
                       QoSPolicyKind, QoSProfile, ReliabilityPolicy)
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from visualization_msgs.msg import Marker, MarkerArray

RCLError = _rclpy.RCLError
InvalidHandle = _rclpy.InvalidHandle

# frames whose timings /diagnostics summarises
TIMING_WINDOW = 600
# the parts of a frame's pipeline latency, in order (see timing_summary)
LATENCY_PARTS = ('transport', 'handoff', 'decode', 'engine', 'output')
# the engine's stages that /diagnostics summarises (see engine_stage_summary)
ENGINE_STAGES = ('trunk', 'heads', 'ahead', 'ahead_wait', 'roll_inline')
# Fast DDS's default shared-memory segment of a participant, in bytes
FASTDDS_DEFAULT_SEGMENT = 512 * 1024
# images the input history holds while the worker runs a frame: the worker drains them after
# each frame, keeps the newest and counts the others as dropped (at 70 ms a frame, 10 covers
# cameras up to 140 Hz)
INPUT_DEPTH = 10
# how long the worker waits for an image before it checks whether the node is closing
INPUT_WAIT_NS = 100_000_000

# name -> (default, description, range or choices)
PARAMETERS = {
    'checkpoint': ('', 'safetensors checkpoint; empty = the shipped demo weights', None),
    'device': ('cpu', 'torch device: cpu or cuda', ('cpu', 'cuda')),
    'input_topic': ('/camera/image_raw', 'camera image topic (compressed adds /compressed)',
                    None),
    'transport': ('raw', 'raw = sensor_msgs/Image, compressed = sensor_msgs/CompressedImage',
                  ('raw', 'compressed')),
    'camera_info_topic': ('/camera/camera_info', 'sensor_msgs/CameraInfo for intrinsics; '
                                                 'empty = use the fx/fy/cx/cy parameters', None),
    'reliability': ('best_effort', f'input QoS reliability (keep last {INPUT_DEPTH})',
                    ('best_effort', 'reliable')),
    'conf_threshold': (0.25, 'minimum detection score', (0.0, 1.0)),
    'nms_threshold': (0.45, 'NMS IoU threshold (1.0 disables suppression)', (0.0, 1.0)),
    'intent_threshold': (0.5, 'p_cross at or above which intent is crossing', (0.0, 1.0)),
    'camera_height': (PIE_CAMERA_HEIGHT_M, 'camera height above the ground in metres',
                      (0.1, 10.0)),
    'camera_pitch': (PIE_CAMERA_PITCH_DEG, 'camera pitch in degrees, negative = down (PIE)',
                     (-45.0, 45.0)),
    'fx': (PIE_INTRINSICS[0], 'focal length x in pixels at 1920x1080 (without CameraInfo)',
           (1.0, 1e5)),
    'fy': (PIE_INTRINSICS[1], 'focal length y in pixels at 1920x1080', (1.0, 1e5)),
    'cx': (PIE_INTRINSICS[2], 'principal point x in pixels at 1920x1080', (0.0, 1e5)),
    'cy': (PIE_INTRINSICS[3], 'principal point y in pixels at 1920x1080', (0.0, 1e5)),
    'processing_rate': (0.0, 'frames per second sampled by stamp; 0 = the training rate '
                             'of the checkpoint (other rates change what the window means)',
                        (0.0, 240.0)),
    'optimize': (True, 'fold batch norm into the convs, run the detector channels-last (on '
                       'the CPU through oneDNN, its weights prepacked once and the leaky ReLU '
                       "fused; the startup log gives the count) and the ConvLSTM's "
                       "convolutions (its cells' and its readout) prepacked the same way "
                       '(without oneDNN: the ConvLSTM in the layout warm-up timed faster) '
                       "with each cell's tanh run as a sigmoid, and compute the first "
                       'ConvLSTM projection of each frame once, and advance the windows under '
                       'way a step each per frame, in batches, instead of recomputing the '
                       "frame's window (equal to the reference within 1e-4)",
                 None),
    'precision': ('fp32', 'with optimize: the detector arithmetic, fp32 (the reference) or bf16 '
                          '(bfloat16, on the matrix units of CPUs with AMX: about 40% less '
                          'time a frame there; refused at startup where oneDNN has no '
                          'bfloat16; detections within its rounding)',
                  ('fp32', 'bf16')),
    'lookahead': (True, 'with optimize: once a frame is out, run the steps of the windows '
                        'under way in the background, so a frame waits for one step '
                        '(the same arithmetic; the work moves into the idle time between '
                        'frames); a frame that comes while they have long to run runs its trunk '
                        'beside them, and while frames come back to back the windows roll '
                        'inline instead', None),
    'reduced_decode': (True, 'decode a compressed JPEG at 1/2, 1/4 or 1/8 of its size where '
                             'that still covers the network input (faster for large images; '
                             'boxes stay in its own pixels)', None),
    'max_image_side': (8192, 'largest accepted image width or height', (1, 65536)),
    'warn_throttle_s': (5.0, 'seconds between repeated warnings of one kind', (0.0, 3600.0)),
    'stale_after_s': (1.0, 'seconds without input before diagnostics report stale input',
                      (0.01, 3600.0)),
}

# the runtime knobs: `ros2 param set` changes them in a running node, from its next frame. The
# others shape the model, the engine and the subscriptions, are read once at startup, and are
# read-only after it (a set is refused, naming the parameter)
RUNTIME_PARAMETERS = frozenset({
    'conf_threshold', 'nms_threshold', 'intent_threshold', 'camera_height', 'camera_pitch',
    'fx', 'fy', 'cx', 'cy', 'reduced_decode', 'max_image_side', 'warn_throttle_s',
    'stale_after_s'})


def _descriptor(name, default, description, limits):
    descriptor = ParameterDescriptor(name=name, description=description,
                                     read_only=name not in RUNTIME_PARAMETERS)
    if isinstance(limits, tuple) and isinstance(limits[0], str):
        descriptor.additional_constraints = 'one of: ' + ', '.join(limits)
    elif isinstance(default, bool):
        pass
    elif isinstance(default, float) and limits:
        descriptor.floating_point_range = [FloatingPointRange(from_value=float(limits[0]),
                                                              to_value=float(limits[1]))]
    elif isinstance(default, int) and limits:
        descriptor.integer_range = [IntegerRange(from_value=limits[0], to_value=limits[1],
                                                 step=1)]
    descriptor.type = {bool: ParameterType.PARAMETER_BOOL, str: ParameterType.PARAMETER_STRING,
                       float: ParameterType.PARAMETER_DOUBLE,
                       int: ParameterType.PARAMETER_INTEGER}[type(default)]
    return descriptor


class WorkerOnly(CallbackGroup):
    """A callback group that no executor runs: the worker thread takes its messages itself."""

    def can_execute(self, entity):
        """
        Keep the entity out of every executor's wait set.

        :param entity: a subscription of this group
        :returns: ``False``
        """
        return False

    def beginning_execution(self, entity):
        """
        Refuse to run the entity.

        :param entity: a subscription of this group
        :returns: ``False``
        """
        return False

    def ending_execution(self, entity):
        """
        Do nothing: nothing of this group runs.

        :param entity: a subscription of this group
        """


class NewestDue:
    """
    Pick, from the images queued while the worker was busy, the newest one it should process.

    The sampler's ``due`` tells frames the processing rate would skip from those it would take;
    of the due ones, all but the newest are dropped: the node always works on the latest view.
    ``received`` counts the due frames (those received for processing), ``skipped`` the others.
    """

    def __init__(self):
        """Start with every count at zero."""
        self.received = 0
        self.skipped = 0
        self.dropped = 0

    @property
    def taken(self):
        """
        Count every image taken from the subscription.

        :returns: ``received + skipped``
        """
        return self.received + self.skipped

    def pick(self, items, due):
        """
        Drain the queued items and keep the newest due one.

        :param items: an iterable of items in arrival order
        :param due: ``due(item) -> bool``: whether the sampler would use it
        :returns: the newest due item, or ``None``
        """
        newest = None
        for item in items:
            if not due(item):
                self.skipped += 1
                continue
            self.received += 1
            if newest is not None:
                self.dropped += 1
            newest = item
        return newest


class DetectorNode(Node):
    """Subscribe to a camera, publish pedestrians with crossing intention."""

    def __init__(self):
        """
        Declare parameters; load the checkpoint and build the engine on the worker; QoS, topics.

        :raises PedmtlError: when the checkpoint is missing or incompatible
        :raises ValueError: for engine parameters that do not go together (``bf16`` without
            ``optimize``)
        """
        super().__init__('detector_node')
        for name, (default, description, limits) in PARAMETERS.items():
            self.declare_parameter(name, default, _descriptor(name, default, description, limits))
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        self.params = p
        # Every torch call of the node runs on the worker thread: the checkpoint's load, the
        # engine's preparation, its warm-up (see _work), then the frames. OpenMP keeps a pool
        # of threads for each thread that runs parallel work. With a second pool (from the
        # checkpoint loaded here, on the executor's thread) libgomp manages more threads than
        # there are cores, cuts its barriers' spin-wait from about 3 ms to 100 polls and
        # sleeps on a futex instead (do_spin, libgomp/config/linux/wait.h): every frame's
        # trunk was about 60% slower (BENCHMARKS.md). The image subscription comes after the
        # warm-up: no image is taken, or dropped, while it runs.
        self._running = True
        self._warm, self._subscribed = threading.Event(), threading.Event()
        self._startup = {}  # the worker's loaded checkpoint (until taken), or its error
        self._worker = threading.Thread(target=self._work, name='pedmtl-worker', daemon=True)
        self._worker.start()
        self._warm.wait()
        if 'error' in self._startup:
            raise self._startup['error']
        # taken, not kept: with optimize the engine runs a copy, and the loaded model would
        # stay resident beside it
        loaded = self._startup.pop('loaded')
        self.fps = p['processing_rate'] or loaded['fps']
        if p['processing_rate'] and abs(p['processing_rate'] - loaded['fps']) > 1e-6:
            self.get_logger().warning(
                f'processing_rate {p["processing_rate"]} differs from the checkpoint\'s '
                f'training rate {loaded["fps"]}: the intention window changes meaning')
        self.add_post_set_parameters_callback(self.on_parameters_set)
        self.sampler = FrameSampler(self.fps)
        self.tracker = IoUTracker()
        self.camera_info = None
        self.input = NewestDue()
        self.stats = {'processed': 0, 'bad': 0, 'resets': 0, 'ahead_waits': 0,
                      'inline_rolls': 0, 'processing_ms': math.nan, 'latency_ms': math.nan,
                      'last_input': None}
        # (pipeline latency, its parts) and the engine's stages of the last frames, for
        # percentiles: bounded
        self.timings = deque(maxlen=TIMING_WINDOW)
        self.engine_stages = deque(maxlen=TIMING_WINDOW)
        self._timings_lock = threading.Lock()  # the worker appends, the timer reads
        self._warned = {}
        self._large_reported = set()  # 'input', 'annotated': each warned about once
        input_qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=INPUT_DEPTH,
            reliability=(ReliabilityPolicy.RELIABLE if p['reliability'] == 'reliable'
                         else ReliabilityPolicy.BEST_EFFORT),
            durability=DurabilityPolicy.VOLATILE)
        self._qos_reported = False
        events = SubscriptionEventCallbacks(incompatible_qos=self.on_incompatible_qos)
        kind, topic = ((CompressedImage, p['input_topic'] + '/compressed')
                       if p['transport'] == 'compressed' else (Image, p['input_topic']))
        # The worker waits on the image subscription and takes its messages itself: no
        # executor round trip and no hand-off between threads. Its QoS events share the
        # subscription's middleware listener, so they go in the worker's wait set too: an
        # entity waited on by two wait sets at once misses its wake-ups under Fast DDS.
        # It takes them serialised and reads the pixels in place (conversions.image_from_cdr).
        self.image_sub = self.create_subscription(kind, topic, _taken_by_worker, input_qos,
                                                  event_callbacks=events, raw=True,
                                                  callback_group=WorkerOnly())
        self.from_cdr = (conversions.compressed_from_cdr if kind is CompressedImage
                         else conversions.image_from_cdr)
        self.input_topic = topic
        if p['camera_info_topic']:
            self.create_subscription(CameraInfo, p['camera_info_topic'], self.on_camera_info,
                                     qos_profile_sensor_data)
        self.intent_pub = self.create_publisher(PointCloud2, '/pedestrians/intent', 10)
        self.image_pub = self.create_publisher(Image, '/pedestrians/image_annotated', 1)
        self.marker_pub = self.create_publisher(MarkerArray, '/pedestrians/markers', 1)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # Steady time, not the node's clock: diagnostics keep their 1 Hz while a bag's /clock
        # is paused, and the timer keeps the executor from blocking for ever. rclpy's signal
        # thread wakes the executor before it shuts the context down; an executor that wakes
        # in between waits again, and with use_sim_time and a still /clock nothing else would
        # wake it, so SIGINT/SIGTERM could leave the node running.
        self.create_timer(1.0, self.publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._subscribed.set()
        self.get_logger().info(
            f'{loaded["config"].name} model, window {loaded["config"].seq_len} frames at '
            f'{self.fps:g} fps, input {p["input_topic"]} ({p["transport"]}, '
            f'{p["reliability"]}), output /pedestrians/intent')

    # --- callbacks: never block -------------------------------------------------------------
    def on_incompatible_qos(self, event):
        """
        Report, once, a publisher whose QoS cannot reach the image subscription.

        :param event: ``rmw_requested_qos_incompatible_event_status_t``
        """
        if self._qos_reported:
            return
        self._qos_reported = True
        self.get_logger().error(incompatible_qos_message(
            self.input_topic, event.last_policy_kind, self.params['reliability']))

    def on_parameters_set(self, parameters):
        """
        Take runtime knobs set on the running node (their ranges are checked before).

        :param parameters: the ``rclpy.Parameter`` list just set
        """
        for parameter in parameters:
            if parameter.name not in RUNTIME_PARAMETERS:
                continue  # read-only: a set was refused before it came here
            self.params[parameter.name] = parameter.value
            if parameter.name in ('conf_threshold', 'nms_threshold', 'intent_threshold'):
                setattr(self.engine, parameter.name, parameter.value)  # read every frame
            self.get_logger().info(f'{parameter.name} set to {parameter.value!r}')

    def on_camera_info(self, msg):
        """
        Keep the latest intrinsics.

        :param msg: ``sensor_msgs/CameraInfo``
        """
        if msg.k[0] > 0 and msg.k[4] > 0 and msg.width > 0 and msg.height > 0:
            self.camera_info = ((msg.k[0], msg.k[4], msg.k[2], msg.k[5]),
                                (msg.height, msg.width))

    # --- the worker ---------------------------------------------------------------------------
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

    def _build_engine(self):
        p = self.params
        loaded = load_checkpoint(p['checkpoint'] or default_checkpoint(), 'cpu')
        self.engine = StreamingEngine(loaded['model'], p['device'], p['conf_threshold'],
                                      p['nms_threshold'], p['intent_threshold'],
                                      optimize=p['optimize'],
                                      lookahead=p['optimize'] and p['lookahead'],
                                      precision=p['precision'])
        return loaded

    def _work(self):
        try:
            self._startup['loaded'] = self._build_engine()
        except Exception as exc:  # the node's constructor raises it, on its own thread
            self._startup['error'] = exc
            self._warm.set()
            return
        try:
            # working memory and kernels now, not at the camera's first frames, and from this
            # thread, the one that runs them (see __init__)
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
        except Exception as exc:  # the frames will say what is wrong, throttled
            self.get_logger().error(f'engine warm-up failed: {exc.__class__.__name__}: {exc}')
        finally:
            self._warm.set()
        self._subscribed.wait()
        if not self._running:
            return
        wait_set = _rclpy.WaitSet(1, 0, 0, 0, 0, len(self.image_sub.event_handlers),
                                  self.context.handle)
        while self._running:
            try:
                item = self.next_image(wait_set)
            except (RCLError, InvalidHandle) as exc:
                if not self._running or not self.context.ok():
                    return  # shutting down: the context or the subscription is gone
                self.warn('take', f'taking an image failed: {exc}')
                time.sleep(0.1)
                continue
            if item is None:
                continue
            try:
                self.process_frame(*item)
            except Exception as exc:  # a frame must never take the node down
                self.stats['bad'] += 1
                self.warn('frame', f'frame skipped: {exc.__class__.__name__}: {exc}')

    def next_image(self, wait_set):
        """
        Wait for images, take every queued one and keep the newest due by stamp.

        :param wait_set: the worker's ``_rclpy.WaitSet`` (the image subscription and its QoS
            events, whose callbacks it runs)
        :returns: ``(data, received, received_perf)``: the serialised message, the ROS time
            in seconds at which it was taken, and ``time.perf_counter()`` then; ``None`` when
            none came within :data:`INPUT_WAIT_NS` or the rate skips them all
        """
        # rclpy's own rclpy.wait_for_message waits and takes this way (_rclpy.WaitSet and the
        # subscription handle's take_message); the events are rclpy's EventHandler waitables
        sub = self.image_sub
        clock = self.get_clock()

        def take():
            taken = sub.handle.take_message(sub.msg_type, sub.raw)
            if taken is None:
                return None
            return taken[0], clock.now().nanoseconds * 1e-9, time.perf_counter()

        before = self.input.taken
        with sub.handle:
            wait_set.clear_entities()
            wait_set.add_subscription(sub.handle)
            for handler in sub.event_handlers:
                handler.add_to_wait_set(wait_set)
            wait_set.wait(INPUT_WAIT_NS)
            for handler in sub.event_handlers:
                event = handler.take_data() if handler.is_ready(wait_set) else None
                if event is not None:
                    handler.callback(event)
            item = self.input.pick(iter(take, None), self._due)
        if self.input.taken != before:
            self.stats['last_input'] = time.monotonic()
        return item

    def _due(self, item):
        stamp = conversions.cdr_stamp(item[0])
        return stamp is None or self.sampler.due(stamp)  # unreadable: process_frame says why

    def process_frame(self, data, received, received_perf):
        """
        Process one frame: read, sample, convert, infer, publish.

        :param data: the serialised image message, as the subscription takes it raw
        :param received: ROS time in seconds at which the worker took it from the subscription
        :param received_perf: ``time.perf_counter()`` then
        """
        taken = time.perf_counter()
        try:
            msg = self.from_cdr(data)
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
            self.report_large_image('input', len(msg.data), self.input_topic)
        stamp = conversions.stamp_to_seconds(msg.header.stamp)
        decision, reason = self.sampler.decide(stamp, size)
        if decision == SKIP:
            self.input.skipped += 1
            return
        if decision == RESET:
            self.engine.reset()
            self.stats['resets'] += 1
            if reason != 'first frame':
                self.tracker.reset()
                self.get_logger().info(f'window reset: {reason}; intention unknown for the '
                                       f'next {self.engine.ring.capacity} frames')
        start = time.perf_counter()
        result = self.engine.process(rgb, size)
        engine_end = time.perf_counter()
        table = self.build_table(result, size)
        self.intent_pub.publish(conversions.table_to_cdr(table, msg.header))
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
        self.stats['processed'] += 1
        self.stats['ahead_waits'] += 'ahead_wait' in stages
        self.stats['inline_rolls'] += 'roll_inline' in stages
        if self.image_pub.get_subscription_count():
            if rgb.shape[:2] != tuple(size):  # decoded reduced: drawn at the camera's size
                rgb = cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
            image = conversions.rgb_to_image(annotate(rgb, table), msg.header)
            self.report_large_image('annotated', len(image.data))
            self.image_pub.publish(image)
        if self.marker_pub.get_subscription_count():
            self.marker_pub.publish(markers(table, msg.header))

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

    def build_table(self, result, size):
        """
        Fill the ``/pedestrians/intent`` table of one frame.

        :param result: the engine's :class:`~pedmtl_ros.engine.FrameResult`
        :param size: ``(height, width)`` of the source image
        :returns: a structured array of :data:`~pedmtl_ros.schema.INTENT_DTYPE`
        """
        peds = result.pedestrians
        # the table filled in one go: right after the network, each numpy call on arrays this
        # small costs more than its arithmetic
        track_ids = self.tracker.update([p.box for p in peds]).tolist()
        if not peds:
            return np.zeros(0, dtype=INTENT_DTYPE)
        if self.camera_info is not None:
            intrinsics = scale_intrinsics(*self.camera_info, size)
        else:
            p = self.params
            intrinsics = scale_intrinsics((p['fx'], p['fy'], p['cx'], p['cy']), PIE_SIZE, size)
        xyz = ground_points([(p.box[0] + p.box[2]) / 2 for p in peds], [p.box[3] for p in peds],
                            intrinsics, self.params['camera_height'],
                            self.params['camera_pitch']).tolist()
        table = np.zeros(len(peds), dtype=INTENT_DTYPE)  # zeroed: the padding bytes too
        table[:] = [(*position, *p.box, p.score, p.p_cross, p.intent, track_id)
                    for p, position, track_id in zip(peds, xyz, track_ids)]
        return table

    def publish_diagnostics(self):
        """Publish processing time, latency, drops and buffer fill on ``/diagnostics``."""
        s = self.stats
        last = s['last_input']
        stale = last is None or time.monotonic() - last > self.params['stale_after_s']
        status = DiagnosticStatus(name='pedmtl_ros: detector_node', hardware_id='camera')
        status.level = DiagnosticStatus.WARN if stale else DiagnosticStatus.OK
        status.message = 'stale input' if stale else 'ok'
        values = {'processing_ms': f'{s["processing_ms"]:.2f}',
                  'pipeline_latency_ms': f'{s["latency_ms"]:.2f}',
                  'received': str(self.input.received), 'dropped': str(self.input.dropped),
                  'processed': str(s['processed']), 'skipped_by_rate': str(self.input.skipped),
                  'bad_input': str(s['bad']), 'window_resets': str(s['resets']),
                  'frames_waited_for_steps_ahead': str(s['ahead_waits']),
                  'frames_rolled_inline': str(s['inline_rolls']),
                  'buffer_fill': f'{len(self.engine.ring)}/{self.engine.ring.capacity}'}
        with self._timings_lock:
            recent, stages = list(self.timings), list(self.engine_stages)
        values.update({k: f'{v:.2f}' for k, v in timing_summary(recent).items()})
        values.update({k: f'{v:.2f}' for k, v in engine_stage_summary(stages).items()})
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(array)

    def close(self):
        """Stop the worker and the engine."""
        self._running = False
        self._subscribed.set()  # a worker still waiting for the subscription ends
        self._worker.join(timeout=5.0)
        self.engine.close()


def _taken_by_worker(msg):
    raise AssertionError("the image subscription is the worker's: no executor runs it")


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


def large_image_warning(nbytes, rmw, environ, input_topic=None):
    """
    Explain what raw images larger than Fast DDS's default shared-memory segment cost.

    Fast DDS keeps a sample in its publisher's shared-memory segment, 512 KiB by default.

    - Annotated output (``input_topic`` ``None``): while a viewer holds a larger frame's
      fragments the node's segment fills, and its other samples, the intent clouds among
      them, are dropped and resent late by the reliable protocol (measured: stalls of
      0.5-1 s for a planner in another process).
    - Camera input (``input_topic`` given): a driver publishing larger frames under the
      defaults loses many before any subscriber sees them (measured with ``pedmtl soak`` on
      a raw bag at 30 Hz: 262 and 275 of 600 frames of 675 KiB reached the node, 600 of 600
      with the shipped profile; RELIABILITY.md). The node's own profile cannot help: the
      segment is the driver's.

    :param nbytes: the image's data size
    :param rmw: the RMW implementation's identifier
    :param environ: the process environment (a profile file there means DDS is configured)
    :param input_topic: the camera topic, for a warning about input images
    :returns: one line, or ``None`` when it does not apply
    """
    if rmw != 'rmw_fastrtps_cpp' or nbytes <= FASTDDS_DEFAULT_SEGMENT or dds_profile_set(environ):
        return None
    profile = f'<prefix>/share/pedmtl_ros/config/{LARGE_IMAGES_PROFILE}'
    if input_topic is not None:
        return (f'{input_topic} frames are {nbytes / 1024:.0f} KiB, more than Fast DDS default '
                f'of {FASTDDS_DEFAULT_SEGMENT // 1024} KiB for the shared-memory segment: a '
                'camera driver running under Fast DDS defaults loses many of them before any '
                f'subscriber sees them; export FASTRTPS_DEFAULT_PROFILES_FILE={profile} for the '
                'driver and the node, or use the compressed transport (reported once)')
    return (f'/pedestrians/image_annotated frames are {nbytes / 1024:.0f} KiB, more than Fast '
            f'DDS default of {FASTDDS_DEFAULT_SEGMENT // 1024} KiB for the shared-memory segment: '
            'while a viewer subscribes, /pedestrians/intent can stall for up to a second; '
            f'export FASTRTPS_DEFAULT_PROFILES_FILE={profile} before starting the node '
            '(reported once)')


def incompatible_qos_message(topic, policy, reliability):
    """
    Explain a QoS mismatch on the image topic, with what to change.

    :param topic: the image topic
    :param policy: the ``QoSPolicyKind`` that failed (or its integer value)
    :param reliability: the node's ``reliability`` parameter
    :returns: one line
    """
    try:
        name = QoSPolicyKind(policy).name
    except ValueError:
        name = str(policy)
    if name == 'RELIABILITY' and reliability == 'reliable':
        hint = ('the publisher offers best_effort and this node asks reliable: '
                'set -p reliability:=best_effort')
    else:
        hint = (f'the {name.lower()} policy of the publisher cannot serve this subscription '
                f'(volatile, keep last {INPUT_DEPTH}, {reliability}); check it with '
                f'`ros2 topic info -v {topic}`')
    return (f'incompatible QoS on {topic}: no images will arrive from that publisher; {hint} '
            '(reported once)')


def annotate(rgb, table):
    """
    Draw boxes coloured by intention with ``cross 0.87`` labels.

    :param rgb: ``[H, W, 3]`` uint8 RGB
    :param table: the frame's intent table
    :returns: a new ``[H, W, 3]`` uint8 RGB image
    """
    out = np.ascontiguousarray(rgb.copy())
    colours = {INTENT_CROSSING: (230, 40, 40), 0: (40, 200, 40), INTENT_UNKNOWN: (200, 200, 40)}
    for row in table:
        colour = colours.get(int(row['intent']), (200, 200, 200))
        p1 = (int(row['u_min']), int(row['v_min']))
        cv2.rectangle(out, p1, (int(row['u_max']), int(row['v_max'])), colour, 2)
        label = ('? ' if math.isnan(row['p_cross']) else
                 f'{"cross" if row["intent"] == INTENT_CROSSING else "stay"} '
                 f'{row["p_cross"]:.2f}') + f' #{int(row["track_id"])}'
        cv2.putText(out, label, (p1[0], max(p1[1] - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    colour, 1, cv2.LINE_AA)
    return out


def markers(table, header):
    """
    Build RViz markers: a cylinder per pedestrian with a known position, and its label.

    :param table: the frame's intent table
    :param header: the source image's header
    :returns: a ``visualization_msgs/MarkerArray`` (starting with a DELETEALL)
    """
    array = MarkerArray(markers=[Marker(header=header, action=Marker.DELETEALL)])
    for index, row in enumerate(table):
        if not np.isfinite([row['x'], row['y'], row['z']]).all():
            continue
        crossing = int(row['intent']) == INTENT_CROSSING
        body = Marker(header=header, ns='pedestrians', id=2 * index, type=Marker.CYLINDER,
                      action=Marker.ADD)
        body.pose.position = Point(x=float(row['x']), y=float(row['y']) - 0.85,
                                   z=float(row['z']))
        body.pose.orientation.x = 0.7071068
        body.pose.orientation.w = 0.7071068  # the cylinder's axis along optical -y (up)
        body.scale.x = body.scale.y = 0.5
        body.scale.z = 1.7
        body.color.r, body.color.g, body.color.b, body.color.a = \
            ((0.9, 0.15, 0.15, 0.8) if crossing else (0.15, 0.8, 0.15, 0.8))
        text = Marker(header=header, ns='pedestrian_labels', id=2 * index + 1,
                      type=Marker.TEXT_VIEW_FACING, action=Marker.ADD)
        text.pose.position = Point(x=float(row['x']), y=float(row['y']) - 2.0,
                                   z=float(row['z']))
        text.scale.z = 0.4
        text.color.r = text.color.g = text.color.b = text.color.a = 1.0
        text.text = (f'#{int(row["track_id"])} ' +
                     ('?' if math.isnan(row['p_cross']) else f'cross {row["p_cross"]:.2f}'))
        array.markers += [body, text]
    return array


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
