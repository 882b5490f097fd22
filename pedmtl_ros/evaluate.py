"""
Evaluation on the PIE intention protocol (test split), with honest metrics.

Intention: each test window (15 samples of a pedestrian's ``exp_start_point ..
critical_point`` range at the checkpoint's frame rate, stride 1) is scored by the crossing
probability at the grid cell and anchor its ground-truth box is assigned to, the same
assignment the training loss uses; tracking is the annotations' (the paper's oracle). Rows:
all pedestrians, and pedestrians over 120 px (box height, frames below it dropped as
PIEPredict drops them, though PIEPredict measured the width). Every row carries AUC,
balanced accuracy, per-class recall and the always-cross baseline on the same windows.

Detection: VOC all-point AP at IoU 0.5 per class on every sampled test frame.
"""

import json
import math
from pathlib import Path

import numpy as np
from pedmtl_ros.checkpoint import default_checkpoint, load_checkpoint
from pedmtl_ros.compare import window_table
from pedmtl_ros.config import PIE_CLASSES
from pedmtl_ros.data import pie
from pedmtl_ros.data.frames import (default_cache_dir, frame_before, frame_step, FrameCache,
                                    split_videos, video_targets, window_samples)
from pedmtl_ros.errors import InputError
from pedmtl_ros.inference import detections_from_raw, run_frames
from pedmtl_ros.metrics import (APTable, average_precision, binary_metrics,
                                match_detections, roc_curve)
from pedmtl_ros.model.box_coding import encode_targets
from pedmtl_ros.model.multitask import intention_probs
from pedmtl_ros.progress import Progress
import torch

ROWS = (('all peds', 0.0), ('peds > 120 px', 120.0))
# pedestrian AP per ground-truth height in source pixels, [low, high): on mini-PIE at 640x360
# the median visible pedestrian is 26 px tall (PIE's ~80 px at 1920x1080, scaled)
HEIGHT_BINS = (('< 25 px', 0.0, 25.0), ('25-50 px', 25.0, 50.0), ('>= 50 px', 50.0, math.inf))
# the IoU thresholds of the pedestrians' AP table: 0.5 is issue #5's bar; 0.3 counts a found but
# loosely placed box, so the two tell imprecise boxes from missed pedestrians; 0.75 is strict
AP_IOUS = (0.3, 0.5, 0.75)


def parse_layers(text):
    """
    Parse ``18`` or ``17..20``.

    :param text: the ``--layer`` value
    :returns: a list of layer numbers
    :raises ValueError: for another form
    """
    try:
        if '..' in text:
            first, last = (int(v) for v in text.split('..'))
            return list(range(first, last + 1))
        return [int(text)]
    except ValueError:
        raise ValueError(f'--layer must be N or A..B, got {text!r}') from None


