"""JAAD layout reading on the shared real annotations."""

import re

from conftest import shared_file
from pedmtl_ros.data.jaad import JaadDataset
from pedmtl_ros.errors import InputError
import pytest


def _dataset():
    return JaadDataset(shared_file('data', 'jaad'))


def test_jaad_videos_and_splits():
    dataset = _dataset()
    files = sorted((dataset.root / 'annotations').glob('video_*.xml'))
    assert dataset.videos() == [p.stem for p in files]
    train = dataset.split('train')
    text = (dataset.root / 'split_ids' / 'default' / 'train.txt').read_text().split()
    assert train == text
    with pytest.raises(InputError, match='no such split list'):
        dataset.split('holdout')


def test_jaad_annotations_codes_match_raw_counts():
    dataset = _dataset()
    text = (dataset.root / 'annotations' / 'video_0001.xml').read_text()
    video = dataset.annotations('video_0001')
    peds = [t for t in video.tracks if t.label == 'pedestrian']
    walking = sum(int((t.codes['action'] == 1).sum()) for t in peds)
    assert walking == len(re.findall(r'name="action">walking<', text))
    looking = sum(int((t.codes['look'] == 1).sum()) for t in peds)
    assert looking == len(re.findall(r'name="look">looking<', text))


def test_jaad_attributes_traffic_vehicle():
    dataset = _dataset()
    raw = (dataset.root / 'annotations_attributes' / 'video_0001_attributes.xml').read_text()
    attributes = dataset.attributes('video_0001')
    assert len(attributes) == raw.count('<pedestrian ')
    assert attributes['0_1_3b']['decision_point'] == 363
    traffic = dataset.traffic('video_0001')
    raw = (dataset.root / 'annotations_traffic' / 'video_0001_traffic.xml').read_text()
    assert len(traffic['frames']) == raw.count('<frame ')
    assert int((traffic['traffic_light'] == 0).sum()) == raw.count('traffic_light="n/a"')
    vehicle = dataset.vehicle('video_0001')
    raw = (dataset.root / 'annotations_vehicle' / 'video_0001_vehicle.xml').read_text()
    assert int((vehicle['action'] == 1).sum()) == raw.count('action="moving_slow"')


def test_jaad_rejects_non_jaad_root(tmp_path):
    with pytest.raises(InputError, match='not a JAAD root'):
        JaadDataset(tmp_path)
