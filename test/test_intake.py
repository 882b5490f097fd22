"""The node's image intake: newest-due picking, its callback group, QoS and size warnings."""

from pedmtl_ros.ros.intake import (FASTDDS_DEFAULT_SEGMENT, incompatible_qos_message,
                                   large_image_warning, NewestDue, WorkerOnly)


def test_newest_due_keeps_the_newest_due_frame_and_counts_the_rest():
    picker = NewestDue()
    assert picker.pick(iter([1, 2, 3, 4, 5]), lambda item: item != 4) == 5
    assert (picker.received, picker.skipped, picker.dropped, picker.taken) == (4, 1, 3, 5)
    assert picker.pick(iter([6, 7]), lambda item: False) is None
    assert picker.pick(iter([]), lambda item: True) is None
    assert picker.pick(iter([8]), lambda item: True) == 8
    assert (picker.received, picker.skipped, picker.dropped, picker.taken) == (5, 3, 3, 8)


def test_worker_only_group_keeps_its_entities_from_executors():
    group = WorkerOnly()
    assert not group.can_execute(object()) and not group.beginning_execution(object())


def test_incompatible_qos_message_names_policy_and_fix():
    from rclpy.qos import QoSPolicyKind
    reliable = incompatible_qos_message('/cam', QoSPolicyKind.RELIABILITY, 'reliable')
    assert 'incompatible QoS on /cam' in reliable and 'reliability:=best_effort' in reliable
    other = incompatible_qos_message('/cam', int(QoSPolicyKind.DEADLINE), 'best_effort')
    assert 'deadline policy' in other and 'ros2 topic info -v /cam' in other
    assert '\n' not in reliable + other


def test_large_image_warning_only_for_fastdds_defaults_and_big_frames():
    raw = 640 * 360 * 3
    text = large_image_warning(raw, 'rmw_fastrtps_cpp', {})
    assert '675 KiB' in text and '512 KiB' in text and 'fastdds_large_images.xml' in text
    assert '\n' not in text
    assert large_image_warning(FASTDDS_DEFAULT_SEGMENT, 'rmw_fastrtps_cpp', {}) is None
    assert large_image_warning(raw, 'rmw_cyclonedds_cpp', {}) is None
    for name in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE'):
        assert large_image_warning(raw, 'rmw_fastrtps_cpp', {name: '/my.xml'}) is None


def test_large_image_warning_for_input_names_the_camera_topic_and_its_driver():
    raw = 640 * 360 * 3
    text = large_image_warning(raw, 'rmw_fastrtps_cpp', {}, '/camera/image_raw')
    assert text.startswith('/camera/image_raw frames are 675 KiB')
    assert 'driver' in text and 'fastdds_large_images.xml' in text and '\n' not in text
    assert large_image_warning(160 * 96 * 3, 'rmw_fastrtps_cpp', {}, '/camera/image_raw') is None
    assert large_image_warning(raw, 'rmw_fastrtps_cpp', {'FASTRTPS_DEFAULT_PROFILES_FILE': 'p'},
                               '/camera/image_raw') is None


def test_large_images_profile_grows_the_shared_memory_segment():
    import xml.etree.ElementTree as ET
    from pedmtl_ros.config import config_dir, LARGE_IMAGES_PROFILE
    ns = {'f': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(config_dir() / LARGE_IMAGES_PROFILE).getroot()
    shm = [t for t in root.iterfind('f:transport_descriptors/f:transport_descriptor', ns)
           if t.findtext('f:type', namespaces=ns) == 'SHM']
    assert int(shm[0].findtext('f:segment_size', namespaces=ns)) >= 16 * 640 * 360 * 3
    participant = root.find('f:participant', ns)
    assert participant.get('is_default_profile') == 'true'
    used = [t.text for t in participant.iterfind('f:rtps/f:userTransports/f:transport_id', ns)]
    assert shm[0].findtext('f:transport_id', namespaces=ns) in used and len(used) == 2
