"""
Write and read rosbag2 bags (``metadata.yaml`` + ``.mcap``, version 9, Jazzy definitions).

The writer uses ``rosbags``, so it needs no ROS install, and the bags play with
``ros2 bag play`` on a Jazzy machine as with ``pedmtl play``. Topics:

- ``/camera/image_raw`` (``sensor_msgs/Image``, bgr8, 640x360), or with ``compressed``
  ``/camera/image_raw/compressed`` (``sensor_msgs/CompressedImage``, JPEG);
- ``/camera/camera_info`` (``sensor_msgs/CameraInfo``) from the PIE calibration;
- ``/pie/ground_truth`` (``sensor_msgs/PointCloud2``) in the ``/pedestrians/intent`` schema
  (:mod:`pedmtl_ros.schema`): boxes in bag-image pixels, ``p_cross`` = ``intention_prob``,
  ``intent`` the PIE label (255 for pedestrians without intention attributes) and a
  ``track_id`` per PIE pedestrian id (the bag's ``pie_track_ids`` custom data maps them).

Header stamps and log times are the frame times, ``BAG_EPOCH_S + frame / 30`` seconds: a
realistic epoch, so that latencies against the wall clock read as they would on a robot.
``metadata.yaml`` says ``ros_distro: jazzy`` and records each topic's offered QoS (reliable,
keep last 10, volatile), which ``ros2 bag play`` offers again. A bag is written to a temporary
directory and renamed on success, so an interrupted run leaves no complete-looking bag.
"""

import json
import os
from pathlib import Path
import shutil
import tempfile

import cv2
import numpy as np
from pedmtl_ros.data import pie
from pedmtl_ros.data.image import resize_frame
from pedmtl_ros.errors import InputError
from pedmtl_ros.geometry import ground_points, PIE_CALIBRATION, scale_intrinsics
from pedmtl_ros.progress import Progress
from pedmtl_ros.schema import INTENT_DTYPE, INTENT_FIELDS, intent_table

BAG_SIZE = (360, 640)
IMAGE_TOPIC = '/camera/image_raw'
COMPRESSED_TOPIC = '/camera/image_raw/compressed'
INFO_TOPIC = '/camera/camera_info'
TRUTH_TOPIC = '/pie/ground_truth'
FRAME_ID = 'camera_optical_frame'
# the stamp of frame 0: 2026-01-01T00:00:00Z
BAG_EPOCH_S = 1_767_225_600
ROS_DISTRO = 'jazzy'
# the QoS each topic is recorded as offered with, as ros2 bag record writes it
OFFERED_QOS = {'history': 'KEEP_LAST', 'depth': 10, 'reliability': 'RELIABLE',
               'durability': 'VOLATILE', 'liveliness': 'AUTOMATIC'}


def _typestore():
    from rosbags.typesys import get_typestore, Stores
    return get_typestore(Stores.ROS2_JAZZY)


def _offered_qos():
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)
    infinite = QosTime(sec=9223372036, nsec=854775807)  # rmw's "infinite" duration
    return [Qos(QosHistory[OFFERED_QOS['history']], OFFERED_QOS['depth'],
                QosReliability[OFFERED_QOS['reliability']],
                QosDurability[OFFERED_QOS['durability']], infinite, infinite,
                QosLiveliness[OFFERED_QOS['liveliness']], infinite, False)]


def _set_distro(metadata_path):
    # rosbags writes ros_distro: rosbags; ros2 bag record writes the distro it runs on
    text = metadata_path.read_text()
    if text.count('ros_distro: rosbags\n') != 1:
        raise InputError(str(metadata_path), 'no ros_distro line where rosbags writes one')
    metadata_path.write_text(text.replace('ros_distro: rosbags\n', f'ros_distro: {ROS_DISTRO}\n'))


