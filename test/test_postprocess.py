"""Thresholding and class-wise NMS."""

from pedmtl_ros.model.box_coding import box_iou
from pedmtl_ros.model.postprocess import batched_nms, nms, postprocess
import pytest
import torch

BOXES = torch.tensor([[0.0, 0.0, 10.0, 10.0], [1.0, 1.0, 11.0, 11.0], [50.0, 50.0, 60.0, 60.0],
                      [0.0, 0.0, 10.0, 10.0]])
SCORES = torch.tensor([0.9, 0.8, 0.7, 0.6])


def test_nms_suppresses_overlaps_above_threshold():
    assert nms(BOXES, SCORES, 0.5).tolist() == [0, 2]


def _greedy(boxes, scores, threshold):
    # the definition, box by box: keep the best left, drop what overlaps it above threshold
    left = sorted(range(len(scores)), key=lambda i: -float(scores[i]))
    kept = []
    while left:
        best = left.pop(0)
        kept.append(best)
        left = [i for i in left if box_iou(boxes[best:best + 1], boxes[i:i + 1]).item()
                <= threshold]
    return kept


def test_nms_matches_the_greedy_definition_on_random_boxes():
    generator = torch.Generator().manual_seed(3)
    for count, threshold in ((1, 0.5), (12, 0.3), (40, 0.45), (40, 0.0)):
        xy = torch.rand(count, 2, generator=generator) * 60
        wh = torch.rand(count, 2, generator=generator) * 30 + 1
        boxes = torch.cat([xy, xy + wh], 1)
        scores = torch.rand(count, generator=generator)
        assert nms(boxes, scores, threshold).tolist() == _greedy(boxes, scores, threshold)


def test_nms_threshold_one_suppresses_nothing():
    # box 3 equals box 0 (IoU exactly 1): only IoU > threshold suppresses
    assert sorted(nms(BOXES, SCORES, 1.0).tolist()) == [0, 1, 2, 3]


def test_batched_nms_keeps_overlapping_boxes_of_other_classes():
    labels = torch.tensor([0, 1, 0, 0])
    assert sorted(batched_nms(BOXES, SCORES, labels, 0.5).tolist()) == [0, 1, 2]


def test_postprocess_thresholds_and_reports_cells():
    a, h, w, c = 2, 3, 4, 2
    boxes = torch.zeros(1, a, h, w, 4)
    boxes[..., 2:] = 1.0
    boxes[0, 1, 2, 3] = torch.tensor([10.0, 10.0, 20.0, 20.0])
    objectness = torch.zeros(1, a, h, w)
    objectness[0, 1, 2, 3] = 0.9
    objectness[0, 0, 0, 0] = 0.2
    probs = torch.full((1, a, h, w, c), 0.5)
    probs[0, 1, 2, 3] = torch.tensor([0.1, 0.9])
    dets = postprocess({'boxes': boxes, 'objectness': objectness, 'class_probs': probs},
                       conf_threshold=0.25, nms_threshold=0.45)[0]
    assert dets.cells.tolist() == [[2, 3, 1]]  # (row, col, anchor)
    assert dets.labels.tolist() == [1]
    assert dets.scores.tolist() == pytest.approx([0.81])


def test_postprocess_rejects_bad_thresholds():
    with pytest.raises(ValueError, match='thresholds must lie in'):
        postprocess({'boxes': torch.zeros(1, 1, 1, 1, 4)}, conf_threshold=1.5)
