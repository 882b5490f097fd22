"""Metric functions against hand-computed cases."""

import math

import numpy as np
from pedmtl_ros.metrics import (APTable, assign_detections, auc, average_precision,
                                binary_metrics, bootstrap_ci, match_detections,
                                match_in_height_range, paired_bootstrap, roc_curve)
import pytest


def test_binary_metrics_hand_computed():
    labels = [1, 1, 1, 1, 0, 0]
    scores = [0.9, 0.8, 0.3, 0.6, 0.7, 0.1]
    m = binary_metrics(labels, scores)
    # predictions 1,1,0,1,1,0: tp 3, fn 1, fp 1, tn 1
    assert m['accuracy'] == pytest.approx(4 / 6)
    assert m['precision'] == pytest.approx(3 / 4)
    assert m['recall_cross'] == pytest.approx(3 / 4)
    assert m['recall_not_cross'] == pytest.approx(1 / 2)
    assert m['f1'] == pytest.approx(2 * 3 / (2 * 3 + 1 + 1))
    assert m['balanced_accuracy'] == pytest.approx((3 / 4 + 1 / 2) / 2)
    # AUC: of 8 (pos, neg) pairs, the positive scores higher in 6
    assert m['auc'] == pytest.approx(6 / 8)
    assert m['trivial_accuracy'] == pytest.approx(4 / 6)
    assert m['trivial_f1'] == pytest.approx(2 * (4 / 6) / (1 + 4 / 6))


def test_trivial_baseline_equals_always_cross_predictions():
    labels = np.array([1] * 82 + [0] * 18)
    scores = np.random.default_rng(0).random(100)
    always = binary_metrics(labels, np.ones(100))
    m = binary_metrics(labels, scores)
    assert m['trivial_accuracy'] == always['accuracy'] == 0.82
    assert m['trivial_f1'] == pytest.approx(always['f1'])
    assert always['balanced_accuracy'] == 0.5


def test_auc_ties_and_degenerate():
    assert auc([1, 0], [0.5, 0.5]) == pytest.approx(0.5)
    assert auc([1, 0, 1], [0.9, 0.1, 0.8]) == 1.0
    assert math.isnan(auc([1, 1], [0.2, 0.3]))
    fpr, tpr = roc_curve([1, 0], [0.6, 0.4])
    assert fpr.tolist() == [0.0, 0.0, 1.0] and tpr.tolist() == [0.0, 1.0, 1.0]


def test_average_precision_hand_computed():
    # ranked hits 1, 0, 1 with 3 truths: precision 1, 1/2, 2/3 at recall 1/3, 1/3, 2/3
    ap = average_precision([0.9, 0.8, 0.7], [1, 0, 1], 3)
    assert ap == pytest.approx(1 / 3 * 1.0 + 1 / 3 * (2 / 3))
    assert average_precision([0.5], [1], 1) == 1.0
    assert math.isnan(average_precision([], [], 0))


def test_match_detections_one_truth_once():
    truth = [[0, 0, 10, 10]]
    dets = [[0, 0, 10, 10], [1, 1, 10, 10], [50, 50, 60, 60]]
    assert match_detections(dets, [0.9, 0.95, 0.5], truth).tolist() == [0, 1, 0]


def test_match_detections_ignored_box_neither_hit_nor_false_positive():
    truth = [[0, 0, 10, 10]]
    hidden = [[100, 100, 120, 140]]
    dets = [[0, 0, 10, 10], [101, 100, 120, 140], [50, 50, 60, 60]]
    matched = match_detections(dets, [0.9, 0.8, 0.7], truth, ignore_boxes=hidden)
    assert matched.tolist() == [1, -1, 0]
    # with no truth at all, a detection of the ignored box is still left out
    assert match_detections(dets[1:2], [0.8], [], ignore_boxes=hidden).tolist() == [-1]


def test_average_precision_skips_ignored_detections():
    # ranked 1, -1, 0, 1 with 2 truths: as if the ignored detection were not there
    ap = average_precision([0.9, 0.85, 0.8, 0.7], [1, -1, 0, 1], 2)
    assert ap == pytest.approx(average_precision([0.9, 0.8, 0.7], [1, 0, 1], 2))
    assert ap == pytest.approx(1 / 2 * 1.0 + 1 / 2 * (2 / 3))


