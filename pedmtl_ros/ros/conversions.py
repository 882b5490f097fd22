"""
Pure conversions between ROS messages and numpy arrays (no cv_bridge).

``/pedestrians/intent`` is a ``sensor_msgs/PointCloud2`` used as a typed table, one point per
pedestrian, with the fields of :data:`pedmtl_ros.schema.INTENT_DTYPE`.
"""

import collections
import functools
import struct

from builtin_interfaces.msg import Time
import cv2
import numpy as np
from pedmtl_ros import schema
from pedmtl_ros.errors import MessageError
from pedmtl_ros.schema import INTENT_DTYPE
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import Header

# encoding -> (channels, conversion to RGB or None)
ENCODINGS = {
    'rgb8': (3, None),
    'bgr8': (3, cv2.COLOR_BGR2RGB),
    'rgba8': (4, cv2.COLOR_RGBA2RGB),
    'bgra8': (4, cv2.COLOR_BGRA2RGB),
    'mono8': (1, cv2.COLOR_GRAY2RGB),
}

# decoding straight to RGB saves a pass over the image (0.1 ms a 640x360 JPEG, measured);
# the flag is OpenCV >= 4.10 (Ubuntu 24.04's python3-opencv is 4.6: BGR, then converted)
IMREAD_RGB = getattr(cv2, 'IMREAD_COLOR_RGB', None)

# libjpeg's DCT scaling, by factor: OpenCV's reduction bits (its REDUCED_GRAYSCALE flags,
# which are the reduction alone) to combine with IMREAD_RGB, and the BGR flags without it
REDUCED = ((8, cv2.IMREAD_REDUCED_GRAYSCALE_8, cv2.IMREAD_REDUCED_COLOR_8),
           (4, cv2.IMREAD_REDUCED_GRAYSCALE_4, cv2.IMREAD_REDUCED_COLOR_4),
           (2, cv2.IMREAD_REDUCED_GRAYSCALE_2, cv2.IMREAD_REDUCED_COLOR_2))

INTENT_FIELDS = tuple(PointField(name=name, offset=offset, datatype=datatype, count=count)
                      for name, offset, datatype, count in schema.INTENT_FIELDS)


# the encapsulation id of little-endian plain CDR, what Fast DDS writes on little-endian hosts;
# the payload after the 4-byte encapsulation header aligns each primitive to its size
CDR_LE = b'\x00\x01'

ImageView = collections.namedtuple(
    'ImageView', 'header height width encoding is_bigendian step data')
ImageView.__doc__ = """A ``sensor_msgs/Image`` read from its CDR (``data`` a view of the bytes)."""

CompressedView = collections.namedtuple('CompressedView', 'header format data')
CompressedView.__doc__ = """A ``sensor_msgs/CompressedImage`` read from its CDR, the same way."""


class _Cdr:
    """Read little-endian CDR primitives in order, bounds-checked, from a payload view."""

    def __init__(self, payload, kind):
        self.payload, self.kind, self.at = payload, kind, 0

    def _fail(self, what):
        return MessageError(f'truncated or malformed {self.kind} CDR ({len(self.payload) + 4} '
                            f'bytes): {what} at byte {self.at + 4}')

    def u32(self, what):
        self.at = (self.at + 3) & ~3
        if self.at + 4 > len(self.payload):
            raise self._fail(what)
        (value,) = struct.unpack_from('<I', self.payload, self.at)
        self.at += 4
        return value

    def u8(self, what):
        if self.at + 1 > len(self.payload):
            raise self._fail(what)
        self.at += 1
        return self.payload[self.at - 1]

    def octets(self, what):
        length = self.u32(f'{what} length')
        if self.at + length > len(self.payload):
            raise self._fail(f'{what} of {length} bytes')
        self.at += length
        return self.payload[self.at - length:self.at]

    def string(self, what):
        raw = self.octets(what)
        if len(raw) == 0 or raw[-1] != 0:
            raise self._fail(f'{what} without its terminating NUL')
        try:
            return bytes(raw[:-1]).decode('utf-8')
        except UnicodeDecodeError as exc:
            raise self._fail(f'{what} not UTF-8 ({exc.reason})') from None

    def header(self):
        sec, nanosec = self.u32('stamp.sec'), self.u32('stamp.nanosec')
        sec -= (sec & 0x80000000) << 1  # int32
        return Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=self.string('frame_id'))


