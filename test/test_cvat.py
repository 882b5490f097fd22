"""CVAT 1.1 reading and writing."""

import re

from conftest import shared_file
import numpy as np
from pedmtl_ros.data.cvat import cvat_xml, CvatVideo, map_values, read_cvat, Track
from pedmtl_ros.errors import InputError
import pytest

SMALL = """<annotations><version>1.1</version><meta><task><name>video_0009</name><size>5</size>
<original_size><width>1920</width><height>1080</height></original_size></task></meta>
<track label="pedestrian">
<box frame="2" keyframe="1" occluded="0" outside="0" xtl="1" ytl="2" xbr="11" ybr="32">
<attribute name="id">1_1_1</attribute><attribute name="action">walking</attribute></box>
<box frame="1" keyframe="0" occluded="1" outside="0" xtl="0" ytl="2" xbr="10" ybr="30">
<attribute name="id">1_1_1</attribute><attribute name="action">standing</attribute></box>
<box frame="3" keyframe="0" occluded="0" outside="1" xtl="0" ytl="2" xbr="10" ybr="30">
<attribute name="id">1_1_1</attribute><attribute name="action">standing</attribute></box>
</track></annotations>"""


def test_read_cvat_sorts_frames_and_skips_outside(tmp_path):
    path = tmp_path / 'a.xml'
    path.write_text(SMALL)
    video = read_cvat(path)
    assert (video.name, video.num_frames, video.width, video.height) == \
        ('video_0009', 5, 1920, 1080)
    track, = video.tracks
    assert track.object_id == '1_1_1' and track.frames.tolist() == [1, 2]
    assert track.boxes.tolist() == [[0, 2, 10, 30], [1, 2, 11, 32]]
    assert track.occluded.tolist() == [1, 0] and track.keyframe.tolist() == [0, 1]
    assert track.attributes['action'] == ['standing', 'walking']


def test_cvat_xml_round_trip(tmp_path):
    track = Track('vehicle', '1_2_3v', np.array([4, 5]), np.array([[1., 2, 3, 4], [2, 3, 4, 5]]),
                  np.array([0, 1], np.int8), np.array([1, 1], np.int8), {'type': ['car', 'bus']})
    path = tmp_path / 'b.xml'
    path.write_text(cvat_xml(CvatVideo('video_0002', 9, 640, 360, [track])))
    back = read_cvat(path).tracks[0]
    assert back.frames.tolist() == [4, 5] and back.attributes == {'type': ['car', 'bus']}
    np.testing.assert_allclose(back.boxes, track.boxes)


@pytest.mark.parametrize('edit,message', [
    (lambda s: s[:len(s) // 2], 'malformed XML'),
    (lambda s: s.replace('xtl="1"', 'xtl="one"'), 'is not a number'),
    (lambda s: s.replace('<size>5</size>', ''), 'missing meta/task/size'),
    (lambda s: s.replace('xbr="11"', 'xbr="-5"'), 'xbr<xtl'),
    (lambda s: s.replace('xtl="1"', 'xtl="inf"'), 'not finite'),
    # found by the fuzz campaign: a 20-digit frame number was cast to int64 silently
    (lambda s: s.replace('frame="2"', 'frame="99999999999999999999"'), 'outside'),
    (lambda s: s.replace('frame="2"', 'frame="-3"'), 'outside'),
])
def test_read_cvat_rejects_bad_files(tmp_path, edit, message):
    path = tmp_path / 'bad.xml'
    path.write_text(edit(SMALL))
    with pytest.raises(InputError, match=message) as info:
        read_cvat(path)
    assert str(info.value).startswith(str(path)) and '\n' not in str(info.value)


def test_map_values_names_unknown_value(tmp_path):
    path = tmp_path / 'a.xml'
    path.write_text(SMALL.replace('>walking<', '>skipping<'))
    track = read_cvat(path).tracks[0]
    with pytest.raises(InputError, match="frame 2: unknown action value 'skipping'"):
        map_values(path, track, 'action', {'standing': 0, 'walking': 1})


def test_read_cvat_counts_shared_jaad_boxes():
    path = shared_file('data', 'jaad', 'annotations', 'video_0001.xml')
    text = path.read_text()
    boxes = re.findall(r'<box [^>]*>', text)
    inside = [b for b in boxes if 'outside="1"' not in b]
    video = read_cvat(path)
    assert sum(len(t.frames) for t in video.tracks) == len(inside)
    assert len(video.tracks) == len(re.findall(r'<track ', text))
    assert video.num_frames == int(re.search(r'<size>(\d+)</size>', text).group(1))