@torch.no_grad()
def evaluate(root, checkpoint=None, split='test', batch=8, device='cpu', cache_dir=None,
             conf_threshold=0.01, nms_threshold=0.45, progress=True, precision='fp32'):
    """
    Evaluate a checkpoint.

    :param root: a PIE-layout dataset root
    :param checkpoint: the checkpoint (default: the shipped demo weights)
    :param split: the protocol split (``test``)
    :param batch: frames per trunk batch
    :param device: ``cpu`` or ``cuda``
    :param cache_dir: the frame cache (default ``~/.cache/pedmtl_ros``)
    :param conf_threshold: the lowest detection score kept for AP
    :param nms_threshold: the NMS IoU threshold of the detections scored for AP (as the
        node's ``nms_threshold``)
    :param progress: draw progress bars
    :param precision: the detector's arithmetic: ``fp32`` (the checkpoint as it is) or
        ``bf16`` (the detector as the optimized engine runs it in bfloat16,
        :func:`~pedmtl_ros.engine.prepare_detector`, the ConvLSTM float32: as the node runs
        with ``precision:=bf16``)
    :returns: a JSON-ready dict: ``accuracy``, ``f1``, ``auc``, ``balanced_accuracy``,
        ``trivial_accuracy``, ``trivial_f1`` (the all-peds row), ``rows`` (each row's
        metrics, with ``ci95``: 95% intervals of AUC and balanced accuracy over its
        pedestrians, from :func:`~pedmtl_ros.metrics.bootstrap_ci`, and ``windows``: every
        window's key, label and score, from :func:`~pedmtl_ros.compare.window_table`),
        ``map50`` (per class
        and ``mean``; fully occluded pedestrians are ignored boxes, counted in
        ``map50_ignored_boxes``), ``pedestrian_ap50_by_height`` (AP and ground-truth count per
        :data:`HEIGHT_BINS` range), ``pedestrian_ap_by_iou`` (AP over all pedestrians and
        per height range at each :data:`AP_IOUS` threshold, keyed ``'0.3'`` and so on),
        ``roc`` (all-peds curve), and facts
    :raises InputError: when the split has no clips with annotations
    :raises ValueError: for an unknown precision
    """
    from pedmtl_ros.engine import detector_dtype, prepare_detector
    from pedmtl_ros.train import assignment_order
    dtype = detector_dtype(precision)
    path = Path(checkpoint) if checkpoint else default_checkpoint()
    loaded = load_checkpoint(path, device)
    model, fps = loaded['model'], loaded['fps']
    detector = model.detector
    if dtype != torch.float32:  # as the optimized engine runs it, at this batch size
        import copy
        detector = copy.deepcopy(detector)
        prepare_detector(detector, dtype, (batch, 3) + tuple(detector.input_size), device)
    dataset = pie.PieDataset(root)
    step, seq = frame_step(fps), model.config.seq_len
    cache = FrameCache(dataset, cache_dir or default_cache_dir(), model.detector.input_size,
                       fps)
    videos = [video_targets(dataset, *sv) for sv in split_videos(dataset, split)]
    if not videos:
        raise InputError(str(root), f'no {split} videos with clips and annotations')
    ped_class = model.config.pedestrian_class
    num_classes = model.detector.num_classes
    det_scores = {c: [] for c in range(num_classes)}
    det_hits = {c: [] for c in range(num_classes)}
    truth_count = dict.fromkeys(range(num_classes), 0)
    ignored = 0  # fully occluded pedestrians: no detection needed, none punished
    # the pedestrians' AP at each threshold of AP_IOUS, over all and by height
    ped_table = APTable(AP_IOUS, HEIGHT_BINS)
    # windows per row: (video, end frame, ped id, label)
    rows = {name: window_samples(dataset, videos, split, step, seq, min_height)
            for name, min_height in ROWS}
    ends = {(v, f) for windows in rows.values() for v, f, _, _ in windows}
    probs = {}
    total = sum(len(cache.frames(v.set_id, v.video_id)) for v in videos)
    bar = Progress(f'evaluating {path.name}', total) if progress else None
    for vi, video in enumerate(videos):
        frames = cache.frames(video.set_id, video.video_id)
        taps = []
        for start in range(0, len(frames), batch):
            chunk = frames[start:start + batch]
            tap, raw = run_frames(detector, chunk, device,
                                  None if dtype == torch.float32 else dtype)
            taps.append(tap.float().cpu())  # the ConvLSTM is float32
            for b in range(len(chunk)):
                frame = (start + b) * step
                gt = video.boxes.get(frame)
                if gt is None:
                    continue
                found = detections_from_raw(raw[b:b + 1], model.detector,
                                            (video.height, video.width), conf_threshold,
                                            nms_threshold)
                gt_px = gt * np.array([video.width, video.height] * 2)
                hidden = video.hidden[frame]
                ignored += int(hidden.sum())
                for c in range(num_classes):
                    mine = (found.labels == c).cpu().numpy()
                    of_class = video.labels[frame] == c
                    truth = gt_px[of_class & ~hidden]
                    truth_count[c] += len(truth)
                    scores = found.scores.cpu().numpy()[mine]
                    boxes = found.boxes.cpu().numpy()[mine]
                    det_scores[c].extend(scores.tolist())
                    det_hits[c].extend(match_detections(
                        boxes, scores, truth, ignore_boxes=gt_px[of_class & hidden]).tolist())
                    if c == ped_class:
                        ped_table.add(boxes, scores, truth, gt_px[of_class & hidden])
            if bar:
                bar.update(len(chunk))
        taps = torch.cat(taps)
        wanted = sorted(f for v, f in ends if v == vi)
        for start in range(0, len(wanted), batch):
            chunk = wanted[start:start + batch]
            window = torch.stack([taps[f // step - seq + 1:f // step + 1] for f in chunk])
            # a head with motion input: each window's frame before its first as well
            before = torch.stack([taps[frame_before(f, step, seq) // step] for f in chunk]) \
                if model.intent.motion else None
            p = intention_probs(model.intent(window.to(device), None if before is None else
                                             before.to(device)).float()).cpu()
            for f, pf in zip(chunk, p):
                probs[(vi, f)] = pf  # [A, H, W]
    if bar:
        bar.close()
    result = {'checkpoint': str(path), 'split': split, 'nms_threshold': nms_threshold,
              'precision': precision,
              'fps': fps, 'seq_len': seq,
              'tap_layer': model.config.tap_layer, 'model': model.config.name,
              'association': 'ground-truth box -> its responsible (i, j, k) (oracle tracking)',
              'anchor_assignment': model.config.anchor_assignment,
              'rows': {}}
    anchors = model.detector.anchors
    free = model.config.anchor_assignment == 'free'
    slots = {}  # (video, frame): each box's (anchor, row, col), in the annotations' order

    def frame_slots(v, f):
        # the cells and anchors training gave the frame's boxes (with ``best`` each box's
        # own, whatever the others), once a frame: both rows and every pedestrian read them
        if (v, f) not in slots:
            video = videos[v]
            order = assignment_order(video.hidden[f])
            coded = encode_targets(torch.from_numpy(video.boxes[f][order]),
                                   model.detector.grid, anchors, free)
            found = torch.stack([coded['anchor'], coded['row'], coded['col']], 1).tolist()
            slots[(v, f)] = [None] * len(order)
            for index, slot in zip(order.tolist(), found):
                slots[(v, f)][index] = slot
        return slots[(v, f)]

    for name, windows in rows.items():
        labels, scores, groups = [], [], []
        for v, f, ped_id, label in windows:
            k, i, j = frame_slots(v, f)[videos[v].ped_ids[f].index(ped_id)]
            scores.append(float(probs[(v, f)][k, i, j]))
            labels.append(label)
            groups.append((v, ped_id))
        metrics = binary_metrics(labels, scores, groups=groups)
        # every window's key, label and score: two evaluations pair on them (pedmtl compare)
        metrics['windows'] = window_table(
            [(f'{videos[v].set_id}/{videos[v].video_id}', f, ped_id) for v, f, ped_id, _ in
             windows], labels, scores)
        result['rows'][name] = metrics
        if name == ROWS[0][0]:
            result.update({k: metrics[k] for k in ('accuracy', 'f1', 'auc',
                                                   'balanced_accuracy', 'trivial_accuracy',
                                                   'trivial_f1')})
            try:
                fpr, tpr = roc_curve(labels, scores)
                result['roc'] = {'fpr': fpr.tolist(), 'tpr': tpr.tolist()}
            except ValueError:
                result['roc'] = None
    aps = {PIE_CLASSES[c] if c < len(PIE_CLASSES) else f'class_{c}':
           average_precision(det_scores[c], det_hits[c], truth_count[c])
           for c in range(num_classes)}
    finite = [a for a in aps.values() if np.isfinite(a)]
    aps['mean'] = float(np.mean(finite)) if finite else float('nan')
    result['map50'] = aps
    result['map50_ignored_boxes'] = ignored
    result['pedestrian_ap50'] = aps[PIE_CLASSES[ped_class]]
    result['pedestrian_ap50_by_height'] = {
        name: {'ap50': ped_table.ap(0.5, name), 'boxes': ped_table.boxes[name]}
        for name, _, _ in HEIGHT_BINS}
    result['pedestrian_ap_by_iou'] = ped_table.table()
    return result


def format_result(result):
    """
    Render an evaluation as text (accuracy always beside its baselines).

    :param result: the dict of :func:`evaluate`
    :returns: a multi-line string
    """
    lines = [f'{result["checkpoint"]}: {result["model"]}, tap conv {result["tap_layer"]}, '
             f'{result["seq_len"]} frames at {result["fps"]:g} fps, {result["split"]} split',
             f'{"row":<15}{"windows":>8}{"acc":>8}{"F1":>7}{"AUC":>7}{"bal.acc":>9}'
             f'{"rec+":>7}{"rec-":>7}{"always-cross acc":>18}{"F1":>7}']
    for name, m in result['rows'].items():
        lines.append(f'{name:<15}{m["count"]:>8d}{m["accuracy"]:>8.3f}{m["f1"]:>7.3f}'
                     f'{m["auc"]:>7.3f}{m["balanced_accuracy"]:>9.3f}{m["recall_cross"]:>7.3f}'
                     f'{m["recall_not_cross"]:>7.3f}{m["trivial_accuracy"]:>18.3f}'
                     f'{m["trivial_f1"]:>7.3f}')
    intervals = [f'{name} ({m["ci95"]["groups"]} pedestrians) AUC '
                 f'{m["ci95"]["auc"][0]:.3f}-{m["ci95"]["auc"][1]:.3f}, bal.acc '
                 f'{m["ci95"]["balanced_accuracy"][0]:.3f}-'
                 f'{m["ci95"]["balanced_accuracy"][1]:.3f}'
                 for name, m in result['rows'].items() if 'ci95' in m]
    if intervals:
        lines.append('95% intervals, pedestrians resampled: ' + '; '.join(intervals))
    if result.get('map50'):  # the sequential baseline detects nothing of its own
        nms = result.get('nms_threshold')
        lines.append(f'detection AP@0.5{f" (NMS {nms:g})" if nms is not None else ""}: ' +
                     ', '.join(f'{k} {v:.3f}' for k, v in result['map50'].items()))
    if result.get('pedestrian_ap50_by_height'):
        lines.append('pedestrian AP@0.5 by box height: ' + ', '.join(
            f'{name} {m["ap50"]:.3f} ({m["boxes"]} boxes)'
            for name, m in result['pedestrian_ap50_by_height'].items()))
    if result.get('pedestrian_ap_by_iou'):
        by_iou = result['pedestrian_ap_by_iou']
        names = list(next(iter(by_iou.values())))
        lines.append(f'pedestrian AP by IoU ({" / ".join(names)}): ' + '; '.join(
            f'{iou} ' + ' / '.join(f'{aps[name]:.3f}' for name in names)
            for iou, aps in by_iou.items()))
    return '\n'.join(lines)


def write_roc(result, path):
    """
    Plot the all-peds ROC curve.

    :param result: the dict of :func:`evaluate`
    :param path: the PNG to write
    :returns: the path, or ``None`` without a curve
    """
    from pedmtl_ros.plotting import line_plot
    if not result.get('roc'):
        return None
    roc = result['roc']
    return line_plot(path, {f'AUC {result["auc"]:.3f}': (roc['fpr'], roc['tpr'])},
                     'false positive rate', 'true positive rate', 'intention ROC (all peds)',
                     diagonal=True)


def to_json(result):
    """
    Serialise with NaN as null.

    :param result: the dict of :func:`evaluate`
    :returns: a JSON string
    """
    def clean(value):
        if isinstance(value, float) and not np.isfinite(value):
            return None
        if isinstance(value, dict):
            return {k: clean(v) for k, v in value.items()}
        if isinstance(value, list):
            return [clean(v) for v in value]
        return value
    return json.dumps(clean(result), indent=2)
