"""
Metrics for intention and detection, with the trivial baseline always beside them.

PIE's intention test set is 82% positive, so accuracy and F1 alone flatter any model: every
report here carries AUC, balanced accuracy, per-class recall and the always-"cross" baseline
on the same windows.
"""

import numpy as np


def roc_curve(labels, scores):
    """
    Compute the ROC curve.

    :param labels: ``[N]`` 0/1
    :param scores: ``[N]`` higher means more likely 1
    :returns: ``(fpr, tpr)`` arrays from (0, 0) to (1, 1), one point per distinct score
    :raises ValueError: when both classes are not present
    """
    labels = np.asarray(labels, dtype=np.int64)
    scores = np.asarray(scores, dtype=np.float64)
    pos, neg = int(labels.sum()), int((1 - labels).sum())
    if pos == 0 or neg == 0:
        raise ValueError('ROC needs both classes')
    order = np.argsort(-scores, kind='stable')
    s, y = scores[order], labels[order]
    distinct = np.flatnonzero(np.diff(s)) if len(s) > 1 else np.array([], dtype=np.int64)
    ends = np.concatenate([distinct, [len(s) - 1]])
    tp = np.cumsum(y)[ends]
    fp = (ends + 1) - tp
    return np.concatenate([[0.0], fp / neg]), np.concatenate([[0.0], tp / pos])


def auc(labels, scores):
    """
    Compute the area under the ROC curve (ties count one half).

    :param labels: ``[N]`` 0/1
    :param scores: ``[N]``
    :returns: the AUC, or NaN when one class is absent
    """
    try:
        fpr, tpr = roc_curve(labels, scores)
    except ValueError:
        return float('nan')
    return float(np.trapezoid(tpr, fpr))


def binary_metrics(labels, scores, threshold=0.5, groups=None):
    """
    Score binary predictions.

    :param labels: ``[N]`` 0/1 ground truth (1 = crossing)
    :param scores: ``[N]`` predicted probabilities of 1
    :param threshold: predict 1 at or above this
    :param groups: ``[N]`` the pedestrian of each window, for 95% intervals (or ``None``)
    :returns: a dict with ``count``, ``positive_rate``, ``accuracy``, ``f1``, ``auc``,
        ``balanced_accuracy``, ``recall_cross``, ``recall_not_cross``, ``precision``,
        ``trivial_accuracy`` and ``trivial_f1`` (always predicting 1); with ``groups``, also
        ``ci95``: :func:`bootstrap_ci` over the pedestrians (NaN bounds without windows)
    """
    y = np.asarray(labels, dtype=np.int64)
    p = (np.asarray(scores, dtype=np.float64) >= threshold).astype(np.int64)
    n = len(y)
    tp = int(((p == 1) & (y == 1)).sum())
    tn = int(((p == 0) & (y == 0)).sum())
    fp = int(((p == 1) & (y == 0)).sum())
    fn = int(((p == 0) & (y == 1)).sum())

    def ratio(a, b):
        return a / b if b else float('nan')

    recall_pos, recall_neg = ratio(tp, tp + fn), ratio(tn, tn + fp)
    precision = ratio(tp, tp + fp)
    f1 = ratio(2 * tp, 2 * tp + fp + fn)
    rate = ratio(int(y.sum()), n)
    metrics = {'count': n, 'positive_rate': rate, 'accuracy': ratio(tp + tn, n), 'f1': f1,
               'auc': auc(y, scores), 'balanced_accuracy': (recall_pos + recall_neg) / 2,
               'recall_cross': recall_pos, 'recall_not_cross': recall_neg,
               'precision': precision, 'trivial_accuracy': rate,
               'trivial_f1': ratio(2 * rate, 1 + rate) if n else rate}
    if groups is not None:
        nan = [float('nan')] * 2
        metrics['ci95'] = (bootstrap_ci(y, scores, groups, threshold=threshold) if n else
                           {'auc': nan, 'balanced_accuracy': nan, 'groups': 0})
    return metrics


def _check_bootstrap(labels, score_lists, groups, level):
    if not all(len(labels) == len(s) for s in score_lists) or len(labels) != len(groups):
        raise ValueError('labels, scores and groups differ in length: ' + ', '.join(
            str(len(v)) for v in (labels, *score_lists, groups)))
    if not len(labels):
        raise ValueError('no windows to bootstrap')
    if not 0.0 < level < 1.0:
        raise ValueError(f'level must be in (0, 1), got {level}')