def _header(store, nanos):
    time_type = store.types['builtin_interfaces/msg/Time']
    header_type = store.types['std_msgs/msg/Header']
    return header_type(stamp=time_type(sec=nanos // 10**9, nanosec=nanos % 10**9),
                       frame_id=FRAME_ID)


def ground_truth_table(tracks, attributes, ids, frame, scale, calibration):
    """
    Build one frame's ground-truth table in the ``/pedestrians/intent`` schema.

    :param tracks: the video's pedestrian :class:`~pedmtl_ros.data.cvat.Track` list
    :param attributes: ``{ped_id: PedAttributes}``
    :param ids: ``{ped_id: track_id}``
    :param frame: the frame index
    :param scale: ``(sx, sy)`` from annotation pixels to bag pixels
    :param calibration: a calibration dict (:data:`~pedmtl_ros.geometry.PIE_CALIBRATION`)
    :returns: a structured array of :data:`~pedmtl_ros.schema.INTENT_DTYPE`
    """
    rows = []
    for track in tracks:
        hit = np.flatnonzero(track.frames == frame)
        if len(hit):
            rows.append((track, hit[0]))
    table = intent_table(len(rows))
    if not rows:
        return table
    boxes = np.array([t.boxes[i] for t, i in rows]) * np.array(scale * 2)
    table['u_min'], table['v_min'] = boxes[:, 0], boxes[:, 1]
    table['u_max'], table['v_max'] = boxes[:, 2], boxes[:, 3]
    table['score'] = 1.0
    for row, (track, _) in enumerate(rows):
        table['track_id'][row] = ids[track.object_id]
        attrs = attributes.get(track.object_id)
        if attrs is not None:
            table['p_cross'][row] = attrs.intention_prob
            table['intent'][row] = int(attrs.intends_to_cross)
    intrinsics = scale_intrinsics(calibration['intrinsics'], calibration['size'], BAG_SIZE)
    xyz = ground_points((boxes[:, 0] + boxes[:, 2]) / 2, boxes[:, 3], intrinsics,
                        calibration['height_m'], calibration['pitch_deg'])
    table['x'], table['y'], table['z'] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return table


def _camera_info(store, header, calibration):
    fx, fy, cx, cy = scale_intrinsics(calibration['intrinsics'], calibration['size'], BAG_SIZE)
    info_type = store.types['sensor_msgs/msg/CameraInfo']
    roi_type = store.types['sensor_msgs/msg/RegionOfInterest']
    return info_type(
        header=header, height=BAG_SIZE[0], width=BAG_SIZE[1], distortion_model='equidistant',
        d=np.array(calibration['distortion'], dtype=np.float64),
        k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64),
        r=np.eye(3).ravel(), p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], np.float64),
        binning_x=0, binning_y=0,
        roi=roi_type(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def _cloud(store, header, table):
    field_type = store.types['sensor_msgs/msg/PointField']
    cloud_type = store.types['sensor_msgs/msg/PointCloud2']
    fields = [field_type(name=n, offset=o, datatype=d, count=c) for n, o, d, c in INTENT_FIELDS]
    return cloud_type(header=header, height=1, width=len(table), fields=fields,
                      is_bigendian=False, point_step=INTENT_DTYPE.itemsize,
                      row_step=INTENT_DTYPE.itemsize * len(table),
                      data=np.frombuffer(table.tobytes(), np.uint8), is_dense=False)


def write_frames_bag(out, frames, compressed=False, truth=None, calibration=PIE_CALIBRATION,
                     custom=None, fps=pie.FPS, first_frame=0, progress=True,
                     epoch_s=BAG_EPOCH_S):
    """
    Write a bag from RGB frames, atomically.

    :param out: the bag directory to create (it must not exist)
    :param frames: an iterable of ``[H, W, 3]`` uint8 RGB frames (resized to 640x360)
    :param compressed: write JPEG ``CompressedImage`` instead of raw ``Image``
    :param truth: a callable ``frame_index -> table`` for ``/pie/ground_truth``, or ``None``
    :param calibration: the camera calibration for ``/camera/camera_info``
    :param custom: ``{key: str}`` custom data for ``metadata.yaml``
    :param fps: the frame rate; stamps are ``epoch_s + frame_index / fps``
    :param first_frame: the index of the first frame (for stamps)
    :param progress: draw a progress bar on stderr
    :param epoch_s: the stamp of frame 0 in seconds (:data:`BAG_EPOCH_S`)
    :returns: the number of frames written
    :raises InputError: when ``out`` exists or no frame was given
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.writer import WriterError
    out = Path(out)
    if out.exists():
        raise InputError(str(out), 'bag output exists; choose a new path')
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f'.{out.name}.', dir=out.parent))
    bag_dir = staging / out.name
    store = _typestore()
    count = 0
    bar = Progress(f'bag {out.name}', 0) if progress else None
    try:
        with Writer(bag_dir, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            qos = _offered_qos()
            if compressed:
                image_conn = writer.add_connection(COMPRESSED_TOPIC,
                                                   'sensor_msgs/msg/CompressedImage',
                                                   typestore=store, offered_qos_profiles=qos)
            else:
                image_conn = writer.add_connection(IMAGE_TOPIC, 'sensor_msgs/msg/Image',
                                                   typestore=store, offered_qos_profiles=qos)
            info_conn = writer.add_connection(INFO_TOPIC, 'sensor_msgs/msg/CameraInfo',
                                              typestore=store, offered_qos_profiles=qos)
            truth_conn = writer.add_connection(TRUTH_TOPIC, 'sensor_msgs/msg/PointCloud2',
                                               typestore=store,
                                               offered_qos_profiles=qos) if truth else None
            for key, value in (custom or {}).items():
                writer.set_custom_data(key, value)
            for offset, rgb in enumerate(frames):
                index = first_frame + offset
                nanos = epoch_s * 10**9 + round(index * 1e9 / fps)
                header = _header(store, nanos)
                bgr = resize_frame(np.ascontiguousarray(rgb[..., ::-1]), BAG_SIZE)
                if compressed:
                    ok, jpeg = cv2.imencode('.jpg', bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
                    msg = store.types['sensor_msgs/msg/CompressedImage'](
                        header=header, format='jpeg', data=jpeg.ravel())
                    kind = 'sensor_msgs/msg/CompressedImage'
                else:
                    msg = store.types['sensor_msgs/msg/Image'](
                        header=header, height=BAG_SIZE[0], width=BAG_SIZE[1], encoding='bgr8',
                        is_bigendian=0, step=BAG_SIZE[1] * 3, data=bgr.ravel())
                    kind = 'sensor_msgs/msg/Image'
                writer.write(info_conn, nanos, store.serialize_cdr(
                    _camera_info(store, header, calibration), 'sensor_msgs/msg/CameraInfo'))
                writer.write(image_conn, nanos, store.serialize_cdr(msg, kind))
                if truth_conn is not None:
                    writer.write(truth_conn, nanos, store.serialize_cdr(
                        _cloud(store, header, truth(index)), 'sensor_msgs/msg/PointCloud2'))
                count += 1
                if bar:
                    bar.update()
            if count == 0:
                raise InputError(str(out), 'no frames to write')
        _set_distro(bag_dir / 'metadata.yaml')
        os.replace(bag_dir, out)
    except WriterError as exc:
        raise InputError(str(out), f'cannot write bag ({exc})') from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if bar:
            bar.close()
    return count


def read_clip(path, start=0, end=None):
    """
    Yield RGB frames of a video file.

    :param path: the video (mp4, or a GIF such as PIE's demo clips)
    :param start: the first frame index
    :param end: one past the last frame index (``None``: to the end)
    :returns: a generator of ``[H, W, 3]`` uint8 RGB frames
    :raises InputError: when the file is missing or not a readable video
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), 'no such video file')
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise InputError(str(path), 'not a readable video')
    try:
        index = 0
        while end is None or index < end:
            ok, frame = capture.read()
            if not ok:
                if index == 0:
                    raise InputError(str(path), 'video has no decodable frame')
                break
            if index >= start:
                yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        capture.release()


