"""The sequential baseline run: trains, evaluates on the protocol windows, saves."""

from conftest import tiny_config
import numpy as np
from pedmtl_ros.baseline import (default_patience, DetectorBoxes, held_boxes,
                                 run_baseline)
from pedmtl_ros.checkpoint import save_checkpoint
from pedmtl_ros.data import pie
from pedmtl_ros.data.frames import video_targets
from pedmtl_ros.data.synthetic import generate, SynthConfig
from pedmtl_ros.model.multitask import MultitaskNet
from pedmtl_ros.tracking import coasted_boxes
import pytest
import torch


def _mini(tmp_path):
    root = tmp_path / 'mini'
    generate(root, SynthConfig(videos=3, seconds=4.0, width=640, height=360, seed=31,
                               sets=('set01', 'set05', 'set03'), pedestrians=(4, 6)))
    return root


def test_baseline_trains_and_reports_honest_rows(tmp_path):
    root = _mini(tmp_path)
    lines = []
    result = run_baseline(root, tmp_path / 'run', seq_len=4, width_divisor=16, epochs=2,
                          cache_dir=tmp_path / 'cache', progress=False, log=lines.append)
    assert len(lines) == 2 and (tmp_path / 'run' / 'baseline.safetensors').is_file()
    # the crop features' file had no name: the cache holds the frames alone
    assert {p.suffix for p in (tmp_path / 'cache').iterdir()} == {'.npy'}
    assert 'random frozen' in result['model'] and 'VGG16/16' in result['model']
    row = result['rows']['all peds']
    tracks = pie.PieDataset(root).intention_tracks('test')
    labels = [t.label for t in tracks
              for _ in [f for f in t.frames.tolist() if f % 3 == 0][3:]]
    assert row['count'] == len(labels)
    # its intervals resample the pedestrians that have a window
    assert row['ci95']['groups'] == sum(
        1 for t in tracks if len([f for f in t.frames.tolist() if f % 3 == 0]) >= 4)
    assert row['trivial_accuracy'] == pytest.approx(sum(labels) / len(labels))
    assert 0.0 <= row['accuracy'] <= 1.0
    assert result['rows']['peds > 120 px']['count'] <= row['count']


def test_baseline_stops_after_patience_epochs_without_a_lower_validation_loss(tmp_path):
    root = _mini(tmp_path)
    lines = []
    # no learning: every epoch's validation loss is the first one's, never lower
    run_baseline(root, tmp_path / 'run', seq_len=4, width_divisor=16, epochs=9, lr=0.0,
                 patience=2, cache_dir=tmp_path / 'cache', progress=False, log=lines.append)
    assert [line.split(':')[0] for line in lines] == [
        'baseline epoch 1', 'baseline epoch 2', 'baseline epoch 3', 'baseline early stop']
    assert len({line.split('val ')[1] for line in lines[:3]}) == 1
    with pytest.raises(ValueError, match='patience must be at least 1'):
        run_baseline(root, tmp_path / 'run', patience=0)


def test_default_patience_stops_only_on_the_annotations_boxes():
    assert default_patience('truth') == 10
    assert default_patience('detector') is None and default_patience('tracked') is None
    with pytest.raises(ValueError, match="boxes must be one of .* got 'oracle'"):
        default_patience('oracle')


def test_held_boxes_hold_the_last_detected_box_and_take_the_first_before_it():
    boxes = np.arange(20, dtype=float).reshape(5, 4)
    held = held_boxes(boxes, [False, True, False, False, True])
    assert held.tolist() == [boxes[1].tolist()] * 4 + [boxes[4].tolist()]
    assert held_boxes(boxes, [False] * 5) is None


