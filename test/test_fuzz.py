"""Fuzzing (hypothesis): converters, readers and the bag reader fail only with one-line errors."""

import os

import cv2
from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
from pedmtl_ros.data import pie
from pedmtl_ros.data.bags import read_bag, write_frames_bag
from pedmtl_ros.data.cvat import read_cvat
from pedmtl_ros.errors import InputError, MessageError
from pedmtl_ros.ros.conversions import (cdr_stamp, compressed_from_cdr, compressed_to_rgb,
                                        ENCODINGS, image_from_cdr, image_to_rgb)
import pytest
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

# 150 cases per target in `make test`; PEDMTL_FUZZ_EXAMPLES=N runs a longer campaign
FUZZ = settings(max_examples=int(os.environ.get('PEDMTL_FUZZ_EXAMPLES', '150')), deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
ENCODING = st.sampled_from(list(ENCODINGS) + ['16UC1', 'yuv422', '', 'BGR8', 'rgb8\x00'])


@FUZZ
@given(encoding=ENCODING, height=st.integers(0, 40), width=st.integers(0, 40),
       step=st.integers(0, 200), extra=st.integers(-50, 50), bigendian=st.integers(0, 1))
def test_fuzz_image_to_rgb(encoding, height, width, step, extra, bigendian):
    data = bytes(max(step * height + extra, 0))
    msg = Image(height=height, width=width, encoding=encoding, step=step, data=data,
                is_bigendian=bigendian)
    try:
        rgb = image_to_rgb(msg, max_side=32)
    except MessageError as exc:
        assert str(exc) and '\n' not in str(exc)
        return
    assert rgb.shape == (height, width, 3) and rgb.dtype == np.uint8


@FUZZ
@given(payload=st.binary(max_size=400), fmt=st.sampled_from(['jpeg', 'png', '', 'rgb8']))
def test_fuzz_compressed_random_bytes(payload, fmt):
    with pytest.raises(MessageError):
        compressed_to_rgb(CompressedImage(format=fmt, data=payload))


_PIXELS = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)
_JPEG = cv2.imencode('.jpg', _PIXELS)[1].tobytes()


@FUZZ
@given(cut=st.integers(0, len(_JPEG)), flips=st.lists(st.integers(0, len(_JPEG) - 1),
                                                      max_size=8))
def test_fuzz_compressed_damaged_jpeg(cut, flips):
    data = bytearray(_JPEG[:cut])
    for i in flips:
        if i < len(data):
            data[i] ^= 0xFF
    try:
        rgb = compressed_to_rgb(CompressedImage(format='jpeg', data=bytes(data)), max_side=64)
    except MessageError as exc:
        assert '\n' not in str(exc)
        return
    assert rgb.ndim == 3 and rgb.shape[2] == 3


_IMAGE_CDR = serialize_message(Image(header=Header(frame_id='cam'), height=4, width=3,
                                     encoding='rgb8', step=9, data=bytes(range(36))))
_JPEG_CDR = serialize_message(CompressedImage(header=Header(frame_id='cam'), format='jpeg',
                                              data=_JPEG))


@FUZZ
@given(which=st.integers(0, 1), cut=st.integers(0, len(_JPEG_CDR)),
       flips=st.lists(st.tuples(st.integers(0, len(_JPEG_CDR) - 1), st.integers(1, 255)),
                      max_size=8))
def test_fuzz_from_cdr_damaged_bytes(which, cut, flips):
    # what a raw subscription could take from a faulty publisher: the node reads, then converts
    read, convert, data = ((image_from_cdr, image_to_rgb, _IMAGE_CDR) if which == 0 else
                           (compressed_from_cdr, compressed_to_rgb, _JPEG_CDR))
    data = bytearray(data[:cut])
    for i, mask in flips:
        if i < len(data):
            data[i] ^= mask
    assert (cdr_stamp(bytes(data)) is None) == (len(data) < 12)
    try:
        rgb = convert(read(bytes(data)), max_side=64)
    except MessageError as exc:
        assert str(exc) and '\n' not in str(exc)
        return
    assert rgb.ndim == 3 and rgb.shape[2] == 3