def make_pie_bag(root, out, set_id=None, video_id=None, start=0, end=None, compressed=False,
                 calibration=PIE_CALIBRATION, progress=True):
    """
    Write a bag of one PIE-layout video with its ground truth.

    :param root: the dataset root (real PIE or mini-PIE)
    :param out: the bag directory to create
    :param set_id: the set (default: the first test-split set with a clip)
    :param video_id: the video (default: the set's first with a clip)
    :param start: the first frame
    :param end: one past the last frame (``None``: the whole clip)
    :param compressed: JPEG images instead of raw bgr8
    :param calibration: the camera calibration
    :param progress: draw a progress bar
    :returns: ``(set_id, video_id, frames written)``
    :raises InputError: when the video, its boxes or its attributes are missing or malformed,
        or the clip is shorter than its annotations
    """
    dataset = pie.PieDataset(root)
    if set_id is None:
        candidates = [s for s in pie.SPLITS['test'] + pie.SPLITS['val'] + pie.SPLITS['train']
                      if any(dataset.clip_path(s, v).is_file() for v in dataset.videos(s))]
        if not candidates:
            raise InputError(str(root), 'no PIE_clips/setXX/video_XXXX.mp4 found')
        set_id = candidates[0]
    if video_id is None:
        videos = [v for v in dataset.videos(set_id) if dataset.clip_path(set_id, v).is_file()]
        if not videos:
            raise InputError(str(dataset.root / 'PIE_clips' / set_id), 'no clip in this set')
        video_id = videos[0]
    clip = dataset.clip_path(set_id, video_id)
    if not clip.is_file():
        raise InputError(str(clip), 'no such video file')
    boxes = dataset.annotations(set_id, video_id)
    dataset.check_clip(set_id, video_id, boxes.num_frames)
    attributes = dataset.attributes(set_id, video_id)
    tracks = [t for t in boxes.tracks if t.label == 'pedestrian']
    ids = {t.object_id: n for n, t in enumerate(sorted(tracks, key=lambda t: t.object_id), 1)}
    scale = (BAG_SIZE[1] / boxes.width, BAG_SIZE[0] / boxes.height)

    def truth(frame):
        return ground_truth_table(tracks, attributes, ids, frame, scale, calibration)

    custom = {'pie_source': f'{set_id}/{video_id}', 'pie_track_ids': json.dumps(ids),
              'pie_frames': f'{start}..{"end" if end is None else end}'}
    count = write_frames_bag(out, read_clip(clip, start, end), compressed, truth, calibration,
                             custom, first_frame=start, progress=progress)
    return set_id, video_id, count


