"""The synthetic mini-PIE world: layout, determinism, labels and atomic output."""

from conftest import shared_file
import cv2
import numpy as np
from pedmtl_ros.data import pie, synthetic
from pedmtl_ros.data.synthetic import generate, SynthConfig
from pedmtl_ros.errors import InputError
import pytest

SMALL = {'seconds': 3.0, 'width': 320, 'height': 180}
LONG = dict(SMALL, seconds=8.0)  # long enough for crossers to reach the road


@pytest.fixture(scope='module')
def mini(tmp_path_factory):
    root = tmp_path_factory.mktemp('synth') / 'mini'
    written = generate(root, SynthConfig(videos=6, seed=3, **LONG))
    return root, written


def test_synth_writes_pie_layout_over_all_sets(mini):
    root, written = mini
    assert [s for s, _ in written] == list(synthetic.SETS)
    dataset = pie.PieDataset(root)
    assert dataset.sets() == list(synthetic.SETS)
    for set_id, video_id in written:
        for path in (dataset.clip_path(set_id, video_id),
                     dataset.annotation_path(set_id, video_id),
                     dataset.attributes_path(set_id, video_id),
                     dataset.vehicle_path(set_id, video_id)):
            assert path.is_file(), path


def test_synth_reader_round_trip(mini):
    root, written = mini
    dataset = pie.PieDataset(root)
    labels = set()
    for set_id, video_id in written:
        video = dataset.annotations(set_id, video_id)
        assert (video.width, video.height, video.num_frames) == (320, 180, 240)
        capture = cv2.VideoCapture(str(dataset.clip_path(set_id, video_id)))
        assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 240
        ok, frame = capture.read()
        assert ok and frame.shape == (180, 320, 3)
        capture.release()
        ids = {t.object_id for t in video.tracks if t.label == 'pedestrian'}
        assert set(dataset.attributes(set_id, video_id)) <= ids
        labels |= {t.label for t in video.tracks}
        assert len(dataset.vehicle(set_id, video_id)['frames']) == 240
        for track in video.tracks:
            assert (track.boxes[:, 2] <= 319).all() and (track.boxes[:, 3] <= 179).all()
    assert {'pedestrian', 'vehicle', 'traffic_light', 'crosswalk'} <= labels
    for split in pie.SPLITS:
        for track in dataset.intention_tracks(split):
            assert track.frames[0] >= 0 and len(track.frames) == len(track.boxes)


def test_synth_labels_follow_pie_definitions(mini):
    root, written = mini
    dataset = pie.PieDataset(root)
    seen_cross = 0
    for set_id, video_id in written:
        tracks = {t.object_id: t for t in dataset.annotations(set_id, video_id).tracks}
        for ped_id, attrs in dataset.attributes(set_id, video_id).items():
            track = tracks[ped_id]
            crossing = track.codes['cross']
            assert attrs.exp_start_point <= attrs.critical_point
            if attrs.crossing == 1:
                seen_cross += 1
                at = np.flatnonzero(track.frames == attrs.crossing_point)[0]
                assert crossing[at] == 1 and (crossing[track.frames < attrs.crossing_point]
                                              != 1).all()
                assert attrs.critical_point == attrs.crossing_point - 1
            else:
                assert (crossing != 1).all()
            if attrs.crossing == -1:
                assert not attrs.intends_to_cross and (crossing == -1).all()
    assert seen_cross > 0


def test_synth_is_deterministic(tmp_path, mini):
    root, written = mini
    again = tmp_path / 'again'
    generate(again, SynthConfig(videos=6, seed=3, **LONG))
    for set_id, video_id in written[:2]:
        for kind, suffix in (('annotations', '_annt.xml'),
                             ('annotations_attributes', '_attributes.xml')):
            a = (root / kind / set_id / f'{video_id}{suffix}').read_bytes()
            assert a == (again / kind / set_id / f'{video_id}{suffix}').read_bytes()
        first = cv2.VideoCapture(str(root / 'PIE_clips' / set_id / f'{video_id}.mp4'))
        second = cv2.VideoCapture(str(again / 'PIE_clips' / set_id / f'{video_id}.mp4'))
        for _ in range(5):
            np.testing.assert_array_equal(first.read()[1], second.read()[1])
    other = tmp_path / 'other'
    generate(other, SynthConfig(videos=1, seed=4, **SMALL))
    assert (other / 'annotations' / 'set01' / 'video_0001_annt.xml').read_bytes() != \
        (root / 'annotations' / 'set01' / 'video_0001_annt.xml').read_bytes()


def test_synth_refuses_non_empty_output(tmp_path):
    (tmp_path / 'keep.txt').write_text('precious')
    with pytest.raises(InputError, match='not empty'):
        generate(tmp_path, SynthConfig(videos=1, **SMALL))
    assert (tmp_path / 'keep.txt').read_text() == 'precious'


def test_synth_failure_leaves_nothing(tmp_path, monkeypatch):
    calls = []
    real = synthetic.render_video

    def fail_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError('disk on fire')
        return real(*args, **kwargs)

    monkeypatch.setattr(synthetic, 'render_video', fail_second)
    with pytest.raises(RuntimeError):
        generate(tmp_path / 'out', SynthConfig(videos=3, **SMALL))
    assert list(tmp_path.iterdir()) == []


def test_synth_replays_real_jaad_tracks(tmp_path):
    from pedmtl_ros.data.jaad import JaadDataset
    jaad_root = shared_file('data', 'jaad')
    root = tmp_path / 'replay'
    generate(root, SynthConfig(videos=1, seed=1, jaad_root=str(jaad_root), jaad_fraction=1.0,
                               **SMALL))
    video = pie.PieDataset(root).annotations('set01', 'video_0001')
    peds = [t for t in video.tracks if t.label == 'pedestrian']
    assert peds
    jaad = JaadDataset(jaad_root)
    real = [t for v in jaad.videos() for t in jaad.annotations(v).tracks
            if t.label == 'pedestrian' and len(t.frames) >= 60]
    scale = np.array([320 / 1920, 180 / 1080])
    for ped in peds:
        # a replay keeps the real box's top and bottom edges, scaled to this frame size
        edges = ped.boxes[:, [1, 3]]
        match = None
        for track in real:
            real_edges = track.boxes[:, [1, 3]] * scale[1]
            hits = np.flatnonzero(np.abs(real_edges - edges[0]).max(axis=1) < 0.01)
            for start in hits:
                part = real_edges[start:start + len(edges)]
                if len(part) == len(edges) and np.abs(part - edges).max() < 0.01:
                    match = (track, start)
        assert match is not None, ped.object_id
        track, start = match
        actions = track.codes['action'][start:start + len(edges)]
        assert ped.codes['action'].tolist() == actions.tolist()


def test_synth_config_validates():
    with pytest.raises(ValueError, match='videos >= 1'):
        SynthConfig(videos=0)
    with pytest.raises(ValueError, match='sets must be among'):
        SynthConfig(sets=('set09',))
