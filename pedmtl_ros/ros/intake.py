"""
The camera's images into the node: the subscriptions the worker thread takes from itself.

The worker waits on the image subscriptions and takes their messages serialised, with no
executor round trip and no hand-off between threads (:class:`ImageIntake`). Of the images
queued while it ran a frame it keeps the newest one due (:class:`NewestDue`). With the
``auto`` transport it subscribes to the raw and the compressed topic and keeps the first that
delivers, so the demo bag (compressed) and a raw camera both work with the defaults.
"""

from contextlib import ExitStack
from functools import partial
import time

from pedmtl_ros.config import dds_profile_set, LARGE_IMAGES_PROFILE
from pedmtl_ros.ros import conversions
from pedmtl_ros.ros.parameters import INPUT_DEPTH
from rclpy.callback_groups import CallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSPolicyKind, QoSProfile, \
    ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, Image

# Fast DDS's default shared-memory segment of a participant, in bytes
FASTDDS_DEFAULT_SEGMENT = 512 * 1024
# how long the worker waits for an image before it checks whether the node is closing
INPUT_WAIT_NS = 100_000_000
# each transport's message type, topic suffix and reader
TRANSPORT_TYPES = {'raw': (Image, '', conversions.image_from_cdr),
                   'compressed': (CompressedImage, '/compressed',
                                  conversions.compressed_from_cdr)}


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


def _taken_by_worker(msg):
    raise AssertionError("the image subscriptions are the worker's: no executor runs them")