def read_bag(path, topics=None):
    """
    Read a bag's messages (rosbags deserialisation, no ROS install needed).

    :param path: the bag directory
    :param topics: topics to read (``None``: all)
    :returns: a list of ``(topic, timestamp_ns, message)`` in log-time order
    :raises InputError: when the bag is missing, truncated or corrupt
    """
    from rosbags.rosbag2 import Reader
    store = _typestore()
    out = []
    try:
        with Reader(path) as reader:
            connections = [c for c in reader.connections if topics is None or c.topic in topics]
            for connection, timestamp, raw in reader.messages(connections=connections):
                out.append((connection.topic, timestamp,
                            store.deserialize_cdr(raw, connection.msgtype)))
    except InputError:
        raise
    except Exception as exc:  # rosbags raises many types for damaged files
        message = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
        raise InputError(str(path), f'unreadable bag ({message[:160]})') from None
    return out


def table_from_cloud(cloud):
    """
    Unpack a deserialised ``/pie/ground_truth`` or ``/pedestrians/intent`` cloud.

    :param cloud: a rosbags ``sensor_msgs/msg/PointCloud2``
    :returns: a structured array of :data:`~pedmtl_ros.schema.INTENT_DTYPE`
    :raises ValueError: when the fields differ from the schema
    """
    fields = tuple((f.name, f.offset, f.datatype, f.count) for f in cloud.fields)
    if fields != INTENT_FIELDS or cloud.point_step != INTENT_DTYPE.itemsize:
        raise ValueError(f'cloud fields {fields} differ from the intent schema')
    return np.frombuffer(bytes(cloud.data), dtype=INTENT_DTYPE).copy()