def _resampled_rows(groups, rounds, seed, labels):
    """
    Draw the bootstrap's rounds: as many groups as there are, with replacement.

    :param groups: ``[N]`` hashable group keys
    :param rounds: how many rounds
    :param seed: the resampling seed
    :param labels: ``[N]`` 0/1 int array: a round whose windows hold one class only is left
        out (neither AUC nor balanced accuracy is defined there)
    :returns: ``(G, rows)``: the number of groups, and a generator of ``[M]`` window indices
        per kept round (all the windows of each drawn group)
    """
    keys = {}
    index = np.array([keys.setdefault(g, len(keys)) for g in groups])
    members = [np.flatnonzero(index == g) for g in range(len(keys))]

    def draw():
        rng = np.random.default_rng(seed)
        for _ in range(rounds):
            chosen = rng.integers(0, len(members), len(members))
            rows = np.concatenate([members[g] for g in chosen])
            positive = labels[rows] == 1
            if positive.any() and not positive.all():
                yield rows
    return len(members), draw()


def _balanced_accuracy(labels, predicted):
    pos = labels == 1
    hit = predicted == pos
    return (hit[pos].mean() + hit[~pos].mean()) / 2


def _percentiles(values, level):
    if not values:
        return [float('nan'), float('nan')]
    tail = (1.0 - level) / 2 * 100
    return [float(v) for v in np.percentile(values, [tail, 100 - tail])]


def bootstrap_ci(labels, scores, groups, rounds=1000, level=0.95, seed=0, threshold=0.5):
    """
    Bound AUC and balanced accuracy by resampling whole groups (pedestrians) with replacement.

    A pedestrian's windows share one label and overlap in time, so they are not independent
    samples: resampling windows would give intervals far too narrow. Each round draws as many
    groups as there are, with replacement, and scores all their windows; rounds that draw a
    single class are left out of the AUC's percentiles.

    :param labels: ``[N]`` 0/1 ground truth
    :param scores: ``[N]`` predicted probabilities of 1
    :param groups: ``[N]`` hashable group keys (for example ``(video, pedestrian id)``)
    :param rounds: bootstrap rounds
    :param level: the interval's coverage
    :param seed: the resampling seed
    :param threshold: predict 1 at or above this (for balanced accuracy)
    :returns: ``{'auc': [low, high], 'balanced_accuracy': [low, high], 'groups': G}``, NaN
        bounds when no round has both classes
    :raises ValueError: when the lengths differ, there are no windows, or ``level`` is not
        in (0, 1)
    """
    _check_bootstrap(labels, [scores], groups, level)
    labels = np.asarray(labels, dtype=np.int64)
    scores = np.asarray(scores, dtype=np.float64)
    predicted = scores >= threshold
    count, draws = _resampled_rows(groups, rounds, seed, labels)
    aucs, balanced = [], []
    for rows in draws:
        y = labels[rows]
        aucs.append(auc(y, scores[rows]))
        balanced.append(_balanced_accuracy(y, predicted[rows]))
    return {'auc': _percentiles(aucs, level),
            'balanced_accuracy': _percentiles(balanced, level), 'groups': count}


def paired_bootstrap(labels, scores_a, scores_b, groups, rounds=1000, level=0.95, seed=0,
                     threshold=0.5):
    """
    Compare two models scored on the same windows, resampling the same pedestrians for both.

    Two models' errors on one pedestrian are correlated, so the interval of their difference
    is far narrower than their two intervals side by side suggest. Each round draws groups as
    :func:`bootstrap_ci` does and takes the difference B - A on the rows drawn.

    :param labels: ``[N]`` 0/1 ground truth
    :param scores_a: ``[N]`` model A's probabilities of 1
    :param scores_b: ``[N]`` model B's, on the same windows in the same order
    :param groups: ``[N]`` hashable group keys
    :param rounds: bootstrap rounds
    :param level: the interval's coverage
    :param seed: the resampling seed
    :param threshold: predict 1 at or above this (for balanced accuracy)
    :returns: for ``auc`` and ``balanced_accuracy`` each, ``{'a', 'b', 'difference' (b - a
        on all windows), 'interval' ([low, high] of the difference at ``level``),
        'share_not_better' (the
        share of rounds in which B does not beat A)}``; and ``groups``, ``rounds`` (those
        with both classes)
    :raises ValueError: when the lengths differ, there are no windows, or ``level`` is not
        in (0, 1)
    """
    _check_bootstrap(labels, [scores_a, scores_b], groups, level)
    labels = np.asarray(labels, dtype=np.int64)
    scores = [np.asarray(s, dtype=np.float64) for s in (scores_a, scores_b)]
    predicted = [s >= threshold for s in scores]
    metrics = {'auc': lambda rows, m: auc(labels[rows], scores[m][rows]),
               'balanced_accuracy': lambda rows, m: _balanced_accuracy(labels[rows],
                                                                       predicted[m][rows])}
    count, draws = _resampled_rows(groups, rounds, seed, labels)
    differences = {name: [] for name in metrics}
    for rows in draws:
        for name, metric in metrics.items():
            differences[name].append(metric(rows, 1) - metric(rows, 0))
    everything = np.arange(len(labels))
    result = {'groups': count, 'rounds': len(differences['auc'])}
    for name, metric in metrics.items():
        a, b = float(metric(everything, 0)), float(metric(everything, 1))
        values = differences[name]
        result[name] = {'a': a, 'b': b, 'difference': b - a,
                        'interval': _percentiles(values, level),
                        'share_not_better': float(np.mean(np.asarray(values) <= 0))
                        if values else float('nan')}
    return result