class ImageIntake:
    """
    The image subscriptions of one activation, which only the worker thread waits on.

    Their QoS events share the subscription's middleware listener, so they go in the worker's
    wait set too: an entity waited on by two wait sets at once misses its wake-ups under Fast
    DDS. With ``auto``, once one transport delivers, the other subscription leaves the wait set
    and is destroyed on the executor's thread (through a guard condition), so that an
    ``image_transport`` camera stops compressing, or decoding, for this node.
    """

    def __init__(self, node, topic, transport, reliability, on_incompatible_qos):
        """
        Subscribe.

        :param node: the node
        :param topic: the raw image topic (the compressed one adds ``/compressed``)
        :param transport: ``auto``, ``raw`` or ``compressed``
        :param reliability: ``best_effort`` or ``reliable``
        :param on_incompatible_qos: ``callback(topic, event)`` for a QoS mismatch
        """
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=INPUT_DEPTH,
                         reliability=(ReliabilityPolicy.RELIABLE if reliability == 'reliable'
                                      else ReliabilityPolicy.BEST_EFFORT),
                         durability=DurabilityPolicy.VOLATILE)
        self.node = node
        self.subscriptions = {}
        for name in (('raw', 'compressed') if transport == 'auto' else (transport,)):
            kind, suffix, _ = TRANSPORT_TYPES[name]
            sub_topic = topic + suffix
            events = SubscriptionEventCallbacks(
                incompatible_qos=partial(self._incompatible, on_incompatible_qos, name))
            self.subscriptions[name] = node.create_subscription(
                kind, sub_topic, _taken_by_worker, qos, event_callbacks=events, raw=True,
                callback_group=WorkerOnly())
        self.chosen = None if transport == 'auto' else transport
        self.counts = NewestDue()
        self.last_input = None  # time.monotonic() of the last image taken
        events = sum(len(s.event_handlers) for s in self.subscriptions.values())
        self.wait_set = _rclpy.WaitSet(len(self.subscriptions), 0, 0, 0, 0, events,
                                       node.context.handle)
        self._unused = None  # the transport not chosen, until the executor destroys it
        self._drop_guard = node.create_guard_condition(self._destroy_unused)

    def _incompatible(self, callback, name, event):
        callback(self.subscriptions[name].topic_name, event)

    def topics(self):
        """
        Name the subscribed topics, as resolved (namespace and remaps applied).

        :returns: ``{transport: topic}`` of the subscriptions still waited on
        """
        return {name: sub.topic_name for name, sub in self.subscriptions.items()
                if self.chosen in (None, name)}

    def next_image(self, due, clock):
        """
        Wait for images, take every queued one and keep the newest due by stamp.

        :param due: ``due(serialised image) -> bool``
        :param clock: the node's clock, for the time each image was taken
        :returns: ``(data, reader, received, received_perf)``: the serialised message, the
            function that reads it (:func:`~pedmtl_ros.ros.conversions.image_from_cdr` or
            ``compressed_from_cdr``), the ROS time in seconds at which it was taken, and
            ``time.perf_counter()`` then; ``None`` when none came within
            :data:`INPUT_WAIT_NS` or the rate skips them all
        """
        # rclpy's own wait_for_message waits and takes this way (_rclpy.WaitSet and the
        # subscription handle's take_message); the events are rclpy's EventHandler waitables
        live = [(name, sub) for name, sub in self.subscriptions.items()
                if self.chosen in (None, name)]
        before = self.counts.taken
        item, first = None, None
        ws = self.wait_set
        with ExitStack() as handles:
            for _, sub in live:
                handles.enter_context(sub.handle)
            ws.clear_entities()
            for _, sub in live:
                ws.add_subscription(sub.handle)
                for handler in sub.event_handlers:
                    handler.add_to_wait_set(ws)
            ws.wait(INPUT_WAIT_NS)
            for _, sub in live:
                for handler in sub.event_handlers:
                    event = handler.take_data() if handler.is_ready(ws) else None
                    if event is not None:
                        handler.callback(event)
            if self.chosen is None:  # auto: raw first where both came at once
                for name, sub in live:
                    first = self._take(sub, clock)
                    if first is not None:
                        self._choose(name)
                        break
            if self.chosen is not None:
                sub = self.subscriptions[self.chosen]
                queued = [first] if first is not None else []
                queued += iter(lambda: self._take(sub, clock), None)
                newest = self.counts.pick(queued, due)
                if newest is not None:
                    item = (newest[0], TRANSPORT_TYPES[self.chosen][2]) + newest[1:]
        if self.counts.taken != before:
            self.last_input = time.monotonic()
        return item

    @staticmethod
    def _take(sub, clock):
        taken = sub.handle.take_message(sub.msg_type, sub.raw)
        if taken is None:
            return None
        return taken[0], clock.now().nanoseconds * 1e-9, time.perf_counter()

    def _choose(self, name):
        self.chosen = name
        others = [other for other in self.subscriptions if other != name]
        if others:
            self._unused = others[0]
            self._drop_guard.trigger()
        self.node.get_logger().info(
            f'transport auto: taking {name} images from '
            f'{self.subscriptions[name].topic_name}')

    def _destroy_unused(self):
        # on the executor's thread: the worker no longer waits on it
        name, self._unused = self._unused, None
        if name is not None:
            self.node.destroy_subscription(self.subscriptions[name])

    def close(self):
        """Destroy the subscriptions (call it while the worker does not wait on them)."""
        for sub in self.subscriptions.values():
            self.node.destroy_subscription(sub)  # False for one destroyed already
        self.node.destroy_guard_condition(self._drop_guard)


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


def large_image_warning(nbytes, rmw, environ, input_topic=None):
    """
    Explain what raw images larger than Fast DDS's default shared-memory segment cost.

    Fast DDS keeps a sample in its publisher's shared-memory segment, 512 KiB by default.

    - Annotated output (``input_topic`` ``None``): while a viewer holds a larger frame's
      fragments the node's segment fills, and its other samples, the intent clouds among
      them, are dropped and resent late by the reliable protocol (stalls of 0.5-1 s for a
      planner in another process).
    - Camera input (``input_topic`` given): a driver publishing larger frames under the
      defaults loses many before any subscriber sees them (RELIABILITY.md). The node's own
      profile cannot help: the segment is the driver's.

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
    return (f'the annotated frames are {nbytes / 1024:.0f} KiB, more than Fast DDS default of '
            f'{FASTDDS_DEFAULT_SEGMENT // 1024} KiB for the shared-memory segment: while a '
            'viewer subscribes, the intent tables can stall for up to a second; '
            f'export FASTRTPS_DEFAULT_PROFILES_FILE={profile} before starting the node '
            '(reported once)')