def _from_cdr(data, kind, view, read):
    if len(data) < 4:
        raise MessageError(f'{kind.__name__} CDR of {len(data)} bytes has no encapsulation '
                           'header')
    if bytes(data[:2]) != CDR_LE:
        # big-endian or another encoding: the middleware's own deserialiser reads it
        try:
            msg = deserialize_message(bytes(data), kind)
        except RuntimeError as exc:
            raise MessageError(f'{kind.__name__} CDR not readable: {exc}'.split('\n')[0]) \
                from None
        return view._make(getattr(msg, field) for field in view._fields)
    return view._make(read(_Cdr(memoryview(data)[4:], kind.__name__)))


def _image(cdr):
    # in the message's field order, each read in turn
    return (cdr.header(), cdr.u32('height'), cdr.u32('width'), cdr.string('encoding'),
            cdr.u8('is_bigendian'), cdr.u32('step'), cdr.octets('data'))


def _compressed(cdr):
    return cdr.header(), cdr.string('format'), cdr.octets('data')


def image_from_cdr(data):
    """
    Read a serialised ``sensor_msgs/Image`` without rclpy's conversion to Python.

    A subscription taking raw bytes hands them over in one copy; a message is deserialised
    into C, then copied into Python. Little-endian CDR is read in place, any other
    encapsulation by the middleware's deserialiser. Bytes that do not parse become a
    :class:`MessageError` here, where the middleware would drop them with a line on stderr.

    :param data: the serialised message (``bytes``, as ``take_message`` gives them raw)
    :returns: an :class:`ImageView`: the fields :func:`image_to_rgb` reads, ``header`` a
        ``std_msgs/Header`` and ``data`` a ``memoryview`` of ``data``
    :raises MessageError: for bytes that are not a whole ``sensor_msgs/Image``
    """
    return _from_cdr(data, Image, ImageView, _image)


def compressed_from_cdr(data):
    """
    Read a serialised ``sensor_msgs/CompressedImage`` without rclpy's conversion to Python.

    :param data: the serialised message
    :returns: a :class:`CompressedView` (``header``, ``format``, and ``data`` a ``memoryview``)
    :raises MessageError: for bytes that are not a whole ``sensor_msgs/CompressedImage``
    """
    return _from_cdr(data, CompressedImage, CompressedView, _compressed)


def cdr_stamp(data):
    """
    Read the stamp of a serialised message that starts with a ``std_msgs/Header``.

    :param data: the serialised message
    :returns: the stamp in seconds, or ``None`` when ``data`` is too short to hold it
    """
    if len(data) < 12:
        return None
    # the encapsulation's low bit is its byte order; the header comes first in every encoding
    sec, nanosec = struct.unpack_from('<iI' if data[1] & 1 else '>iI', data, 4)
    return sec + nanosec * 1e-9


