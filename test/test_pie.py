"""PIE layout reading and the intention protocol."""

import re

from conftest import shared_file
import numpy as np
from pedmtl_ros.data import pie
from pedmtl_ros.data.cvat import cvat_xml, CvatVideo, Track
from pedmtl_ros.errors import InputError
import pytest


def _shared_root():
    return shared_file('data', 'pie')


def test_pie_attribute_split_counts_on_shared_files():
    root = _shared_root()
    dataset = pie.PieDataset(root)
    for split, sets in pie.SPLITS.items():
        want = want_pos = 0
        for set_id in sets:
            for path in sorted((root / 'annotations_attributes' / set_id).glob('*.xml')):
                text = path.read_text()
                probs = [float(p) for p in re.findall(r'intention_prob="([0-9.]+)"', text)]
                want += len(probs)
                want_pos += sum(p > 0.5 for p in probs)
        peds = [a for s in sets for v in dataset.videos(s)
                for a in dataset.attributes(s, v).values()]
        assert len(peds) == want
        assert sum(a.intends_to_cross for a in peds) == want_pos
    # and the published figures: 880 / 243 / 719 pedestrians, 590 test positives
    counts = {split: sum(len(dataset.attributes(s, v)) for s in sets for v in dataset.videos(s))
              for split, sets in pie.SPLITS.items()}
    assert counts == {'train': 880, 'val': 243, 'test': 719}


def test_pie_read_attributes_fields():
    path = shared_file('data', 'pie', 'annotations_attributes', 'set01',
                       'video_0001_attributes.xml')
    attrs = pie.read_attributes(path)['1_1_7']
    assert attrs.critical_point == 1595 and attrs.exp_start_point == 1568
    assert attrs.crossing_point == 1613 and attrs.crossing == 0
    assert attrs.intention_prob == pytest.approx(0.8666666667)
    assert (attrs.age, attrs.gender, attrs.intersection) == ('adult', 'male', 'T-right')
    assert attrs.num_lanes == 4 and attrs.intends_to_cross


def test_pie_read_attributes_rejects_bad_values(tmp_path):
    path = tmp_path / 'video_0001_attributes.xml'
    good = ('<ped_attributes><pedestrian id="1_1_1" intention_prob="0.5" crossing="0" '
            'crossing_point="10" critical_point="9" exp_start_point="1" num_lanes="2" '
            'age="adult" gender="male" intersection="T" signalized="n/a" '
            'traffic_direction="OW" /></ped_attributes>')
    for edit, message in [(('critical_point="9"', 'critical_point="nine"'), 'not a number'),
                          (('intention_prob="0.5"', 'intention_prob="7"'), 'outside'),
                          (('exp_start_point="1"', 'exp_start_point="99"'), 'after critical'),
                          ((' num_lanes="2"', ''), "lacks attribute 'num_lanes'")]:
        path.write_text(good.replace(*edit))
        with pytest.raises(InputError, match=message):
            pie.read_attributes(path)


def _ped_track(object_id, frames, heights):
    boxes = np.array([[10.0, 100.0, 40.0, 100.0 + h] for h in heights])
    n = len(frames)
    attrs = {'occlusion': ['none'] * n, 'action': ['walking'] * n, 'look': ['looking'] * n,
             'gesture': ['__undefined__'] * n, 'cross': ['not-crossing'] * n}
    return Track('pedestrian', object_id, np.array(frames), boxes, np.zeros(n, np.int8),
                 np.ones(n, np.int8), attrs)


def _tiny_pie(root, set_id='set03'):
    for kind in ('annotations', 'annotations_attributes'):
        (root / kind / set_id).mkdir(parents=True, exist_ok=True)
    tracks = [_ped_track('3_1_1', range(0, 40), [150] * 20 + [100] * 20),
              _ped_track('3_1_2', range(5, 30), [200] * 25)]
    (root / 'annotations' / set_id / 'video_0001_annt.xml').write_text(
        cvat_xml(CvatVideo('video_0001', 40, 1920, 1080, tracks)))
    attributes = [
        pie.PedAttributes('3_1_1', 0.9, 1, 36, 35, 2, 2, 'adult', 'male', 'T', 'n/a', 'TW'),
        pie.PedAttributes('3_1_2', 0.2, -1, -1, 29, 5, 2, 'adult', 'male', 'T', 'n/a', 'TW')]
    (root / 'annotations_attributes' / set_id / 'video_0001_attributes.xml').write_text(
        pie.attributes_xml(attributes))
    return pie.PieDataset(root)


def test_pie_intention_tracks_and_windows(tmp_path):
    dataset = _tiny_pie(tmp_path)
    tracks = dataset.intention_tracks('test')
    assert [(t.ped_id, t.frames[0], t.frames[-1], t.label) for t in tracks] == \
        [('3_1_1', 2, 35, 1), ('3_1_2', 5, 29, 0)]
    rows = pie.windows(tracks, stride=1)
    assert len(rows) == (34 - 15 + 1) + (25 - 15 + 1)
    assert len(pie.windows(tracks, stride=7)) == pie.window_count(34, 7) + \
        pie.window_count(25, 7) == 3 + 2


