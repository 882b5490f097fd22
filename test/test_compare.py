"""`pedmtl compare`: two evaluations paired by window, and what it refuses."""

import json

import numpy as np
from pedmtl_ros.cli import main
from pedmtl_ros.compare import compare, format_comparison, load_result, window_table
from pedmtl_ros.errors import InputError
from pedmtl_ros.metrics import auc, paired_bootstrap
import pytest


def _result(checkpoint, keys, labels, scores):
    return {'checkpoint': checkpoint,
            'rows': {'all peds': {'windows': window_table(keys, labels, scores)}}}


def _windows(seed=0, pedestrians=12, per=3):
    rng = np.random.default_rng(seed)
    keys = [(f'set0{1 + p % 2}/video_000{p % 3}', 10 * w + 14, f'ped{p}')
            for p in range(pedestrians) for w in range(per)]
    labels = [p % 2 for p in range(pedestrians) for _ in range(per)]
    return keys, labels, rng.random(len(keys))


def test_window_table_keeps_keys_labels_and_scores():
    table = window_table([('set01/video_0001', 14, 'p1')], [1], [np.float32(0.25)])
    assert table == {'keys': [['set01/video_0001', 14, 'p1']], 'labels': [1], 'scores': [0.25]}
    json.dumps(table)  # plain types only
    with pytest.raises(ValueError, match='differ in length'):
        window_table([('v', 1, 'p')], [1, 0], [0.5])


def test_compare_pairs_windows_by_key_in_any_order():
    keys, labels, scores = _windows()
    better = np.clip(np.asarray(scores) + 0.3 * (2 * np.asarray(labels) - 1), 0, 1)
    a = _result('a.safetensors', keys, labels, scores)
    order = np.random.default_rng(5).permutation(len(keys))  # B lists its windows shuffled
    b = _result('b.safetensors', [keys[i] for i in order], [labels[i] for i in order],
                better[order])
    compared = compare(a, b, rounds=200)
    row = compared['rows']['all peds']
    assert compared['a'] == 'a.safetensors' and compared['b'] == 'b.safetensors'
    assert row['windows'] == len(keys) and row['groups'] == 12
    assert row['auc']['a'] == pytest.approx(auc(labels, scores))
    assert row['auc']['b'] == pytest.approx(auc(labels, better))
    # the same as bootstrapping the windows in key order, pedestrians as (video, id)
    ranked = sorted(range(len(keys)), key=lambda i: keys[i])
    want = paired_bootstrap([labels[i] for i in ranked], [scores[i] for i in ranked],
                            [better[i] for i in ranked],
                            [(keys[i][0], keys[i][2]) for i in ranked], rounds=200)
    assert row['auc'] == want['auc'] and row['balanced_accuracy'] == want['balanced_accuracy']
    text = format_comparison(compared)
    assert f'all peds ({len(keys)} windows, 12 pedestrians' in text
    assert f'B - A {row["auc"]["difference"]:+.3f}' in text


def test_compare_refuses_other_windows_labels_or_missing_tables():
    keys, labels, scores = _windows()
    a = _result('a', keys, labels, scores)
    with pytest.raises(InputError, match=r'B: row .all peds. scored other windows than A '
                                         r'\(1 only in A, 0 only in B\)'):
        compare(a, _result('b', keys[1:], labels[1:], scores[1:]))
    flipped = [1 - labels[0]] + labels[1:]
    with pytest.raises(InputError, match='labels a window otherwise'):
        compare(a, _result('b', keys, flipped, scores))
    old = {'checkpoint': 'old', 'rows': {'all peds': {'auc': 0.9}}}
    with pytest.raises(InputError, match='has no windows: evaluate again'):
        compare(a, old)
    with pytest.raises(InputError, match="has no row 'peds > 120 px'"):
        compare(a, a, rows=['peds > 120 px'])
    twice = _result('b', keys + keys[:1], labels + labels[:1], list(scores) + [0.5])
    with pytest.raises(InputError, match='repeats a window key'):
        compare(a, twice)


def test_compare_cli_json_text_and_bad_files(tmp_path, capsys):
    keys, labels, scores = _windows()
    paths = []
    for name, s in (('a', scores), ('b', 1 - np.asarray(scores))):
        path = tmp_path / f'{name}.json'
        path.write_text(json.dumps(_result(name, keys, labels, s)))
        paths.append(str(path))
    assert main(['compare', *paths, '--rounds', '50', '--json']) == 0
    data = json.loads(capsys.readouterr().out)
    # 1 - scores reverses the ranking: B's AUC is 1 - A's
    assert data['rows']['all peds']['auc']['b'] == pytest.approx(1 - data['rows']['all peds']
                                                                 ['auc']['a'])
    assert main(['compare', *paths, '--rounds', '50', '--row', 'all peds']) == 0
    assert capsys.readouterr().out.startswith('A: a\nB: b\nall peds (36 windows')
    (tmp_path / 'bad.json').write_text('{not json')
    assert main(['compare', paths[0], str(tmp_path / 'bad.json')]) != 0
    assert 'is not JSON' in capsys.readouterr().err
    assert main(['compare', paths[0], str(tmp_path / 'missing.json')]) != 0
    assert 'cannot be read' in capsys.readouterr().err
    with pytest.raises(InputError, match='cannot be read'):
        load_result(tmp_path / 'missing.json')


def test_compare_of_two_pedestrians_gives_the_hand_computed_difference():
    # the windows of test_metrics' two-pedestrian case: A's AUC 0.75 and balanced accuracy
    # 7/12, B's 1 and 1, so the difference's interval closes on +0.25 and +5/12
    keys = [('set03/video_0001', 14 + i, 'p') for i in range(3)] + \
        [('set03/video_0001', 14 + i, 'n') for i in range(2)]
    labels = [1, 1, 1, 0, 0]
    a = _result('a', keys, labels, [0.9, 0.5, 0.2, 0.5, 0.1])
    b = _result('b', keys, labels, [0.9, 0.7, 0.6, 0.4, 0.1])
    row = compare(a, b, rounds=100)['rows']['all peds']
    assert row['groups'] == 2 and row['windows'] == 5
    assert row['auc']['interval'] == pytest.approx([0.25, 0.25])
    assert row['balanced_accuracy']['a'] == pytest.approx(7 / 12)
    assert row['balanced_accuracy']['interval'] == pytest.approx([5 / 12, 5 / 12])
