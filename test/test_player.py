"""`pedmtl play`: publish a bag through rclpy, subscribe, compare with the bag."""

import subprocess
import time

import numpy as np
from pedmtl_ros.data import bags
import pytest
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros_harness import INSTALL, next_domain, ros_env
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image

PEDMTL = INSTALL / 'lib' / 'pedmtl_ros' / 'pedmtl'
pytestmark = pytest.mark.skipif(not PEDMTL.exists(), reason='no colcon install (make install)')


@pytest.fixture(scope='module')
def bag(tmp_path_factory):
    out = tmp_path_factory.mktemp('play') / 'small_bag'
    frames = [np.full((360, 640, 3), i * 10, np.uint8) for i in range(12)]
    bags.write_frames_bag(out, frames, progress=False)
    return out


def _listen(domain, argv, seconds=40):
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node('play_listener', context=context)
    images, clocks, infos = [], [], []
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Image, bags.IMAGE_TOPIC, images.append, qos)
    node.create_subscription(CameraInfo, bags.INFO_TOPIC, infos.append, qos)
    node.create_subscription(Clock, '/clock', clocks.append, 100)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    process = subprocess.Popen([str(PEDMTL), 'play'] + argv, env=ros_env(domain),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    end = time.monotonic() + seconds
    while process.poll() is None and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.02)
    quiet = 0
    while quiet < 10:  # drain what is still queued: one callback per spin
        before = len(images) + len(clocks) + len(infos)
        executor.spin_once(timeout_sec=0.05)
        quiet = quiet + 1 if len(images) + len(clocks) + len(infos) == before else 0
    output = process.communicate(timeout=10)[0] if process.poll() is not None else ''
    if process.poll() is None:
        process.kill()
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=context)
    return process.returncode, output, images, clocks, infos


# Discovery matches the two ends of a topic one at a time. A subscriber on every played topic
# ends the player's --wait once its writers know our readers, however slow that is; our readers
# may learn of its writers later and drop what arrives meanwhile, which the player's history
# (history_depth) lets them ask for again. --delay adds a second of margin.
MATCHED = ['--wait', '30', '--delay', '1']


def test_play_publishes_every_image_with_recorded_stamps(bag):
    domain = next_domain()
    argv = [str(bag), '--clock', '--rate', '2.0'] + MATCHED
    code, output, images, clocks, infos = _listen(domain, argv)
    assert code == 0, output
    assert 'played 24 messages' in output  # 12 images and 12 camera infos
    assert len(infos) == 12
    stamps = [(m.header.stamp.sec - bags.BAG_EPOCH_S) + m.header.stamp.nanosec * 1e-9
              for m in images]
    assert stamps == pytest.approx([i / 30 for i in range(12)], abs=1e-6)
    assert [int(np.asarray(m.data)[0]) for m in images] == [i * 10 for i in range(12)]
    clock_times = [(c.clock.sec - bags.BAG_EPOCH_S) + c.clock.nanosec * 1e-9 for c in clocks]
    assert clock_times and max(clock_times) == pytest.approx(11 / 30, abs=1e-6)
    assert clock_times == sorted(clock_times)


def test_play_topic_filter_and_bad_bag(bag, tmp_path):
    domain = next_domain()
    code, output, images, _, infos = _listen(domain, [str(bag), '--topics', bags.INFO_TOPIC] +
                                             MATCHED)
    assert code == 0 and images == [] and len(infos) == 12 and 'played 12 messages' in output
    code, output, *_ = _listen(domain, [str(tmp_path / 'nothing')], seconds=20)
    assert code == 2 and output.startswith('pedmtl: error: ') and output.count('\n') == 1
    code, output, *_ = _listen(domain, [str(bag), '--delay', '-1'], seconds=20)
    assert code == 2 and output.count('\n') == 1 and 'delay' in output


def test_history_depth_holds_seconds_of_playback_within_budget():
    from pedmtl_ros.ros.player import history_depth
    assert history_depth(12, 366_666_667, 2.0, 365) == 12  # the whole small bag
    assert history_depth(1800, 60 * 10**9, 1.0, 40_000) == 120  # 4 s at 30 Hz
    assert history_depth(1800, 60 * 10**9, 2.0, 40_000) == 240  # twice as fast
    assert history_depth(1800, 60 * 10**9, 1.0, 6_220_800) == 2**28 // 6_220_800  # 1080p raw
    assert history_depth(5, 10**9, 1.0, 2**30) == 10  # never under the usual default
    assert history_depth(0, 0, 1.0, 0) == 10
    for bad in ((-1, 0, 1.0, 0), (1, -1, 1.0, 0), (1, 0, 0.0, 0), (1, 0, 1.0, -5)):
        with pytest.raises(ValueError):
            history_depth(*bad)