def test_match_in_height_range_scores_only_its_own_heights():
    small, tall = [0, 0, 10, 20], [100, 0, 120, 80]  # 20 px and 80 px tall
    dets = [[0, 0, 10, 20], [100, 0, 120, 80], [200, 0, 210, 20], [300, 0, 320, 80]]
    scores = [0.9, 0.8, 0.7, 0.6]
    # [0, 50): the small truth is a hit, the tall one ignored with its detection; of the two
    # unmatched detections only the small one counts as a false positive
    assert match_in_height_range(dets, scores, [small, tall], 0, 50).tolist() == [1, -1, 0, -1]
    assert match_in_height_range(dets, scores, [small, tall], 50, math.inf).tolist() == \
        [-1, 1, -1, 0]
    hidden = [[200, 0, 210, 20]]
    assert match_in_height_range(dets, scores, [small], 0, 50, ignore_boxes=hidden)[2] == -1
    with pytest.raises(ValueError, match='high > low'):
        match_in_height_range(dets, scores, [small], 50, 50)


def test_ap_table_tells_loose_boxes_from_misses_by_threshold_and_height():
    small, tall = [0, 0, 10, 20], [100, 0, 120, 80]  # 20 px and 80 px tall
    # the small one found at IoU 0.4 (first in rank), the tall one at IoU 0.8
    dets, scores = [[0, 0, 10, 8], [100, 0, 120, 64]], [0.9, 0.8]
    table = APTable((0.3, 0.5, 0.75, 0.85), (('small', 0, 50), ('tall', 50, math.inf)))
    table.add(dets, scores, [small, tall])
    table.add(np.zeros((0, 4)), [], np.zeros((0, 4)))  # an empty image changes nothing
    assert table.boxes == {'all': 2, 'small': 1, 'tall': 1}
    got = table.table()
    assert got['0.3'] == {'all': 1.0, 'small': 1.0, 'tall': 1.0}
    # at 0.5 the small box is a false positive ranked above the hit: precision 1/2 at
    # recall 1/2; in the tall range it is outside the heights and left out
    assert got['0.5'] == {'all': 0.25, 'small': 0.0, 'tall': 1.0}
    assert got['0.75'] == got['0.5']
    assert got['0.85'] == {'all': 0.0, 'small': 0.0, 'tall': 0.0}
    assert table.ap(0.5, 'tall') == 1.0
    with pytest.raises(ValueError, match='no AP entry'):
        table.ap(0.6)
    with pytest.raises(ValueError, match=r'\(0, 1\]'):
        APTable((0.0, 0.5))


def test_bootstrap_ci_resamples_whole_pedestrians():
    rng = np.random.default_rng(0)
    labels = np.array([1] * 12 + [0] * 8)
    scores = np.clip(0.25 * labels + rng.random(20) * 0.75, 0, 1)
    one_each = bootstrap_ci(labels, scores, list(range(20)), rounds=300)
    # the same 20 pedestrians with 50 identical windows each: the same interval, since whole
    # pedestrians are drawn (and AUC and balanced accuracy do not change with repetition)
    repeated = bootstrap_ci(np.repeat(labels, 50), np.repeat(scores, 50),
                            np.repeat(np.arange(20), 50), rounds=300)
    assert repeated == one_each and repeated['groups'] == 20
    low, high = one_each['auc']
    assert low <= auc(labels, scores) <= high and low < high
    # resampling windows as if independent gives a far narrower, overconfident interval
    naive = bootstrap_ci(np.repeat(labels, 50), np.repeat(scores, 50), list(range(1000)),
                         rounds=300)
    assert naive['auc'][1] - naive['auc'][0] < (high - low) / 3


def test_bootstrap_ci_separable_and_misuse():
    ci = bootstrap_ci([1, 1, 0, 0], [0.9, 0.8, 0.2, 0.1], ['a', 'b', 'c', 'd'], rounds=50)
    assert ci['auc'] == [1.0, 1.0] and ci['balanced_accuracy'] == [1.0, 1.0]
    assert all(math.isnan(v) for v in bootstrap_ci([1, 1], [0.5, 0.6], [0, 1])['auc'])
    with pytest.raises(ValueError, match='differ in length'):
        bootstrap_ci([1, 0], [0.5], [0, 1])
    with pytest.raises(ValueError, match='level'):
        bootstrap_ci([1, 0], [0.5, 0.4], [0, 1], level=95)