def stamp_to_seconds(stamp):
    """
    Convert a ``builtin_interfaces/Time``.

    :param stamp: the time message
    :returns: seconds as a float
    """
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(seconds):
    """
    Convert seconds to a ``builtin_interfaces/Time``.

    :param seconds: non-negative seconds
    :returns: the time message
    """
    nanos = int(round(seconds * 1e9))
    return Time(sec=nanos // 1_000_000_000, nanosec=nanos % 1_000_000_000)


def _check_size(height, width, max_side):
    if height < 1 or width < 1:
        raise MessageError(f'zero-size image {width}x{height}')
    if height > max_side or width > max_side:
        raise MessageError(f'image {width}x{height} exceeds the {max_side}-pixel limit '
                           '(parameter max_image_side)')


def image_to_rgb(msg, max_side=8192):
    """
    Convert a ``sensor_msgs/Image`` to RGB, honouring ``step``.

    :param msg: the image message (bgr8, rgb8, bgra8, rgba8 or mono8)
    :param max_side: the largest width or height accepted
    :returns: ``[H, W, 3]`` uint8 RGB (a copy)
    :raises MessageError: for an unsupported encoding, a bad size or step, or short data
    """
    if msg.encoding not in ENCODINGS:
        raise MessageError(f'unsupported encoding {msg.encoding!r} (supported: '
                           f'{", ".join(ENCODINGS)})')
    channels, code = ENCODINGS[msg.encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    _check_size(height, width, max_side)
    if step < width * channels:
        raise MessageError(f'step {step} is less than width {width} x {channels} channels')
    data = msg.data
    if len(data) != step * height:
        raise MessageError(f'data has {len(data)} bytes, step x height = {step * height}')
    try:
        view = memoryview(data)  # rclpy's array.array('B'): read in place, no copy
    except TypeError:  # a list of ints
        view = bytes(data)
    buffer = np.frombuffer(view, dtype=np.uint8)
    pixels = buffer.reshape(height, step)[:, :width * channels].reshape(height, width, channels)
    if code is None:
        return pixels.copy()
    return cv2.cvtColor(pixels if channels > 1 else pixels[..., 0], code)


def _encoded_size(data):
    """
    Read width and height from a PNG or JPEG header without decoding.

    :param data: the compressed bytes
    :returns: ``(height, width)``, or ``None`` when the header is not recognised
    """
    if data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) >= 24:
        width, height = struct.unpack('>II', data[16:24])
        return height, width
    if data[:2] == b'\xff\xd8':
        i = 2
        while i + 9 <= len(data):
            if data[i] != 0xFF:
                return None
            marker = data[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            length = struct.unpack('>H', data[i + 2:i + 4])[0]
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                height, width = struct.unpack('>HH', data[i + 5:i + 9])
                return height, width
            i += 2 + length
    return None


def compressed_to_rgb(msg, max_side=8192):
    """
    Decode a ``sensor_msgs/CompressedImage`` (JPEG or PNG) to RGB.

    :param msg: the compressed image message
    :param max_side: the largest width or height accepted, checked before decoding
    :returns: ``[H, W, 3]`` uint8 RGB
    :raises MessageError: for an unknown or corrupt payload, or an oversized image
    """
    return decode_compressed(msg, max_side)[0]


def decode_compressed(msg, max_side=8192, min_size=None):
    """
    Decode a ``sensor_msgs/CompressedImage`` to RGB, reduced where it stays large enough.

    A JPEG at least 2, 4 or 8 times ``min_size`` in both sides is decoded at that fraction
    of its size by libjpeg's DCT scaling, the largest such: the entropy decoding is the same,
    the rest of the work shrinks (a 1920x1080 frame about 40% faster at half size). Each
    output pixel then averages a block of the source, as an area resize does. PNG is always
    decoded whole.

    :param msg: the compressed image message
    :param max_side: the largest width or height accepted, checked before decoding
    :param min_size: ``(height, width)`` the image is needed at, at least (``None``: whole)
    :returns: ``(rgb, size)``: ``[h, w, 3]`` uint8 RGB, and the encoded image's
        ``(height, width)``, whose pixels boxes are given in
    :raises MessageError: for an unknown or corrupt payload, or an oversized image
    """
    data = bytes(msg.data)
    size = _encoded_size(data)
    if size is None:
        raise MessageError(f'payload of {len(data)} bytes (format {msg.format!r}) is neither '
                           'PNG nor JPEG')
    _check_size(size[0], size[1], max_side)
    factor, rgb_flag, bgr_flag = 1, IMREAD_RGB, cv2.IMREAD_COLOR
    if min_size is not None and data[:2] == b'\xff\xd8':
        for scale, reduction, reduced_bgr in REDUCED:
            if size[0] >= scale * min_size[0] and size[1] >= scale * min_size[1]:
                factor, bgr_flag = scale, reduced_bgr
                rgb_flag = None if IMREAD_RGB is None else reduction | IMREAD_RGB
                break
    flags = rgb_flag if rgb_flag is not None else bgr_flag
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise MessageError(f'corrupt {msg.format or "compressed"} payload ({len(data)} bytes)')
    if image.shape[:2] != (-(-size[0] // factor), -(-size[1] // factor)):
        size = size[::-1]  # turned upright by its EXIF orientation: so are the boxes
    return (image if rgb_flag is not None else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)), size


def rgb_to_image(rgb, header):
    """
    Wrap an RGB array as a ``bgr8`` ``sensor_msgs/Image``.

    :param rgb: ``[H, W, 3]`` uint8 RGB
    :param header: the ``std_msgs/Header`` to carry
    :returns: the image message
    """
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    return Image(header=header, height=bgr.shape[0], width=bgr.shape[1], encoding='bgr8',
                 is_bigendian=0, step=bgr.shape[1] * 3, data=bgr.tobytes())


def table_to_cloud(table, header):
    """
    Pack a table as a ``sensor_msgs/PointCloud2`` (one point per row).

    :param table: a structured array of :data:`INTENT_DTYPE`
    :param header: the ``std_msgs/Header`` (the source image's)
    :returns: the cloud message
    :raises ValueError: when the table has another dtype
    """
    if table.dtype != INTENT_DTYPE:
        raise ValueError(f'table dtype {table.dtype} is not INTENT_DTYPE')
    return PointCloud2(header=header, height=1, width=len(table), fields=list(INTENT_FIELDS),
                       is_bigendian=False, point_step=INTENT_DTYPE.itemsize,
                       row_step=INTENT_DTYPE.itemsize * len(table), data=table.tobytes(),
                       is_dense=False)


@functools.lru_cache(maxsize=16)
def _cloud_layout(frame_id):
    # An empty intent cloud serialised by the middleware, cut where a frame's values go:
    # [encapsulation][stamp sec, nanosec][frame_id, height][width][fields ... point_step]
    # [row_step][data length][data][is_dense]. None when the layout is not the expected one.
    empty = serialize_message(table_to_cloud(schema.intent_table(0), Header(frame_id=frame_id)))
    width_at = (16 + len(frame_id.encode('utf-8')) + 1 + 3) // 4 * 4 + 4
    if (empty[:2] != b'\x00\x01' or empty[width_at - 4:width_at] != struct.pack('<I', 1) or
            empty[-9:] != b'\x00' * 9):
        return None  # not little-endian CDR as measured (another middleware or host)
    return empty[:4], empty[12:width_at], empty[width_at + 4:-9]


def table_to_cdr(table, header):
    """
    Serialise a table as the CDR of :func:`table_to_cloud`'s message, without building it.

    Publishing these bytes is what publishing the message does after its conversion from
    Python; the node saves that conversion, which is slow right after the network has run.
    The constant parts come from the middleware's own serialisation of an empty cloud.

    :param table: a structured array of :data:`INTENT_DTYPE`
    :param header: the ``std_msgs/Header`` (the source image's)
    :returns: the serialised ``sensor_msgs/PointCloud2``, for ``Publisher.publish``
    :raises ValueError: when the table has another dtype
    """
    if table.dtype != INTENT_DTYPE:
        raise ValueError(f'table dtype {table.dtype} is not INTENT_DTYPE')
    layout = _cloud_layout(header.frame_id)
    if layout is None:
        return serialize_message(table_to_cloud(table, header))
    encapsulation, frame, fields = layout
    data = table.tobytes()
    return b''.join((encapsulation, struct.pack('<iI', header.stamp.sec, header.stamp.nanosec),
                     frame, struct.pack('<I', len(table)), fields,
                     struct.pack('<II', len(data), len(data)), data, b'\x00'))


def cloud_to_table(msg):
    """
    Unpack an ``/pedestrians/intent`` cloud (what a planner does).

    :param msg: the ``sensor_msgs/PointCloud2``
    :returns: a structured array of :data:`INTENT_DTYPE`
    :raises MessageError: when the fields or sizes differ from the schema
    """
    fields = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    want = [(f.name, f.offset, f.datatype, f.count) for f in INTENT_FIELDS]
    if fields != want or msg.point_step != INTENT_DTYPE.itemsize or msg.is_bigendian:
        raise MessageError(f'cloud fields {fields} differ from the intent schema')
    count = msg.width * msg.height
    if len(msg.data) != count * msg.point_step:
        raise MessageError(f'cloud has {len(msg.data)} bytes for {count} points')
    return np.frombuffer(bytes(msg.data), dtype=INTENT_DTYPE).copy()


def make_header(stamp_seconds, frame_id):
    """
    Build a ``std_msgs/Header``.

    :param stamp_seconds: the stamp in seconds
    :param frame_id: the frame id
    :returns: the header
    """
    return Header(stamp=seconds_to_stamp(stamp_seconds), frame_id=frame_id)
