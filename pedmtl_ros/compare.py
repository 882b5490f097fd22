"""
``pedmtl compare``: two evaluations of the same windows, paired.

The test split's windows come from a few dozen pedestrians, so each model's own interval is
wide (``pedmtl eval`` prints it). Whether one model beats another is a narrower question:
both see the same pedestrians, and their errors on a pedestrian go together. This pairs the
windows of two ``pedmtl eval --json`` results by key and bootstraps the difference over the
pedestrians (:func:`~pedmtl_ros.metrics.paired_bootstrap`).
"""

import json
import math
from pathlib import Path

from pedmtl_ros.errors import InputError
from pedmtl_ros.metrics import paired_bootstrap


def window_table(keys, labels, scores):
    """
    Tabulate one row's windows for later pairing.

    :param keys: ``[N]`` ``(video, end frame, pedestrian id)``, the video as ``set/video``
    :param labels: ``[N]`` 0/1
    :param scores: ``[N]`` probabilities of crossing
    :returns: ``{'keys': [[video, frame, ped], ...], 'labels': [...], 'scores': [...]}``
    :raises ValueError: when the lengths differ
    """
    if not len(keys) == len(labels) == len(scores):
        raise ValueError(f'keys, labels and scores differ in length: {len(keys)}, '
                         f'{len(labels)}, {len(scores)}')
    return {'keys': [[str(v), int(f), str(p)] for v, f, p in keys],
            'labels': [int(y) for y in labels], 'scores': [float(s) for s in scores]}


def _windows(result, row, name):
    rows = result.get('rows', {})
    if row not in rows:
        raise InputError(name, f'has no row {row!r} (rows: {", ".join(rows) or "none"})')
    table = rows[row].get('windows')
    if table is None:
        raise InputError(name, f'row {row!r} has no windows: evaluate again with this '
                               'version of pedmtl eval --json')
    keys = [tuple(k) for k in table['keys']]
    if len(set(keys)) != len(keys):
        raise InputError(name, f'row {row!r} repeats a window key')
    return dict(zip(keys, zip(table['labels'], table['scores'])))


def compare(result_a, result_b, rows=None, rounds=1000, seed=0, names=('A', 'B')):
    """
    Pair two evaluations' windows and bootstrap B - A in each row.

    :param result_a: a :func:`~pedmtl_ros.evaluate.evaluate` result (model A)
    :param result_b: another, on the same split (model B)
    :param rows: the rows to compare (default: every row of A)
    :param rounds: bootstrap rounds
    :param seed: the resampling seed
    :param names: what to call A and B in errors
    :returns: ``{'a': checkpoint A, 'b': checkpoint B, 'rows': {row: paired_bootstrap(...)
        plus 'windows'}}``
    :raises InputError: when a row is missing, lacks windows, or the two evaluations scored
        different windows or gave one window different labels
    """
    compared = {'a': result_a.get('checkpoint'), 'b': result_b.get('checkpoint'), 'rows': {}}
    for row in rows or list(result_a.get('rows', {})):
        a, b = _windows(result_a, row, names[0]), _windows(result_b, row, names[1])
        if a.keys() != b.keys():
            only_a, only_b = len(a.keys() - b.keys()), len(b.keys() - a.keys())
            raise InputError(names[1], f'row {row!r} scored other windows than {names[0]} '
                                       f'({only_a} only in {names[0]}, {only_b} only in '
                                       f'{names[1]}): not the same split')
        keys = sorted(a)
        labels = [a[k][0] for k in keys]
        if labels != [b[k][0] for k in keys]:
            raise InputError(names[1], f'row {row!r} labels a window otherwise than '
                                       f'{names[0]}: not the same annotations')
        # a pedestrian is (video, id): its windows are resampled together
        paired = paired_bootstrap(labels, [a[k][1] for k in keys], [b[k][1] for k in keys],
                                  [(k[0], k[2]) for k in keys], rounds=rounds, seed=seed)
        paired['windows'] = len(keys)
        compared['rows'][row] = paired
    return compared


def load_result(path):
    """
    Read a ``pedmtl eval --json`` file.

    :param path: the JSON file
    :returns: the result dict
    :raises InputError: when the file is missing or not JSON
    """
    try:
        return json.loads(Path(path).read_text())
    except OSError as exc:
        raise InputError(str(path), f'cannot be read ({exc.strerror or exc})') from None
    except ValueError as exc:
        raise InputError(str(path), f'is not JSON ({exc})') from None


def format_comparison(compared):
    """
    Render a comparison as text.

    :param compared: the dict of :func:`compare`
    :returns: a multi-line string
    """
    lines = [f'A: {compared["a"]}', f'B: {compared["b"]}']
    for row, m in compared['rows'].items():
        parts = []
        for name, label in (('auc', 'AUC'), ('balanced_accuracy', 'bal.acc')):
            d = m[name]
            low, high = d['interval']
            share = d['share_not_better']
            parts.append(f'{label} {d["a"]:.3f} -> {d["b"]:.3f}, B - A {d["difference"]:+.3f} '
                         f'[{low:+.3f}, {high:+.3f}], B not better in '
                         f'{"n/a" if math.isnan(share) else f"{100 * share:.1f}%"} of rounds')
        lines.append(f'{row} ({m["windows"]} windows, {m["groups"]} pedestrians, '
                     f'{m["rounds"]} rounds): ' + '; '.join(parts))
    return '\n'.join(lines)
