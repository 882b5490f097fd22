"""Image and intent-table conversions (pure functions on message objects)."""

from types import SimpleNamespace

import cv2
import numpy as np
from pedmtl_ros.errors import MessageError
from pedmtl_ros.ros import conversions
from pedmtl_ros.ros.conversions import (cdr_stamp, cloud_to_table, compressed_from_cdr,
                                        compressed_to_rgb, decode_compressed, image_from_cdr,
                                        image_to_rgb, make_header, rgb_to_image,
                                        seconds_to_stamp, stamp_to_seconds, table_to_cdr,
                                        table_to_cloud)
from pedmtl_ros.schema import INTENT_DTYPE, intent_table
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CompressedImage, Image, PointCloud2
from std_msgs.msg import Header


def _rgb(h=5, w=7):
    return np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _image(pixels, encoding, pad=0):
    h, w = pixels.shape[:2]
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    rows = np.zeros((h, w * channels + pad), np.uint8)
    rows[:, :w * channels] = pixels.reshape(h, -1)
    return Image(height=h, width=w, encoding=encoding, step=w * channels + pad,
                 data=rows.tobytes())


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'rgba8', 'bgra8'])
@pytest.mark.parametrize('pad', [0, 3])
def test_image_to_rgb_colour_encodings_honour_step(encoding, pad):
    rgb = _rgb()
    alpha = np.full(rgb.shape[:2] + (1,), 200, np.uint8)
    pixels = {'rgb8': rgb, 'bgr8': rgb[..., ::-1], 'rgba8': np.concatenate([rgb, alpha], 2),
              'bgra8': np.concatenate([rgb[..., ::-1], alpha], 2)}[encoding]
    np.testing.assert_array_equal(image_to_rgb(_image(pixels, encoding, pad)), rgb)


@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8'])
def test_image_to_rgb_result_does_not_alias_the_message(encoding):
    rgb = _rgb()
    msg = _image(rgb if encoding == 'rgb8' else rgb[..., ::-1], encoding)
    out = image_to_rgb(msg)
    msg.data[0] = (int(msg.data[0]) + 1) % 256  # rclpy's data is read in place
    np.testing.assert_array_equal(out, rgb)


def test_image_to_rgb_accepts_data_without_a_buffer():
    msg = _image(_rgb(), 'rgb8')
    # a message-like object whose data is a plain list, as some bridges hand over
    plain = SimpleNamespace(height=msg.height, width=msg.width, encoding='rgb8',
                            step=msg.step, data=list(msg.data))
    np.testing.assert_array_equal(image_to_rgb(plain), _rgb())


def test_image_to_rgb_mono8():
    grey = _rgb()[..., 0]
    out = image_to_rgb(_image(grey, 'mono8', pad=1))
    assert out.shape == (5, 7, 3)
    np.testing.assert_array_equal(out[..., 2], grey)


@pytest.mark.parametrize('change,message', [
    ({'encoding': '16UC1'}, 'unsupported encoding'),
    ({'step': 10}, 'step 10 is less than width 7'),
    ({'height': 6}, 'data has 105 bytes, step x height = 126'),
    ({'height': 0, 'width': 0}, 'zero-size image'),
    ({'width': 9000, 'step': 27000}, 'exceeds the 8192-pixel limit'),
])
def test_image_to_rgb_rejects_bad_messages(change, message):
    msg = _image(_rgb(), 'rgb8')
    for key, value in change.items():
        setattr(msg, key, value)
    with pytest.raises(MessageError, match=message) as info:
        image_to_rgb(msg)
    assert '\n' not in str(info.value)


