"""Bags: synth -> bag -> read back, the real PIE clip, atomic writes, bad inputs."""

import struct

from conftest import REPO, shared_file
import cv2
import numpy as np
from pedmtl_ros.data import bags, pie
from pedmtl_ros.data.synthetic import generate, SynthConfig
from pedmtl_ros.errors import InputError
import pytest

DEMO_BAG = REPO / 'bags' / 'pedmtl_demo'


@pytest.fixture(scope='module')
def mini(tmp_path_factory):
    root = tmp_path_factory.mktemp('bagdata') / 'mini'
    generate(root, SynthConfig(videos=3, seconds=2.0, width=640, height=360, seed=5,
                               sets=('set03', 'set01', 'set05')))
    return root


def test_bag_round_trip_raw(tmp_path, mini):
    out = tmp_path / 'demo_bag'
    set_id, video_id, count = bags.make_pie_bag(mini, out, progress=False)
    assert (set_id, video_id, count) == ('set03', 'video_0001', 60)
    assert sorted(p.name for p in out.iterdir()) == ['demo_bag.mcap', 'metadata.yaml']
    messages = bags.read_bag(out)
    by_topic = {}
    for topic, stamp, msg in messages:
        by_topic.setdefault(topic, []).append((stamp, msg))
    assert {t: len(v) for t, v in by_topic.items()} == {
        bags.IMAGE_TOPIC: 60, bags.INFO_TOPIC: 60, bags.TRUTH_TOPIC: 60}
    stamps = [s for s, _ in by_topic[bags.IMAGE_TOPIC]]
    assert np.allclose(np.diff(stamps), 1e9 / 30, atol=1)
    for stamp, msg in by_topic[bags.IMAGE_TOPIC]:
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == stamp
    image = by_topic[bags.IMAGE_TOPIC][10][1]
    assert (image.encoding, image.width, image.height, image.step) == ('bgr8', 640, 360, 1920)
    capture = cv2.VideoCapture(str(pie.PieDataset(mini).clip_path(set_id, video_id)))
    for _ in range(11):
        ok, frame = capture.read()
    decoded = np.asarray(image.data).reshape(360, 640, 3)
    assert np.abs(decoded.astype(int) - frame.astype(int)).mean() < 2.0
    info = by_topic[bags.INFO_TOPIC][0][1]
    assert info.k[0] == pytest.approx(1004.8374471951423 / 3) and info.width == 640


def test_bag_ground_truth_matches_annotations(tmp_path, mini):
    out = tmp_path / 'truth_bag'
    bags.make_pie_bag(mini, out, 'set03', 'video_0001', progress=False)
    dataset = pie.PieDataset(mini)
    tracks = [t for t in dataset.annotations('set03', 'video_0001').tracks
              if t.label == 'pedestrian']
    attributes = dataset.attributes('set03', 'video_0001')
    truth = bags.read_bag(out, topics=[bags.TRUTH_TOPIC])
    for frame in (0, 30, 59):
        table = bags.table_from_cloud(truth[frame][2])
        want = sorted(t.boxes[t.frames == frame][0].tolist() for t in tracks
                      if (t.frames == frame).any())
        got = sorted(table[['u_min', 'v_min', 'u_max', 'v_max']].tolist())
        assert np.allclose(got, want, atol=0.01)  # 640x360 clip: no scaling
        for row in table:
            known = [a for a in attributes.values() if a.intention_prob == pytest.approx(
                float(row['p_cross']), abs=1e-6)]
            assert row['intent'] == 255 or row['intent'] == int(known[0].intends_to_cross)
        assert (table['track_id'] > 0).all()


