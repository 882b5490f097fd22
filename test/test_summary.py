"""Dataset summaries for `pedmtl info`."""

import re

from conftest import shared_file
from pedmtl_ros.data.summary import format_summary, summarize, trivial_baseline
from pedmtl_ros.errors import InputError
import pytest


def test_summary_shared_pie_attributes_give_published_counts():
    summary = summarize(shared_file('data', 'pie'))
    splits = summary['splits']
    assert [splits[s]['pedestrians'] for s in ('train', 'val', 'test')] == [880, 243, 719]
    test = splits['test']
    assert test['positives'] == 590 and test['windows_from'] == 'attributes'
    assert test['trivial_accuracy'] == pytest.approx(test['positive_windows'] / test['windows'])
    assert 0.81 < test['trivial_accuracy'] < 0.83  # "about 82%"
    assert 'always-cross baseline' in format_summary(summary)


def test_summary_jaad_counts():
    root = shared_file('data', 'jaad')
    summary = summarize(root)
    assert summary['layout'] == 'jaad'
    train = summary['splits']['train']
    ids = (root / 'split_ids' / 'default' / 'train.txt').read_text().split()
    assert train['videos'] == len(ids)
    present = {p.stem for p in (root / 'annotations').glob('*.xml')}
    listed = [v for s in ('train', 'val', 'test')
              for v in (root / 'split_ids' / 'default' / f'{s}.txt').read_text().split()
              if v in present]
    want = {}
    for video in listed:
        text = (root / 'annotations' / f'{video}.xml').read_text()
        for label, body in re.findall(r'<track label="(\w+)">(.*?)</track>', text, re.S):
            want[label] = want.get(label, 0) + body.count('<box ')
    assert summary['boxes_per_class'] == want


def test_trivial_baseline_values():
    assert trivial_baseline(82, 100) == (0.82, pytest.approx(2 * 0.82 / 1.82))
    assert trivial_baseline(0, 10) == (0.0, 0.0)


def test_summary_rejects_unknown_layout(tmp_path):
    with pytest.raises(InputError, match='neither a PIE layout'):
        summarize(tmp_path)