@pytest.mark.parametrize('rgb_flag', [True, False])
@pytest.mark.parametrize('ext', ['.png', '.jpg'])
def test_compressed_to_rgb_decodes_png_and_jpeg(ext, rgb_flag, monkeypatch):
    if not rgb_flag:  # an OpenCV without IMREAD_COLOR_RGB: decoded BGR, then converted
        monkeypatch.setattr(conversions, 'IMREAD_RGB', None)
    elif conversions.IMREAD_RGB is None:
        pytest.skip('this OpenCV has no IMREAD_COLOR_RGB')
    rgb = np.zeros((16, 24, 3), np.uint8)
    rgb[:, :12] = (255, 0, 0)
    ok, data = cv2.imencode(ext, rgb[..., ::-1])
    out = compressed_to_rgb(CompressedImage(format=ext[1:], data=data.tobytes()))
    assert out.shape == (16, 24, 3)
    assert abs(int(out[8, 4, 0]) - 255) < 8 and int(out[8, 20, 0]) < 8


@pytest.mark.parametrize('rgb_flag', [True, False])
def test_decode_compressed_reduces_a_large_jpeg_as_far_as_it_covers_min_size(rgb_flag,
                                                                             monkeypatch):
    if not rgb_flag:
        monkeypatch.setattr(conversions, 'IMREAD_RGB', None)
    elif conversions.IMREAD_RGB is None:
        pytest.skip('this OpenCV has no IMREAD_COLOR_RGB')
    # a smooth picture 8x the smallest size asked below
    y, x = np.mgrid[0:64, 0:96]
    rgb = np.stack([x * 255 // 95, y * 255 // 63, (x + y) * 255 // 158], -1).astype(np.uint8)
    jpeg = CompressedImage(format='jpeg', data=cv2.imencode('.jpg', rgb[..., ::-1])[1].tobytes())
    png = CompressedImage(format='png', data=cv2.imencode('.png', rgb[..., ::-1])[1].tobytes())
    whole, size = decode_compressed(jpeg)
    assert whole.shape == (64, 96, 3) and size == (64, 96)
    # the largest of 1/2, 1/4, 1/8 that keeps both sides at least min_size
    for min_size, shape in [((8, 12), (8, 12)), ((9, 12), (16, 24)), ((16, 13), (16, 24)),
                            ((32, 48), (32, 48)), ((33, 48), (64, 96)), ((64, 96), (64, 96))]:
        out, size = decode_compressed(jpeg, min_size=min_size)
        assert out.shape[:2] == shape and size == (64, 96), min_size
        # each pixel the mean of its block, as an area resize of the whole decode gives
        area = cv2.resize(whole, shape[::-1], interpolation=cv2.INTER_AREA).astype(int)
        assert np.abs(out.astype(int) - area).mean() < 3, min_size
    assert decode_compressed(png, min_size=(8, 12))[0].shape == (64, 96, 3)  # PNG: whole
    np.testing.assert_array_equal(decode_compressed(png)[0], rgb)
    assert compressed_to_rgb(jpeg).shape == (64, 96, 3)


def test_decode_compressed_gives_an_exif_turned_jpeg_its_turned_size():
    import struct
    rgb = np.zeros((64, 96, 3), np.uint8)
    rgb[:, :48] = 255
    jpeg = cv2.imencode('.jpg', rgb)[1].tobytes()
    # an APP1 segment whose one EXIF tag says: rotate 90 degrees to show it upright
    tiff = b'MM\x00\x2a\x00\x00\x00\x08' + struct.pack('>HHHIHHI', 1, 0x0112, 3, 1, 6, 0, 0)
    app1 = b'Exif\x00\x00' + tiff
    data = jpeg[:2] + b'\xff\xe1' + struct.pack('>H', len(app1) + 2) + app1 + jpeg[2:]
    msg = CompressedImage(format='jpeg', data=data)
    whole, size = decode_compressed(msg)
    assert whole.shape[:2] == size == (96, 64)  # as OpenCV turns it, so its boxes
    quarter, size = decode_compressed(msg, min_size=(16, 24))
    assert quarter.shape[:2] == (24, 16) and size == (96, 64)


def test_compressed_to_rgb_rejects_corrupt_and_huge():
    ok, data = cv2.imencode('.jpg', _rgb(32, 32))
    with pytest.raises(MessageError, match='neither PNG nor JPEG'):
        compressed_to_rgb(CompressedImage(format='jpeg', data=b'hello world'))
    jpeg = data.tobytes()
    sof = jpeg.index(b'\xff\xc0')
    header_only = jpeg[:sof + 2 + int.from_bytes(jpeg[sof + 2:sof + 4], 'big')]
    with pytest.raises(MessageError, match='corrupt jpeg payload'):
        compressed_to_rgb(CompressedImage(format='jpeg', data=header_only))
    png = bytearray(cv2.imencode('.png', _rgb(4, 4))[1].tobytes())
    png[16:24] = (100000).to_bytes(4, 'big') + (100000).to_bytes(4, 'big')  # a lying header
    with pytest.raises(MessageError, match='exceeds the 8192-pixel limit'):
        compressed_to_rgb(CompressedImage(format='png', data=bytes(png)))


def test_rgb_to_image_round_trip():
    rgb = _rgb()
    msg = rgb_to_image(rgb, make_header(1.5, 'cam'))
    assert msg.encoding == 'bgr8' and msg.header.frame_id == 'cam'
    np.testing.assert_array_equal(image_to_rgb(msg), rgb)


def test_intent_table_cloud_round_trip():
    table = intent_table(3)
    table['u_min'] = [1, 2, 3]
    table['p_cross'][1] = 0.75
    table['intent'][1] = 1
    table['track_id'] = [7, 8, 9]
    cloud = table_to_cloud(table, make_header(2.0, 'cam'))
    assert (cloud.point_step, cloud.width, cloud.height) == (44, 3, 1)
    back = cloud_to_table(cloud)
    for name in INTENT_DTYPE.names:
        np.testing.assert_array_equal(back[name], table[name])
    assert np.isnan(back['x']).all() and back['intent'].tolist() == [255, 1, 255]
    # a planner with only numpy reads the same table
    raw = np.frombuffer(bytes(cloud.data), dtype=INTENT_DTYPE)
    assert raw['track_id'].tolist() == [7, 8, 9]


def test_intent_table_empty_cloud():
    cloud = table_to_cloud(intent_table(0), make_header(0.0, 'cam'))
    assert cloud.width == 0 and len(cloud.data) == 0
    assert len(cloud_to_table(cloud)) == 0


def test_cloud_to_table_rejects_other_schema():
    cloud = table_to_cloud(intent_table(1), make_header(0.0, 'cam'))
    cloud.fields = cloud.fields[:-1]
    with pytest.raises(MessageError, match='differ from the intent schema'):
        cloud_to_table(cloud)


def test_stamp_conversions_round_trip():
    stamp = seconds_to_stamp(12.345678901)
    assert (stamp.sec, stamp.nanosec) == (12, 345678901)
    assert stamp_to_seconds(stamp) == pytest.approx(12.345678901)


@pytest.mark.parametrize('frame_id', ['', 'c', 'cam', 'camera', 'kamera_ü', 'x' * 37])
@pytest.mark.parametrize('rows', [0, 1, 3])
def test_table_to_cdr_is_the_serialised_cloud(frame_id, rows):
    # every length of frame id modulo 4 (CDR alignment), a multi-byte character, empty tables
    table = intent_table(rows)
    table['u_min'] = np.arange(rows) * 1.5 + 0.25
    table['p_cross'][:1] = 0.75
    table['track_id'] = np.arange(rows) + 7
    header = make_header(1234.5678 + rows, frame_id)
    cloud = deserialize_message(table_to_cdr(table, header), PointCloud2)
    assert cloud == table_to_cloud(table, header)
    out = cloud_to_table(cloud)
    for name in INTENT_DTYPE.names:  # NaN-aware, unlike == on the whole structured array
        np.testing.assert_array_equal(out[name], table[name])


def test_table_to_cdr_rejects_other_dtypes():
    with pytest.raises(ValueError, match='is not INTENT_DTYPE'):
        table_to_cdr(np.zeros(2, np.float32), make_header(1.0, 'camera'))


@pytest.mark.parametrize('frame_id', ['', 'c', 'cam', 'camera', 'kamera_ü'])
@pytest.mark.parametrize('encoding', ['rgb8', 'bgr8', 'mono8'])
@pytest.mark.parametrize('pad', [0, 1])
def test_image_from_cdr_reads_the_serialised_image(frame_id, encoding, pad):
    # frame ids and encodings of every length modulo 4 (CDR alignment), a padded step
    pixels = _rgb(3, 5)[..., 0] if encoding == 'mono8' else _rgb(3, 5)
    msg = _image(pixels, encoding, pad)
    msg.header = Header(stamp=seconds_to_stamp(1234.5678), frame_id=frame_id)
    msg.is_bigendian = 1
    view = image_from_cdr(serialize_message(msg))
    assert view.header == msg.header
    assert (view.height, view.width, view.encoding, view.is_bigendian, view.step) == (
        msg.height, msg.width, msg.encoding, msg.is_bigendian, msg.step)
    assert isinstance(view.data, memoryview) and bytes(view.data) == bytes(msg.data)
    np.testing.assert_array_equal(image_to_rgb(view), image_to_rgb(msg))


def test_image_from_cdr_reads_a_negative_stamp_and_the_stamp_alone():
    msg = _image(_rgb(2, 2), 'rgb8')
    msg.header.stamp.sec, msg.header.stamp.nanosec = -3, 250_000_000
    data = serialize_message(msg)
    assert image_from_cdr(data).header.stamp == msg.header.stamp
    assert cdr_stamp(data) == pytest.approx(-2.75)
    assert cdr_stamp(data[:11]) is None


@pytest.mark.parametrize('frame_id', ['', 'cam', 'camera'])
def test_compressed_from_cdr_reads_the_serialised_image(frame_id):
    data = cv2.imencode('.png', _rgb())[1].tobytes()
    msg = CompressedImage(header=Header(stamp=seconds_to_stamp(7.5), frame_id=frame_id),
                          format='png', data=data)
    view = compressed_from_cdr(serialize_message(msg))
    assert (view.header, view.format, bytes(view.data)) == (msg.header, 'png', data)
    np.testing.assert_array_equal(compressed_to_rgb(view), compressed_to_rgb(msg))


@pytest.mark.parametrize('read, msg', [
    (image_from_cdr, _image(_rgb(2, 3), 'bgr8')),
    (compressed_from_cdr, CompressedImage(format='jpeg', data=b'\xff\xd8abc'))])
def test_from_cdr_rejects_every_truncation_in_one_line(read, msg):
    msg.header.frame_id = 'cam'
    data = serialize_message(msg)
    read(data)
    for cut in range(len(data)):
        with pytest.raises(MessageError) as info:
            read(data[:cut])
        assert '\n' not in str(info.value) and 'CDR' in str(info.value)


@pytest.mark.parametrize('change, message', [
    (lambda b: b[:12] + b'\xff\xff\xff\x7f' + b[16:], 'frame_id of 2147483647 bytes'),
    (lambda b: b.replace(b'cam\x00', b'cam!'), 'frame_id without its terminating NUL'),
    (lambda b: b.replace(b'cam\x00', b'c\xffm\x00'), 'frame_id not UTF-8'),
    (lambda b: b.replace(b'\x05\x00\x00\x00bgr8\x00', b'\x00\x00\x00\x00bgr8\x00'),
     'encoding without its terminating NUL')])
def test_image_from_cdr_rejects_malformed_fields(change, message):
    msg = _image(_rgb(2, 3), 'bgr8')
    msg.header.frame_id = 'cam'
    with pytest.raises(MessageError, match=message):
        image_from_cdr(change(serialize_message(msg)))


def test_image_from_cdr_leaves_other_encapsulations_to_the_middleware(monkeypatch):
    msg = _image(_rgb(2, 3), 'rgb8')
    data = b'\x00\x00' + serialize_message(msg)[2:]  # big-endian CDR's id
    with pytest.raises(MessageError, match='Image CDR not readable'):
        image_from_cdr(data)  # little-endian bytes under a big-endian id
    seen = []
    monkeypatch.setattr(conversions, 'deserialize_message',
                        lambda raw, kind: seen.append((raw, kind)) or msg)
    view = image_from_cdr(data)
    assert seen == [(data, Image)] and bytes(view.data) == bytes(msg.data)
