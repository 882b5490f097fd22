"""
``pedmtl play``: publish a rosbag2 bag through rclpy with its recorded timing.

It is the replay tool for pip installs, where the rosbag2 CLI is not available; on a Jazzy
machine ``ros2 bag play`` plays the same bags. Messages go out as the serialised CDR stored in
the bag, so no conversion happens on the way. ``--clock`` publishes ``/clock`` as
``ros2 bag play --clock`` does, from the bag's log times, and rests at the end time for a few
clock periods after the last message.
"""

import importlib
import math
import time

from pedmtl_ros.errors import InputError
import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

RCLError = _rclpy.RCLError


def message_class(msgtype):
    """
    Import the rclpy class of a bag's type string.

    :param msgtype: e.g. ``sensor_msgs/msg/Image``
    :returns: the message class
    :raises InputError: when the type is not installed
    """
    try:
        package, kind, name = msgtype.split('/')
        return getattr(importlib.import_module(f'{package}.{kind}'), name)
    except (ValueError, ImportError, AttributeError):
        raise InputError(msgtype, 'message type not available in this ROS install') from None


def history_depth(count, duration_ns, rate, message_bytes, seconds=4.0, budget_bytes=2**28):
    """
    Size a topic's publisher history to hold ``seconds`` of playback, within a memory budget.

    A reliable reader that missed a message (it had not yet matched the writer, or a transport
    dropped it) asks for it again after the writer's next heartbeat, every 3 s in Fast DDS;
    the writer can resend only what its KEEP_LAST history still holds.

    :param count: the topic's messages in the bag
    :param duration_ns: the bag's duration in nanoseconds
    :param rate: the playback speed factor
    :param message_bytes: the size of one of the topic's messages
    :param seconds: how much wall time of playback to keep
    :param budget_bytes: at most this much history (256 MiB)
    :returns: the depth: at least 10 (the usual default), else at most ``count``, the
        seconds' worth and the budget's worth
    :raises ValueError: for a negative count, duration or size, or a non-positive rate
    """
    if count < 0 or duration_ns < 0 or message_bytes < 0 or not rate > 0:
        raise ValueError(f'need count, duration and size >= 0 and rate > 0, got {count}, '
                         f'{duration_ns}, {message_bytes} and {rate}')
    per_second = count / (duration_ns / 1e9) if duration_ns > 0 else count
    wanted = min(count, math.ceil(per_second * rate * seconds))
    return max(10, min(wanted, budget_bytes // max(message_bytes, 1)))


def _stamp(nanos):
    from builtin_interfaces.msg import Time
    return Time(sec=nanos // 10**9, nanosec=nanos % 10**9)


def play(path, rate=1.0, loop=False, clock=False, topics=None, wait_s=2.0, clock_hz=40.0,
         log=print, delay_s=0.0):
    """
    Play a bag until its end (or forever with ``loop``).

    :param path: the bag directory
    :param rate: playback speed factor
    :param loop: start again at the end
    :param clock: publish ``/clock`` from the bag's times
    :param topics: the topics to play (``None``: all)
    :param wait_s: at most this many seconds to wait for a subscriber on every topic
    :param clock_hz: the ``/clock`` rate while waiting between messages
    :param log: where progress lines go
    :param delay_s: seconds to sleep before every pass, as ``ros2 bag play --delay``
    :returns: the number of messages published
    :raises InputError: when the bag is unreadable or names an unknown topic
    :raises ValueError: for a non-positive rate or a negative wait or delay
    """
    from rosbags.rosbag2 import Reader
    if not rate > 0:
        raise ValueError(f'rate must be positive, got {rate}')
    if not (wait_s >= 0 and delay_s >= 0):
        raise ValueError(f'wait and delay must be >= 0 s, got {wait_s} and {delay_s}')
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:
        raise InputError(str(path), f'unreadable bag ({str(exc).splitlines()[0][:160]})') \
            from None
    try:
        available = {c.topic: c for c in reader.connections}
        unknown = sorted(set(topics or ()) - set(available))
        if unknown:
            raise InputError(str(path), f'no topics {unknown} in the bag (it has '
                                        f'{sorted(available)})')
        chosen = [c for c in reader.connections if topics is None or c.topic in topics]
        rclpy.init()
        node = rclpy.create_node('pedmtl_player')
        publishers = {}
        for c in chosen:
            first = next(reader.messages(connections=[c]), (None, None, b''))[2]
            depth = history_depth(c.msgcount, reader.duration, rate, len(first))
            publishers[c.id] = node.create_publisher(
                message_class(c.msgtype), c.topic,
                QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE))
        clock_pub = node.create_publisher(Clock, '/clock', 10) if clock else None
        # give subscribers up to wait_s to match every topic, as `ros2 bag play` users wait
        # with --delay; a topic nobody subscribes to does not hold playback past wait_s
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and not all(p.get_subscription_count()
                                                      for p in publishers.values()):
            time.sleep(0.05)
        sent = 0
        try:
            while True:
                time.sleep(delay_s)
                start_wall = time.monotonic()
                first = None
                for connection, timestamp, raw in reader.messages(connections=chosen):
                    if not rclpy.ok():
                        return sent
                    first = timestamp if first is None else first
                    due = start_wall + (timestamp - first) / 1e9 / rate
                    while True:
                        left = due - time.monotonic()
                        if left <= 0:
                            break
                        if clock_pub is not None:
                            elapsed = (time.monotonic() - start_wall) * rate
                            clock_pub.publish(Clock(clock=_stamp(first + int(elapsed * 1e9))))
                        time.sleep(min(left, 1.0 / clock_hz))
                    if clock_pub is not None:
                        clock_pub.publish(Clock(clock=_stamp(timestamp)))
                    publishers[connection.id].publish(bytes(raw))
                    sent += 1
                log(f'played {sent} messages from {path}')
                if clock_pub is not None and first is not None:
                    for _ in range(8):  # rest at the end time, so late joiners see it too
                        clock_pub.publish(Clock(clock=_stamp(timestamp)))
                        time.sleep(1.0 / clock_hz)
                if not loop or not rclpy.ok():
                    break
        except RCLError:  # a publish raced the shutdown by SIGINT/SIGTERM
            if rclpy.ok():
                raise
        finally:
            # a reliable reader that missed a message gets it again after the writer's next
            # heartbeat (Fast DDS: every 3 s), so wait longer than that for the last ones
            try:
                for publisher in list(publishers.values()) + [clock_pub]:
                    if publisher is not None and rclpy.ok():
                        publisher.wait_for_all_acked(Duration(seconds=5.0))
            except RCLError:  # shut down meanwhile: nothing more to wait for
                pass
            time.sleep(0.3)  # let the transport flush what was acknowledged last
            node.destroy_node()
            rclpy.try_shutdown()
        return sent
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        reader.close()