def test_paired_bootstrap_is_narrower_than_two_intervals_and_signs_the_difference():
    rng = np.random.default_rng(1)
    labels = np.repeat(np.array([1] * 15 + [0] * 15), 4)  # 30 pedestrians, 4 windows each
    groups = np.repeat(np.arange(30), 4)
    # B is A plus a small, consistent push towards the truth: on the same pedestrians
    scores_a = np.clip(0.3 * labels + rng.random(120) * 0.7, 0, 1)
    scores_b = np.clip(scores_a + 0.03 * (2 * labels - 1), 0, 1)
    paired = paired_bootstrap(labels, scores_a, scores_b, groups, rounds=400)
    d = paired['auc']
    assert d['a'] == auc(labels, scores_a) and d['b'] == auc(labels, scores_b)
    assert d['difference'] == d['b'] - d['a'] > 0
    low, high = d['interval']
    assert 0 < low <= d['difference'] <= high and d['share_not_better'] == 0.0
    alone_a = bootstrap_ci(labels, scores_a, groups, rounds=400)['auc']
    alone_b = bootstrap_ci(labels, scores_b, groups, rounds=400)['auc']
    assert alone_a[1] > alone_b[0]  # side by side the two intervals overlap
    assert paired['groups'] == 30 and paired['rounds'] == 400
    # A against itself: a zero difference in every round, never better
    same = paired_bootstrap(labels, scores_a, scores_a, groups, rounds=50)
    assert same['auc']['interval'] == [0.0, 0.0] and same['auc']['share_not_better'] == 1.0
    # swapped, the difference changes sign and B (now the worse) never beats A
    swapped = paired_bootstrap(labels, scores_b, scores_a, groups, rounds=400)
    assert swapped['auc']['difference'] == -d['difference']
    assert swapped['auc']['interval'] == pytest.approx([-high, -low], abs=1e-12)
    assert swapped['auc']['share_not_better'] == 1.0
    assert swapped['balanced_accuracy']['difference'] == \
        -paired['balanced_accuracy']['difference']
    with pytest.raises(ValueError, match='differ in length'):
        paired_bootstrap([1, 0], [0.5, 0.4], [0.5], [0, 1])
    with pytest.raises(ValueError, match='no windows'):
        paired_bootstrap([], [], [], [])


def test_assign_detections_gives_each_box_its_best_free_detection_by_score():
    gt = np.array([[0, 0, 10, 10], [20, 0, 30, 10], [50, 50, 60, 60]], dtype=float)
    det = np.array([[1, 0, 11, 10],  # the first box's, IoU 0.82
                    [0, 0, 10, 10],  # the first box's too, exact but scored lower
                    [21, 0, 31, 10],  # the second box's
                    [40, 40, 45, 45]])  # nobody's
    scores = np.array([0.9, 0.5, 0.8, 0.99])
    assert assign_detections(det, scores, gt).tolist() == [0, 2, -1]
    # a box overlapped under the threshold stays unmatched
    assert assign_detections(det[2:3], scores[2:3], gt, iou_threshold=0.9).tolist() == [-1] * 3
    assert assign_detections(np.zeros((0, 4)), np.zeros(0), gt).tolist() == [-1] * 3
    assert assign_detections(det, scores, np.zeros((0, 4))).tolist() == []


# two pedestrians: P crosses (three windows), N does not (two). A round of the bootstrap that
# has both classes drew both pedestrians, so it scores exactly the windows below, and every
# interval closes on the all-windows value, which is worked out by hand
TWO_LABELS = [1, 1, 1, 0, 0]
TWO_GROUPS = ['P', 'P', 'P', 'N', 'N']
# A, at or above 0.5: P 1 1 0 (recall 2/3), N 1 0 (recall 1/2): balanced 7/12. Of its six
# (P, N) pairs, P scores higher in 4 and ties in 1: AUC 4.5/6. With "above" instead, P would
# be 1 0 0 and N 0 0: balanced 2/3; plain accuracy would be 3/5
TWO_A = [0.9, 0.5, 0.2, 0.5, 0.1]
# B: P 1 1 1, N 0 0: balanced 1, AUC 1
TWO_B = [0.9, 0.7, 0.6, 0.4, 0.1]


def test_binary_metrics_predicts_crossing_at_the_threshold_itself():
    m = binary_metrics(TWO_LABELS, TWO_A)
    assert m['balanced_accuracy'] == pytest.approx(7 / 12)
    assert m['accuracy'] == pytest.approx(3 / 5) and m['auc'] == pytest.approx(4.5 / 6)


def test_bootstrap_ci_of_two_pedestrians_closes_on_the_hand_computed_values():
    ci = bootstrap_ci(TWO_LABELS, TWO_A, TWO_GROUPS, rounds=200)
    assert ci['groups'] == 2
    assert ci['balanced_accuracy'] == pytest.approx([7 / 12, 7 / 12])
    assert ci['auc'] == pytest.approx([0.75, 0.75])
    # binary_metrics' interval is this one, at its threshold
    assert binary_metrics(TWO_LABELS, TWO_A, groups=TWO_GROUPS)['ci95'] == \
        bootstrap_ci(TWO_LABELS, TWO_A, TWO_GROUPS)