_CVAT = ('<annotations><version>1.1</version><meta><task><name>v</name><size>9</size>'
         '<original_size><width>1920</width><height>1080</height></original_size></task>'
         '</meta><track label="pedestrian"><box frame="1" keyframe="1" occluded="0" '
         'outside="0" xtl="1" ytl="2" xbr="30" ybr="90"><attribute name="id">1_1_1</attribute>'
         '<attribute name="action">walking</attribute><attribute name="look">looking'
         '</attribute><attribute name="gesture">__undefined__</attribute><attribute '
         'name="cross">crossing</attribute><attribute name="occlusion">none</attribute>'
         '</box></track></annotations>')
_ATTR = ('<ped_attributes><pedestrian id="1_1_1" intention_prob="0.7" crossing="1" '
         'crossing_point="9" critical_point="8" exp_start_point="1" num_lanes="2" age="adult" '
         'gender="male" intersection="T" signalized="n/a" traffic_direction="TW" />'
         '</ped_attributes>')


def _mutate(text, data):
    choice = data.draw(st.sampled_from(['truncate', 'drop', 'number', 'huge', 'garbage']))
    if choice == 'truncate':
        return text[:data.draw(st.integers(0, len(text)))]
    if choice == 'drop':
        names = sorted({w.split('=')[0] for w in text.split() if '="' in w})
        name = data.draw(st.sampled_from(names))
        start = text.find(f' {name}="')
        end = text.find('"', start + len(name) + 3)
        return text if start < 0 or end < 0 else text[:start] + text[end + 1:]
    if choice in ('number', 'huge'):
        value = data.draw(st.sampled_from(['abc', 'nan', 'inf', '-1e309', '', '1' * 400,
                                           '99999999999999999999']))
        key = data.draw(st.sampled_from(['xtl', 'frame', 'critical_point', 'intention_prob',
                                         'exp_start_point', 'ybr']))
        start = text.find(f'{key}="')
        end = text.find('"', start + len(key) + 2)
        return text if start < 0 else text[:start] + f'{key}="{value}"' + text[end + 1:]
    pos = data.draw(st.integers(0, len(text)))
    return text[:pos] + data.draw(st.text(max_size=20)) + text[pos:]


@FUZZ
@pytest.mark.filterwarnings('error::RuntimeWarning')  # a silent bad cast is a failure too
@given(data=st.data())
def test_fuzz_annotation_readers(tmp_path, data):
    annt, attrs = tmp_path / 'v_annt.xml', tmp_path / 'v_attributes.xml'
    annt.write_text(_mutate(_CVAT, data), encoding='utf-8')
    attrs.write_text(_mutate(_ATTR, data), encoding='utf-8')
    for reader, path in ((pie.read_annotations, annt), (read_cvat, annt),
                         (pie.read_attributes, attrs)):
        try:
            reader(path)
        except InputError as exc:
            assert str(exc).startswith(str(path)) and '\n' not in str(exc)


@pytest.fixture(scope='module')
def bag_bytes(tmp_path_factory):
    out = tmp_path_factory.mktemp('fuzzbag') / 'b'
    write_frames_bag(out, [np.zeros((36, 64, 3), np.uint8)] * 3, progress=False)
    return (out / 'b.mcap').read_bytes(), (out / 'metadata.yaml').read_text()


@FUZZ
@pytest.mark.filterwarnings('error::RuntimeWarning')
@given(cut=st.integers(0, 10**6), flips=st.lists(st.integers(0, 10**6), max_size=6),
       lie=st.booleans())
def test_fuzz_bag_reader(tmp_path, bag_bytes, cut, flips, lie):
    mcap, metadata = bag_bytes
    data = bytearray(mcap[:cut % (len(mcap) + 1)])
    for i in flips:
        if data:
            data[i % len(data)] ^= 0x5A
    bag = tmp_path / 'bag'
    bag.mkdir(exist_ok=True)
    (bag / 'b.mcap').write_bytes(bytes(data))
    (bag / 'metadata.yaml').write_text(metadata.replace('message_count: 3', 'message_count: 99')
                                       if lie else metadata)
    try:
        messages = read_bag(bag)
    except InputError as exc:
        assert '\n' not in str(exc)
        return
    assert len(messages) <= 9