def test_bag_compressed_decodes_and_reads_with_mcap(tmp_path, mini):
    from mcap.reader import make_reader
    out = tmp_path / 'jpeg_bag'
    bags.make_pie_bag(mini, out, 'set01', 'video_0001', 5, 15, compressed=True,
                      progress=False)
    messages = bags.read_bag(out, topics=[bags.COMPRESSED_TOPIC])
    assert len(messages) == 10
    assert messages[0][1] == bags.BAG_EPOCH_S * 10**9 + round(5e9 / 30)
    jpeg = cv2.imdecode(np.asarray(messages[0][2].data, np.uint8), cv2.IMREAD_COLOR)
    assert jpeg.shape == (360, 640, 3) and messages[0][2].format == 'jpeg'
    with open(out / 'jpeg_bag.mcap', 'rb') as handle:
        summary = make_reader(handle).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts[c.id]
              for c in summary.channels.values()}
    assert counts == {bags.COMPRESSED_TOPIC: 10, bags.INFO_TOPIC: 10, bags.TRUTH_TOPIC: 10}
    assert {s.name for s in summary.schemas.values()} >= {'sensor_msgs/msg/CompressedImage'}


def test_bag_from_real_pie_footage(tmp_path):
    gif = shared_file('data', 'pie', 'demos', 'beh_demo.gif')
    frames = list(bags.read_clip(gif))
    out = tmp_path / 'real_bag'
    count = bags.write_frames_bag(out, frames, progress=False)
    assert count == len(frames) == 30
    images = bags.read_bag(out, topics=[bags.IMAGE_TOPIC])
    assert len(images) == 30
    first = np.asarray(images[0][2].data).reshape(360, 640, 3)[..., ::-1]
    want = cv2.resize(frames[0], (640, 360), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(first, want)


def test_bag_interrupted_write_leaves_nothing_and_rerun_succeeds(tmp_path, mini):
    out = tmp_path / 'cut_bag'

    def frames():
        yield np.zeros((360, 640, 3), np.uint8)
        yield np.zeros((360, 640, 3), np.uint8)
        raise KeyboardInterrupt  # the user pressed Ctrl-C mid-write

    with pytest.raises(KeyboardInterrupt):
        bags.write_frames_bag(out, frames(), progress=False)
    assert list(tmp_path.iterdir()) == []
    bags.make_pie_bag(mini, out, progress=False)
    assert (out / 'metadata.yaml').is_file()


def test_bag_refuses_existing_output(tmp_path, mini):
    out = tmp_path / 'exists'
    out.mkdir()
    with pytest.raises(InputError, match='bag output exists'):
        bags.make_pie_bag(mini, out, progress=False)


@pytest.mark.parametrize('problem', ['missing video', 'truncated xml', 'unknown value'])
def test_bag_bad_input_names_file_and_writes_nothing(tmp_path, mini, problem):
    import shutil
    root = tmp_path / 'copy'
    shutil.copytree(mini, root)
    annt = root / 'annotations' / 'set03' / 'video_0001_annt.xml'
    if problem == 'missing video':
        (root / 'PIE_clips' / 'set03' / 'video_0001.mp4').unlink()
        culprit = 'video_0001.mp4'
    elif problem == 'truncated xml':
        annt.write_text(annt.read_text()[:5000])
        culprit = annt.name
    else:
        annt.write_text(annt.read_text().replace('>walking<', '>moonwalking<', 1))
        culprit = annt.name
    with pytest.raises(InputError) as info:
        bags.make_pie_bag(root, tmp_path / 'bag', 'set03', 'video_0001', progress=False)
    assert culprit in str(info.value) and '\n' not in str(info.value)
    assert not (tmp_path / 'bag').exists()
    assert [p.name for p in tmp_path.iterdir()] == ['copy']


def test_read_bag_rejects_corrupt_file(tmp_path, mini):
    out = tmp_path / 'bad_bag'
    bags.make_pie_bag(mini, out, end=3, progress=False)
    mcap = out / 'bad_bag.mcap'
    mcap.write_bytes(mcap.read_bytes()[:200])
    with pytest.raises(InputError, match='unreadable bag'):
        bags.read_bag(out)


def test_bag_sigkill_mid_write_leaves_no_bag_and_rerun_succeeds(tmp_path, mini):
    import signal
    import subprocess
    import sys
    import time
    from conftest import REPO
    out = tmp_path / 'killed_bag'
    command = [sys.executable, '-m', 'pedmtl_ros.cli', 'bag', str(mini), str(out), '--quiet']
    process = subprocess.Popen(command, cwd=REPO)
    deadline = time.monotonic() + 60
    while not any(p.stat().st_size > 0 for p in tmp_path.glob('.killed_bag.*/*/*.mcap')):
        assert process.poll() is None and time.monotonic() < deadline, 'bag did not start'
        time.sleep(0.01)
    process.send_signal(signal.SIGKILL)  # no handler, no cleanup: as if the power went
    process.wait(timeout=10)
    assert not out.exists()
    assert subprocess.run(command, cwd=REPO, timeout=120).returncode == 0
    assert (out / 'metadata.yaml').is_file() and bags.read_bag(out)


# the /pedestrians/intent layout, written out by hand: (name, offset, PointField datatype)
# with FLOAT32 = 7, UINT8 = 2, INT32 = 5; 44 bytes a row, little-endian, 3 bytes of padding
PINNED_FIELDS = [('x', 0, 7), ('y', 4, 7), ('z', 8, 7), ('u_min', 12, 7), ('v_min', 16, 7),
                 ('u_max', 20, 7), ('v_max', 24, 7), ('score', 28, 7), ('p_cross', 32, 7),
                 ('intent', 36, 2), ('track_id', 40, 5)]
PINNED_ROW = struct.Struct('<9fB3xi')


def test_demo_bag_is_a_jazzy_bag_stamped_at_the_epoch_with_offered_qos():
    import yaml
    meta = yaml.safe_load((DEMO_BAG / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['ros_distro'] == 'jazzy' and meta['storage_identifier'] == 'mcap'
    assert meta['starting_time']['nanoseconds_since_epoch'] == 1_767_225_600 * 10**9
    topics = {t['topic_metadata']['name']: t['topic_metadata']
              for t in meta['topics_with_message_count']}
    assert set(topics) == {bags.COMPRESSED_TOPIC, bags.INFO_TOPIC, bags.TRUTH_TOPIC}
    for topic in topics.values():
        (qos,) = topic['offered_qos_profiles']
        assert (qos['reliability'], qos['durability'], qos['history'], qos['depth']) == (
            'reliable', 'volatile', 'keep_last', 10)


def test_demo_bag_truth_clouds_decode_with_the_pinned_layout():
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import get_typestore, Stores
    store = get_typestore(Stores.ROS2_JAZZY)
    rows = clouds = 0
    with Reader(DEMO_BAG) as reader:
        truth = [c for c in reader.connections if c.topic == bags.TRUTH_TOPIC]
        for connection, timestamp, raw in reader.messages(connections=truth):
            cloud = store.deserialize_cdr(raw, connection.msgtype)
            assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == \
                [field + (1,) for field in PINNED_FIELDS]
            assert (cloud.point_step, cloud.height, cloud.is_bigendian) == (44, 1, False)
            assert cloud.row_step == 44 * cloud.width == len(cloud.data)
            assert cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec == timestamp
            for values in PINNED_ROW.iter_unpack(bytes(cloud.data)):
                x, y, z, u1, v1, u2, v2, score, p_cross, intent, track_id = values
                assert u1 < u2 and v1 < v2 and 0 <= u1 and u2 <= 640 and v2 <= 360
                assert score == 1.0 and 1 <= track_id <= 7  # the bag's seven pedestrians
                assert intent in (0, 1, 255) and (intent == 255) == (p_cross != p_cross)
                assert z > 0 or z != z  # in front of the camera, or no ground point
                rows += 1
            clouds += 1
    assert clouds == 300 and rows > 300