def average_precision(scores, matched, num_truth):
    """
    Compute VOC all-point average precision.

    :param scores: ``[D]`` detection scores
    :param matched: ``[D]`` 1 when the detection matched an unmatched ground truth, 0 for a
        false positive, -1 for a detection of an ignored box (left out)
    :param num_truth: the number of ground-truth boxes (ignored boxes not counted)
    :returns: AP in [0, 1], or NaN without ground truth
    """
    if num_truth == 0:
        return float('nan')
    matched = np.asarray(matched, dtype=np.float64)
    kept = matched >= 0
    order = np.argsort(-np.asarray(scores, dtype=np.float64)[kept], kind='stable')
    hits = matched[kept][order]
    tp = np.cumsum(hits)
    fp = np.cumsum(1 - hits)
    recall = tp / num_truth
    precision = tp / np.maximum(tp + fp, 1e-12)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]).sum())


def assign_detections(det_boxes, det_scores, gt_boxes, iou_threshold=0.5):
    """
    Give each ground-truth box the detection matched to it (VOC's greedy rule).

    In falling score order, each detection takes the free ground-truth box it overlaps most,
    where that IoU reaches ``iou_threshold``.

    :param det_boxes: ``[K, 4]`` xyxy pixels
    :param det_scores: ``[K]``
    :param gt_boxes: ``[M, 4]`` xyxy pixels
    :param iou_threshold: the IoU a match needs
    :returns: ``[M]`` int, each ground-truth box's detection index, -1 where none matched
    """
    from pedmtl_ros.tracking import iou_matrix
    det_boxes = np.asarray(det_boxes, dtype=np.float64).reshape(-1, 4)
    gt_boxes = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    match = np.full(len(gt_boxes), -1, dtype=np.int64)
    if len(det_boxes) and len(gt_boxes):
        iou = iou_matrix(det_boxes, gt_boxes)  # [K, M]
        for d in np.argsort(-np.asarray(det_scores), kind='stable'):
            free = np.where(match >= 0, -1.0, iou[d])
            best = int(np.argmax(free))
            if free[best] >= iou_threshold:
                match[best] = d
    return match


def match_detections(det_boxes, det_scores, gt_boxes, iou_threshold=0.5, ignore_boxes=None):
    """
    Greedily match one image's detections of a class to its ground truth (VOC rule).

    A detection that matches no ground truth but overlaps an ignored box (a fully occluded
    pedestrian, as KITTI's DontCare) by ``iou_threshold`` is neither a hit nor a false
    positive.

    :param det_boxes: ``[D, 4]`` xyxy
    :param det_scores: ``[D]``
    :param gt_boxes: ``[G, 4]`` xyxy
    :param iou_threshold: the IoU a match needs
    :param ignore_boxes: ``[I, 4]`` xyxy boxes that neither need a detection nor punish one
    :returns: ``[D]`` 1 (hit), 0 (false positive) or -1 (ignored), in the order of
        ``det_boxes``
    """
    from pedmtl_ros.tracking import iou_matrix
    det_boxes = np.asarray(det_boxes, dtype=np.float64).reshape(-1, 4)
    gt_boxes = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
    matched = np.zeros(len(det_boxes), dtype=np.int64)
    if not len(det_boxes):
        return matched
    owners = assign_detections(det_boxes, det_scores, gt_boxes, iou_threshold)  # [G]
    matched[owners[owners >= 0]] = 1
    if ignore_boxes is not None and len(ignore_boxes):
        ignored = iou_matrix(det_boxes, np.asarray(ignore_boxes, np.float64).reshape(-1, 4))
        matched[(matched == 0) & (ignored.max(axis=1) >= iou_threshold)] = -1
    return matched