def test_paired_bootstrap_of_two_pedestrians_closes_on_the_hand_computed_difference():
    paired = paired_bootstrap(TWO_LABELS, TWO_A, TWO_B, TWO_GROUPS, rounds=200)
    auc_row, balanced = paired['auc'], paired['balanced_accuracy']
    assert (auc_row['a'], auc_row['b']) == (pytest.approx(0.75), pytest.approx(1.0))
    assert auc_row['difference'] == pytest.approx(0.25)
    assert auc_row['interval'] == pytest.approx([0.25, 0.25])
    assert (balanced['a'], balanced['b']) == (pytest.approx(7 / 12), pytest.approx(1.0))
    assert balanced['interval'] == pytest.approx([5 / 12, 5 / 12])
    assert auc_row['share_not_better'] == balanced['share_not_better'] == 0.0
    assert paired['groups'] == 2 and 0 < paired['rounds'] < 200


def test_binary_metrics_with_four_different_counts_and_its_own_threshold():
    # at 0.6: positives 0.9 0.8 0.7 | 0.3 0.45 (tp 3, fn 2); negatives 0.65 | 0.2 0.1 0.4
    # 0.58 (fp 1, tn 4). Of the 25 (positive, negative) pairs the positive is higher in 20
    labels = [1] * 5 + [0] * 5
    scores = [0.9, 0.8, 0.7, 0.3, 0.45, 0.65, 0.2, 0.1, 0.4, 0.58]
    groups = ['P'] * 5 + ['N'] * 5
    m = binary_metrics(labels, scores, threshold=0.6, groups=groups)
    assert (m['count'], m['positive_rate']) == (10, 0.5)
    assert m['accuracy'] == pytest.approx(0.7) and m['precision'] == pytest.approx(0.75)
    assert m['recall_cross'] == pytest.approx(0.6) and m['recall_not_cross'] == pytest.approx(0.8)
    assert m['f1'] == pytest.approx(6 / 9) and m['balanced_accuracy'] == pytest.approx(0.7)
    assert m['auc'] == pytest.approx(0.8) and m['trivial_f1'] == pytest.approx(2 / 3)
    # the interval is taken at the same threshold (at 0.5 balanced accuracy would be 0.6)
    assert m['ci95']['balanced_accuracy'] == pytest.approx([0.7, 0.7])
    assert m['ci95']['auc'] == pytest.approx([0.8, 0.8]) and m['ci95']['groups'] == 2


def test_binary_metrics_of_no_windows_is_nan_with_an_empty_interval():
    m = binary_metrics([], [], groups=[])
    assert m['count'] == 0
    for key in ('positive_rate', 'accuracy', 'f1', 'auc', 'balanced_accuracy', 'precision',
                'trivial_accuracy', 'trivial_f1'):
        assert math.isnan(m[key]), key
    assert m['ci95']['groups'] == 0 and set(m['ci95']) == {'auc', 'balanced_accuracy', 'groups'}
    assert all(math.isnan(v) for v in m['ci95']['auc'] + m['ci95']['balanced_accuracy'])
    assert len(m['ci95']['auc']) == len(m['ci95']['balanced_accuracy']) == 2


def test_average_precision_takes_the_precision_envelope():
    # ranked misses first: precision 0, 1/2, 2/3 at recall 0, 1/2, 1. VOC's AP takes, at each
    # recall, the best precision at that recall or beyond: 2/3 at both steps
    assert average_precision([0.9, 0.8, 0.7], [0, 1, 1], 2) == pytest.approx(2 / 3)
    # beyond the last hit the envelope is 0: a late miss costs nothing
    assert average_precision([0.9, 0.8], [1, 0], 1) == pytest.approx(1.0)
    # half the truths found, in first place
    assert average_precision([0.9], [1], 2) == pytest.approx(0.5)


def test_roc_curve_needs_both_classes():
    for labels in ([1, 1], [0, 0]):
        with pytest.raises(ValueError, match='^ROC needs both classes$'):
            roc_curve(labels, [0.2, 0.3])
    # one window of each class at one score: a single step from (0, 0) to (1, 1)
    fpr, tpr = roc_curve([1, 0], [0.5, 0.5])
    assert fpr.tolist() == [0.0, 1.0] and tpr.tolist() == [0.0, 1.0]
