"""Summaries of a dataset on disk for ``pedmtl info`` (PIE or JAAD layout)."""

from collections import Counter
from pathlib import Path

from pedmtl_ros.data import jaad, pie
from pedmtl_ros.errors import InputError


def _per_frame(peds):
    return peds['boxes'] / peds['frames'] if peds['frames'] else None


def trivial_baseline(positives, total):
    """
    Score the always-"cross" answer.

    :param positives: windows labelled crossing
    :param total: all windows
    :returns: ``(accuracy, f1)``; ``(nan, nan)`` without windows
    """
    if total == 0:
        return float('nan'), float('nan')
    rate = positives / total
    return rate, (2 * rate / (1 + rate) if rate > 0 else 0.0)


def _count_boxes(video, classes, peds):
    """
    Add one video's boxes to the per-class counts and the pedestrian-per-frame tally.

    :param video: a :class:`~pedmtl_ros.data.cvat.CvatVideo`
    :param classes: a ``Counter`` of boxes per label, updated
    :param peds: a ``Counter`` with ``boxes`` and ``frames`` (frames with a pedestrian), updated
    """
    for track in video.tracks:
        classes[track.label] += len(track.frames)
    per_frame = Counter(f for t in video.tracks if t.label == 'pedestrian'
                        for f in t.frames.tolist())
    peds['boxes'] += sum(per_frame.values())
    peds['frames'] += len(per_frame)


def _video_frames(dataset, set_id, video_id, boxes, mismatches):
    # the annotated frame count, else the clip's; a clip whose count differs is listed
    clip = dataset.clip_frames(set_id, video_id)
    if boxes is None:
        return clip
    if clip is not None and clip != boxes.num_frames:
        mismatches.append({'video': f'{set_id}/{video_id}', 'clip_frames': clip,
                           'annotated_frames': boxes.num_frames})
    return boxes.num_frames


def summarize_pie(root):
    """
    Summarise a PIE-layout dataset, using whatever parts are present.

    Windows come from the boxes when ``annotations/`` is present. With attribute files alone
    they are counted from ``exp_start_point .. critical_point`` as if every frame had a box
    (``windows_from`` says which).

    :param root: the dataset root
    :returns: a JSON-ready dict
    :raises InputError: when a file is malformed
    """
    dataset = pie.PieDataset(root)
    splits = {}
    classes = Counter()
    peds = Counter()
    mismatches = []
    for split, sets in pie.SPLITS.items():
        row = Counter()
        windows_from = set()
        frames_known = True
        for set_id in sets:
            for video_id in dataset.videos(set_id):
                row['videos'] += 1
                boxes = None
                if dataset.annotation_path(set_id, video_id).is_file():
                    boxes = dataset.annotations(set_id, video_id)
                    _count_boxes(boxes, classes, peds)
                frames = _video_frames(dataset, set_id, video_id, boxes, mismatches)
                if frames is None:
                    frames_known = False
                else:
                    row['frames'] += frames
                if not dataset.attributes_path(set_id, video_id).is_file():
                    continue
                attributes = dataset.attributes(set_id, video_id)
                tracks = {t.object_id: t for t in boxes.tracks} if boxes else None
                for ped_id, attrs in attributes.items():
                    row['pedestrians'] += 1
                    row['positives' if attrs.intends_to_cross else 'negatives'] += 1
                    if tracks is not None and ped_id in tracks:
                        f = tracks[ped_id].frames
                        length = int(((f >= attrs.exp_start_point) &
                                      (f <= attrs.critical_point)).sum())
                        windows_from.add('boxes')
                    else:
                        length = attrs.critical_point - attrs.exp_start_point + 1
                        windows_from.add('attributes')
                    count = pie.window_count(length, pie.STRIDES[split])
                    row['windows'] += count
                    if attrs.intends_to_cross:
                        row['positive_windows'] += count
        accuracy, f1 = trivial_baseline(row['positive_windows'], row['windows'])
        splits[split] = {
            'sets': list(sets), 'videos': row['videos'],
            'frames': row['frames'] if frames_known and row['videos'] else None,
            'pedestrians': row['pedestrians'], 'positives': row['positives'],
            'negatives': row['negatives'], 'windows': row['windows'],
            'positive_windows': row['positive_windows'],
            'window_stride': pie.STRIDES[split],
            'windows_from': '+'.join(sorted(windows_from)) or None,
            'trivial_accuracy': accuracy, 'trivial_f1': f1}
    return {'layout': 'pie', 'root': str(root), 'splits': splits,
            'clip_mismatches': mismatches,
            'boxes_per_class': dict(sorted(classes.items())),
            'pedestrians_per_annotated_frame': _per_frame(peds)}


