"""Run the installed detector_node as a subprocess and talk to it over DDS (test helper)."""

import fcntl
import os
from pathlib import Path
import signal
import subprocess
import tempfile
import time

from pedmtl_ros.ros.conversions import stamp_to_seconds
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2

REPO = Path(__file__).resolve().parents[1]
INSTALL = REPO / 'install' / 'pedmtl_ros'
NODE = INSTALL / 'lib' / 'pedmtl_ros' / 'detector_node'


# DDS domains: with ROS_DOMAIN_ID set every test uses it; otherwise this run takes a block of
# DOMAIN_BLOCK domains that no other test run on the machine holds (an exclusive lock on a file
# per block, released when the process ends) and goes through them in turn, so that a test
# never meets the last one's node while its participant is still being forgotten
DOMAIN_BLOCK = 8
DOMAIN_BLOCKS = range(1, 101 - DOMAIN_BLOCK, DOMAIN_BLOCK)  # within Fast DDS's port range
_block = {}


def _lock_block():
    for first in DOMAIN_BLOCKS:
        handle = open(Path(tempfile.gettempdir()) / f'pedmtl_ros-dds-{first}.lock', 'w')
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return first, handle
    raise RuntimeError(f'every block of {DOMAIN_BLOCK} DDS domains in 1..100 is held by another '
                       'test run; set ROS_DOMAIN_ID')


def next_domain():
    """
    Give the DDS domain for the next test's node and harness.

    :returns: ``ROS_DOMAIN_ID`` when it is set, else the next domain of this run's block
    """
    if os.environ.get('ROS_DOMAIN_ID'):
        return int(os.environ['ROS_DOMAIN_ID'])
    if not _block:
        _block['first'], _block['lock'] = _lock_block()
        _block['next'] = 0
    domain = _block['first'] + _block['next'] % DOMAIN_BLOCK
    _block['next'] += 1
    return domain


def ros_env(domain_id):
    """
    Build the environment of the installed package.

    :param domain_id: the ROS domain, so that parallel runs do not meet
    :returns: a dict for ``subprocess``
    """
    site = next((INSTALL / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(site), env.get('PYTHONPATH', '')])
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(INSTALL), str(REPO / '.venv')])
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['PYTHONUNBUFFERED'] = '1'
    env['PYTHONFAULTHANDLER'] = '1'  # SIGABRT prints every thread's stack
    return env


def start_node(domain_id, params, log_path, remaps=()):
    """
    Start ``detector_node`` with parameters.

    :param domain_id: the ROS domain
    :param params: ``{name: value}`` passed as ``-p name:=value``
    :param log_path: where stdout and stderr go
    :param remaps: ``FROM:=TO`` remaps passed with ``-r`` (``__ns:=/front`` among them)
    :returns: the ``subprocess.Popen``
    """
    argv = [str(NODE), '--ros-args']
    for name, value in params.items():
        argv += ['-p', f'{name}:={value}']
    for remap in remaps:
        argv += ['-r', remap]
    log = open(log_path, 'w')
    return subprocess.Popen(argv, env=ros_env(domain_id), stdout=log, stderr=subprocess.STDOUT)


def stop(process, signum=signal.SIGTERM, timeout=20):
    """
    Stop a process with a signal; on a hang, make it print its threads' stacks and kill it.

    A process started with :func:`ros_env` has ``faulthandler`` on, so the SIGABRT sent after
    ``timeout`` writes a traceback of every thread to its log, which tells where it hung.

    :param process: the ``Popen``
    :param signum: the polite signal
    :param timeout: seconds to wait for an exit
    :returns: the exit code, or ``None`` when it did not exit in time
    """
    if process.poll() is not None:
        return process.returncode
    process.send_signal(signum)
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.send_signal(signal.SIGABRT)
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        return None


class Harness:
    """An rclpy node in the test process: publishes images, collects intent clouds."""

    def __init__(self, domain_id, image_topic='/camera/image_raw', image_type=Image,
                 intent_topic='/pedestrians/intent'):
        """
        Create the node, publisher and subscriber.

        :param domain_id: the ROS domain of the node under test
        :param image_topic: where to publish images
        :param image_type: ``Image`` or ``CompressedImage``
        :param intent_topic: where the node under test publishes its tables
        """
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('pedmtl_test_harness', context=self.context)
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.image_pub = self.node.create_publisher(image_type, image_topic, qos)
        self.clouds = []
        self.cloud_sub = self.node.create_subscription(PointCloud2, intent_topic,
                                                       self.clouds.append, 50)

    def spin(self, seconds):
        """
        Process callbacks for a while.

        :param seconds: how long
        """
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)

    def wait_for(self, predicate, timeout):
        """
        Spin until ``predicate()`` holds.

        :param predicate: a callable
        :param timeout: seconds
        :returns: whether it held in time
        """
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return predicate()

    def wait_connected(self, process, timeout=60):
        """
        Wait until the node under test subscribes to our images and publishes intent.

        :param process: the node's ``Popen``, to notice an early exit
        :param timeout: seconds
        :returns: whether both ends matched
        """
        def ready():
            assert process.poll() is None, 'detector_node exited early'
            return (self.image_pub.get_subscription_count() > 0 and
                    self.cloud_sub.get_publisher_count() > 0)
        return self.wait_for(ready, timeout)

    def prime(self, make_image, timeout=30):
        """
        Send frames stamped 1.0, 1.1, ... until a cloud comes back, then forget the clouds.

        Discovery matches the two ends of a topic one at a time: our reader can know the
        node's writer before the writer knows our reader, and a volatile writer drops what it
        publishes meanwhile. After a cloud has arrived, both ends of both topics are matched.
        A loaded node may still be working through the priming frames then, so we wait for
        the cloud of the last one (the newest frame is never dropped) before forgetting.
        Tests then start at a later stamp, which the node takes as a new window.

        :param make_image: a callable ``stamp -> Image``
        :param timeout: seconds
        :returns: whether a cloud arrived
        """
        stamp, last = 1.0, None
        end = time.monotonic() + timeout
        while not self.clouds and time.monotonic() < end:
            self.image_pub.publish(make_image(stamp))
            stamp, last = stamp + 0.1, stamp
            self.spin(0.1)
        primed = bool(self.clouds)
        if primed:
            self.wait_for(lambda: any(stamp_to_seconds(c.header.stamp) >= last - 1e-6
                                      for c in self.clouds), 10)
            self.spin(0.1)
        self.clouds.clear()
        return primed

    def close(self):
        """Destroy the node and its context."""
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
