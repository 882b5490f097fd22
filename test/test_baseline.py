"""The sequential baseline run: trains, evaluates on the protocol windows, saves."""

from pedmtl_ros.baseline import run_baseline
from pedmtl_ros.data import pie
from pedmtl_ros.data.synthetic import generate, SynthConfig
import pytest


def test_baseline_trains_and_reports_honest_rows(tmp_path):
    root = tmp_path / 'mini'
    generate(root, SynthConfig(videos=3, seconds=4.0, width=640, height=360, seed=31,
                               sets=('set01', 'set05', 'set03'), pedestrians=(4, 6)))
    lines = []
    result = run_baseline(root, tmp_path / 'run', seq_len=4, width_divisor=16, epochs=2,
                          cache_dir=tmp_path / 'cache', progress=False, log=lines.append)
    assert len(lines) == 2 and (tmp_path / 'run' / 'baseline.safetensors').is_file()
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
    root = tmp_path / 'mini'
    generate(root, SynthConfig(videos=3, seconds=4.0, width=640, height=360, seed=31,
                               sets=('set01', 'set05', 'set03'), pedestrians=(4, 6)))
    lines = []
    # no learning: every epoch's validation loss is the first one's, never lower
    run_baseline(root, tmp_path / 'run', seq_len=4, width_divisor=16, epochs=9, lr=0.0,
                 patience=2, cache_dir=tmp_path / 'cache', progress=False, log=lines.append)
    assert [line.split(':')[0] for line in lines] == [
        'baseline epoch 1', 'baseline epoch 2', 'baseline epoch 3', 'baseline early stop']
    assert len({line.split('val ')[1] for line in lines[:3]}) == 1
    with pytest.raises(ValueError, match='patience must be at least 1'):
        run_baseline(root, tmp_path / 'run', patience=0)