def summarize_jaad(root):
    """
    Summarise a JAAD-layout dataset over its default split lists.

    :param root: the dataset root
    :returns: a JSON-ready dict
    :raises InputError: when a file is malformed
    """
    dataset = jaad.JaadDataset(root)
    present = set(dataset.videos())
    splits = {}
    classes = Counter()
    peds = Counter()
    for split in ('train', 'val', 'test'):
        try:
            ids = [v for v in dataset.split(split) if v in present]
        except InputError:
            continue
        if not ids:
            continue
        row = Counter()
        for video_id in ids:
            video = dataset.annotations(video_id)
            row['videos'] += 1
            row['frames'] += video.num_frames
            _count_boxes(video, classes, peds)
            attributes_file = root / 'annotations_attributes' / f'{video_id}_attributes.xml'
            if attributes_file.is_file():
                for attrs in dataset.attributes(video_id).values():
                    row['pedestrians'] += 1
                    crossing = attrs.get('crossing', -1)
                    row['crossing' if crossing == 1 else
                        'not_crossing' if crossing == 0 else 'irrelevant'] += 1
        splits[split] = dict(row)
    return {'layout': 'jaad', 'root': str(root), 'splits': splits,
            'boxes_per_class': dict(sorted(classes.items())),
            'pedestrians_per_annotated_frame': _per_frame(peds)}


def summarize(root):
    """
    Summarise a dataset, detecting its layout.

    :param root: the dataset root
    :returns: a JSON-ready dict
    :raises InputError: when the root is neither layout, or a file is malformed
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(str(root), 'dataset root is not a directory')
    kinds = ('annotations', 'annotations_attributes', 'annotations_vehicle', 'PIE_clips')
    if any(p.is_dir() for kind in kinds for p in (root / kind).glob('set*')):
        return summarize_pie(root)
    if (root / 'annotations').is_dir() and any((root / 'annotations').glob('video_*.xml')):
        return summarize_jaad(root)
    raise InputError(str(root), 'neither a PIE layout (annotations_attributes/setXX, '
                                'PIE_clips/setXX) nor a JAAD layout (annotations/video_XXXX.xml)')


def format_summary(summary):
    """
    Render a summary as text.

    :param summary: the dict of :func:`summarize`
    :returns: a multi-line string
    """
    lines = [f'{summary["layout"].upper()} dataset at {summary["root"]}']
    for split, row in summary['splits'].items():
        parts = [f'{k}={v:.4f}' if isinstance(v, float) else f'{k}={v}'
                 for k, v in row.items() if k not in ('sets',) and v is not None]
        sets = f' ({", ".join(row["sets"])})' if 'sets' in row else ''
        lines.append(f'  {split}{sets}: ' + ' '.join(parts))
        if 'trivial_accuracy' in row and row.get('windows'):
            lines.append(f'    always-cross baseline on these windows: accuracy '
                         f'{row["trivial_accuracy"]:.1%}, F1 {row["trivial_f1"]:.3f}')
        if 'attributes' in (row.get('windows_from') or ''):
            lines.append('    windows counted from the attributes alone, as if every frame '
                         'from exp_start_point to critical_point had a box')
    for m in summary.get('clip_mismatches', []):
        shorter = m['clip_frames'] < m['annotated_frames']
        lines.append(f'  warning: {m["video"]}: the clip has {m["clip_frames"]} frames, its '
                     f'annotations {m["annotated_frames"]}' +
                     ('; train, eval and bag refuse it' if shorter else ''))
    if summary['boxes_per_class']:
        lines.append('  boxes per class: ' + ', '.join(
            f'{k} {v}' for k, v in summary['boxes_per_class'].items()))
    ppf = summary['pedestrians_per_annotated_frame']
    if ppf is not None:
        lines.append(f'  pedestrians per annotated frame: {ppf:.2f} (PIE paper: 2.12)')
    return '\n'.join(lines)