def test_pie_min_height_measures_height_not_width(tmp_path):
    dataset = _tiny_pie(tmp_path)
    tall = dataset.intention_tracks('test', min_height=120)
    # boxes are 30 px wide: a width check (PIEPredict's) would drop every frame
    assert [len(t.frames) for t in tall] == [18, 25]


def test_pie_balance_keeps_minority_and_is_seeded():
    tracks = [pie.IntentTrack('s', 'v', str(i), np.arange(20), np.zeros((20, 4)), 0.9,
                              int(i < 7)) for i in range(10)]
    a, b = pie.balance(tracks, seed=1), pie.balance(tracks, seed=1)
    assert [t.ped_id for t in a] == [t.ped_id for t in b]
    assert sum(t.label for t in a) == sum(1 - t.label for t in a) == 3


def test_pie_missing_boxes_for_attributed_pedestrian(tmp_path):
    dataset = _tiny_pie(tmp_path)
    path = dataset.annotation_path('set03', 'video_0001')
    path.write_text(path.read_text().replace('3_1_2', '3_1_9'))
    with pytest.raises(InputError, match='3_1_2 has attributes but no boxes'):
        dataset.intention_tracks('test')


def test_pie_read_annotations_maps_codes(tmp_path):
    dataset = _tiny_pie(tmp_path)
    video = dataset.annotations('set03', 'video_0001')
    assert video.tracks[0].codes['look'].tolist() == [1] * 40
    path = dataset.annotation_path('set03', 'video_0001')
    path.write_text(path.read_text().replace('label="pedestrian"', 'label="dragon"', 1))
    with pytest.raises(InputError, match="unknown track label 'dragon'"):
        dataset.annotations('set03', 'video_0001')


def test_pie_vehicle_round_trip(tmp_path):
    path = tmp_path / 'video_0001_obd.xml'
    path.write_text(pie.vehicle_xml([10.0, 12.5], [90.0, 91.0]))
    data = pie.read_vehicle(path)
    assert data['frames'].tolist() == [0, 1]
    assert data['speed'].tolist() == [10.0, 12.5] and data['heading'].tolist() == [90.0, 91.0]


def test_pie_split_names():
    assert pie.set_of('val') == ('set05', 'set06')
    with pytest.raises(ValueError, match='unknown split'):
        pie.set_of('dev')


def test_pie_min_height_scales_with_frame_height(tmp_path):
    dataset = _tiny_pie(tmp_path)
    path = dataset.annotation_path('set03', 'video_0001')
    video = pie.read_annotations(path)
    for track in video.tracks:
        track.boxes = track.boxes / 2  # the same scene at 960x540
    path.write_text(cvat_xml(CvatVideo('video_0001', 40, 960, 540, video.tracks)))
    tall = dataset.intention_tracks('test', min_height=120)  # 60 px at 540 rows
    assert [len(t.frames) for t in tall] == [18, 25]


def test_pie_label_is_intention_above_one_half_and_one_half_is_not(tmp_path):
    # PIEPredict's rule, intention_prob > 0.5, on hand-written attributes (no ../shared)
    path = tmp_path / 'video_0001_attributes.xml'
    rows = ''.join(
        f'<pedestrian id="1_1_{n}" intention_prob="{p}" crossing="0" crossing_point="10" '
        'critical_point="9" exp_start_point="1" num_lanes="2" age="adult" gender="male" '
        'intersection="T" signalized="n/a" traffic_direction="OW" />'
        for n, p in enumerate(('0.5', '0.5000001', '0.4999999', '1', '0'), 1))
    path.write_text(f'<ped_attributes>{rows}</ped_attributes>')
    labels = {ped: a.intends_to_cross for ped, a in pie.read_attributes(path).items()}
    assert labels == {'1_1_1': False, '1_1_2': True, '1_1_3': False, '1_1_4': True,
                      '1_1_5': False}


def test_pie_check_clip_refuses_only_a_clip_shorter_than_its_annotations(tmp_path):
    import cv2
    root = tmp_path / 'pie'
    clip = root / 'PIE_clips' / 'set03' / 'video_0001.mp4'
    clip.parent.mkdir(parents=True)
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*'mp4v'), 30.0, (64, 48))
    for _ in range(12):
        writer.write(np.zeros((48, 64, 3), np.uint8))
    writer.release()
    dataset = pie.PieDataset(root)
    assert dataset.clip_frames('set03', 'video_0001') == 12
    assert dataset.clip_frames('set03', 'video_0002') is None  # no clip: nothing to check
    assert dataset.check_clip('set03', 'video_0001', 12) == 12
    assert dataset.check_clip('set03', 'video_0001', 10) == 12  # longer: the frames are there
    assert dataset.check_clip('set03', 'video_0002', 10) is None
    with pytest.raises(InputError, match=r'the clip has 12 frames, its annotations '
                                         r'\(video_0001_annt.xml\) 13: a truncated download'):
        dataset.check_clip('set03', 'video_0001', 13)
    clip.write_bytes(b'not a video')
    with pytest.raises(InputError, match='not a readable video'):
        dataset.clip_frames('set03', 'video_0001')