def test_detector_boxes_replace_the_tracks_boxes_where_detected(tmp_path, monkeypatch):
    root = _mini(tmp_path)
    torch.manual_seed(0)
    checkpoint = tmp_path / 'tiny.safetensors'
    save_checkpoint(checkpoint, MultitaskNet(tiny_config()), fps=10.0)
    dataset = pie.PieDataset(root)
    shift = np.array([0.5, 0.25, 0.5, 0.25])

    def detections(self, dataset, set_id, video_id, frames, size):
        # every annotated pedestrian, moved 0.5 px right and 0.25 down, on even frames; none on
        # odd ones
        targets = video_targets(dataset, set_id, video_id)
        assert size == (targets.height, targets.width)
        scale = np.array([targets.width, targets.height] * 2)
        out = []
        for frame in frames:
            peds = np.asarray(targets.labels.get(frame, [])) == 0
            boxes = targets.boxes[frame][peds] * scale + shift if peds.any() and \
                frame % 2 == 0 else np.zeros((0, 4))
            out.append((boxes, np.ones(len(boxes))))
        return out

    monkeypatch.setattr(DetectorBoxes, 'detections', detections)
    found = DetectorBoxes(checkpoint, tmp_path / 'cache', 10.0)
    tracks = []
    for track in dataset.intention_tracks('test'):
        keep = list(range(len(track.frames)))  # every frame, odd ones among them
        tracks.append((track, keep, keep[-1:]))
    out, counts = found.tracks(dataset, tracks, step=1)
    # coasting instead: each track's detections through the tracker's filter
    coasting = DetectorBoxes(checkpoint, tmp_path / 'cache', 10.0, coast=True)
    for (track, _, _), (new, _, _) in zip(tracks, coasting.tracks(dataset, tracks, step=1)[0]):
        even = track.frames % 2 == 0
        np.testing.assert_allclose(new.boxes, coasted_boxes(track.boxes + shift, even))
    assert counts['frames'] == sum(len(t.frames) for t, _, _ in tracks) > 0
    even = sum(int((t.frames % 2 == 0).sum()) for t, _, _ in tracks)
    assert counts['matched'] == even and counts['undetected_tracks'] == 0
    for (track, keep, ends), (new, new_keep, new_ends) in zip(tracks, out):
        assert (new_keep, new_ends) == (keep, ends) and new.ped_id == track.ped_id
        for i, frame in enumerate(track.frames.tolist()):
            # a detected frame's box is its detection; a missed one holds the one before
            source = i if frame % 2 == 0 else (i - 1 if i else i + 1)
            np.testing.assert_allclose(new.boxes[i], track.boxes[source] + shift)


def test_baseline_on_detector_boxes_reports_what_the_detector_gave(tmp_path):
    root = _mini(tmp_path)
    torch.manual_seed(0)
    checkpoint = tmp_path / 'tiny.safetensors'
    save_checkpoint(checkpoint, MultitaskNet(tiny_config()), fps=10.0)
    lines = []
    result = run_baseline(root, tmp_path / 'run', seq_len=4, width_divisor=16, epochs=1,
                          cache_dir=tmp_path / 'cache', progress=False, log=lines.append,
                          boxes='detector', detector=checkpoint)
    assert result['boxes'] == 'detector'
    found = result['detector_boxes']
    assert found['checkpoint'] == str(checkpoint)
    dataset = pie.PieDataset(root)
    for split in ('train', 'val', 'test'):
        counts = found['splits'][split]
        assert 0 <= counts['matched'] <= counts['frames'] and counts['frames'] > 0
        assert counts['matched_share'] == counts['matched'] / counts['frames']
    sampled = sum(len([f for f in t.frames.tolist() if f % 3 == 0])
                  for t in dataset.intention_tracks('test')
                  if len([f for f in t.frames.tolist() if f % 3 == 0]) >= 4)
    assert found['splits']['test']['frames'] == sampled
    assert sum(line.startswith('detector boxes, ') for line in lines) == 2  # train and val
    assert result['rows']['all peds']['count'] > 0


def test_baseline_refuses_an_unknown_box_source_and_a_detector_without_it(tmp_path):
    with pytest.raises(ValueError, match='boxes must be one of'):
        run_baseline(tmp_path, tmp_path / 'run', boxes='tracker')
    with pytest.raises(ValueError, match='only with boxes="detector" or "tracked"'):
        run_baseline(tmp_path, tmp_path / 'run', detector='x.safetensors')