def match_in_height_range(det_boxes, det_scores, gt_boxes, low, high, iou_threshold=0.5,
                          ignore_boxes=None):
    """
    Match detections for AP over the ground truth of heights in ``[low, high)`` (as COCO).

    Ground truth outside the range becomes ignored boxes, and a detection that matches nothing
    and is itself outside the range is ignored too, so each range is scored on its own objects.

    :param det_boxes: ``[D, 4]`` xyxy pixels
    :param det_scores: ``[D]``
    :param gt_boxes: ``[G, 4]`` xyxy pixels
    :param low: the least height in pixels
    :param high: the height in pixels the range stops below
    :param iou_threshold: the IoU a match needs
    :param ignore_boxes: ``[I, 4]`` boxes ignored whatever their height
    :returns: ``[D]`` 1 (hit), 0 (false positive) or -1 (ignored)
    :raises ValueError: when ``high <= low``
    """
    if not high > low:
        raise ValueError(f'height range needs high > low, got [{low}, {high})')
    det_boxes = np.asarray(det_boxes, dtype=np.float64).reshape(-1, 4)
    gt_boxes = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)

    def inside(boxes):
        heights = boxes[:, 3] - boxes[:, 1]
        return (heights >= low) & (heights < high)

    extra = np.zeros((0, 4)) if ignore_boxes is None else np.asarray(
        ignore_boxes, dtype=np.float64).reshape(-1, 4)
    keep = inside(gt_boxes)
    matched = match_detections(det_boxes, det_scores, gt_boxes[keep], iou_threshold,
                               np.concatenate([extra, gt_boxes[~keep]]))
    matched[(matched == 0) & ~inside(det_boxes)] = -1
    return matched


class APTable:
    """
    One class's detections, accumulated image by image, for AP at several IoU thresholds.

    Each threshold gets the AP over all ground truth and over each box-height range (as
    :func:`match_in_height_range`). A lower threshold counts a found but loosely placed box as
    a hit, so the table tells missed objects from imprecise boxes.
    """

    def __init__(self, ious=(0.5,), height_bins=()):
        """
        Start an empty table.

        :param ious: the IoU thresholds, each in (0, 1]
        :param height_bins: ``(name, low, high)`` height ranges in pixels
        :raises ValueError: for no threshold or one outside (0, 1]
        """
        if not ious or not all(0.0 < iou <= 1.0 for iou in ious):
            raise ValueError(f'AP thresholds must lie in (0, 1], got {tuple(ious)}')
        self.ious = tuple(ious)
        self.bins = tuple(height_bins)
        self.scores = {iou: {name: [] for name in self._names()} for iou in self.ious}
        self.hits = {iou: {name: [] for name in self._names()} for iou in self.ious}
        self.boxes = dict.fromkeys(self._names(), 0)

    def _names(self):
        return ('all',) + tuple(name for name, _, _ in self.bins)

    def add(self, det_boxes, det_scores, gt_boxes, ignore_boxes=None):
        """
        Add one image's detections and ground truth of the class.

        :param det_boxes: ``[D, 4]`` xyxy pixels
        :param det_scores: ``[D]``
        :param gt_boxes: ``[G, 4]`` xyxy pixels
        :param ignore_boxes: ``[I, 4]`` boxes that neither need a detection nor punish one
        """
        det_scores = np.asarray(det_scores, dtype=np.float64).reshape(-1)
        gt_boxes = np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 4)
        heights = gt_boxes[:, 3] - gt_boxes[:, 1]
        self.boxes['all'] += len(gt_boxes)
        for name, low, high in self.bins:
            self.boxes[name] += int(((heights >= low) & (heights < high)).sum())
        for iou in self.ious:
            matched = {'all': match_detections(det_boxes, det_scores, gt_boxes, iou,
                                               ignore_boxes)}
            for name, low, high in self.bins:
                matched[name] = match_in_height_range(det_boxes, det_scores, gt_boxes, low,
                                                      high, iou, ignore_boxes)
            for name, hits in matched.items():
                self.scores[iou][name].extend(det_scores.tolist())
                self.hits[iou][name].extend(hits.tolist())

    def ap(self, iou, name='all'):
        """
        Compute one entry.

        :param iou: one of the table's thresholds
        :param name: ``all`` or a height range's name
        :returns: the AP, NaN without ground truth
        :raises ValueError: for a threshold or range not in the table
        """
        if iou not in self.scores or name not in self.boxes:
            raise ValueError(f'no AP entry for IoU {iou} and {name!r}: the table has IoU '
                             f'{self.ious} and {self._names()}')
        return average_precision(self.scores[iou][name], self.hits[iou][name],
                                 self.boxes[name])

    def table(self):
        """
        Compute every entry.

        :returns: ``{f'{iou:g}': {name: AP}}``, ``name`` being ``all`` and each height range
        """
        return {f'{iou:g}': {name: self.ap(iou, name) for name in self._names()}
                for iou in self.ious}
