"""Region box coding against Darknet's get_region_box arithmetic."""

import math

from pedmtl_ros.model.box_coding import (box_iou, decode_region, encode_targets,
                                         generalized_iou, paired_iou, shared_slots,
                                         split_region)
import torch

ANCHORS = ((1.0, 2.0), (3.0, 1.5))


def test_decode_region_matches_hand_computation():
    a, c, h, w = 2, 3, 4, 5
    raw = torch.randn(1, a * (5 + c), h, w)
    out = decode_region(raw, ANCHORS, (100.0, 200.0))
    k, i, j = 1, 2, 3
    tx, ty, tw, th, to = raw[0, k * (5 + c):k * (5 + c) + 5, i, j].tolist()
    cx = (j + 1 / (1 + math.exp(-tx))) / w * 200
    cy = (i + 1 / (1 + math.exp(-ty))) / h * 100
    bw = math.exp(tw) * 3.0 / w * 200
    bh = math.exp(th) * 1.5 / h * 100
    box = out['boxes'][0, k, i, j].tolist()
    for got, want in zip(box, [cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2]):
        assert abs(got - want) < 1e-3
    assert abs(out['objectness'][0, k, i, j].item() - 1 / (1 + math.exp(-to))) < 1e-6
    logits = raw[0, k * (5 + c) + 5:(k + 1) * (5 + c), i, j]
    torch.testing.assert_close(out['class_probs'][0, k, i, j], torch.softmax(logits, 0))


def test_split_region_views_anchor_major_layout():
    raw = torch.arange(2 * 7 * 1 * 1, dtype=torch.float32).view(1, 14, 1, 1)
    view = split_region(raw, 2)
    assert view.shape == (1, 2, 7, 1, 1)
    assert view[0, 1, 0, 0, 0].item() == 7.0  # anchor 1 starts at channel 7


def test_encode_targets_inverts_decode():
    boxes = torch.tensor([[0.10, 0.20, 0.30, 0.70], [0.55, 0.05, 0.95, 0.25]])
    grid = (4, 5)
    coded = encode_targets(boxes, grid, ANCHORS)
    raw = torch.full((1, 2 * 6, 4, 5), -20.0)
    for m in range(2):
        k, i, j = coded['anchor'][m], coded['row'][m], coded['col'][m]
        t = coded['txy'][m]
        raw[0, k * 6 + 0, i, j] = torch.logit(t[0])
        raw[0, k * 6 + 1, i, j] = torch.logit(t[1])
        raw[0, k * 6 + 2:k * 6 + 4, i, j] = coded['twh'][m]
        decoded = decode_region(raw, ANCHORS, (1.0, 1.0))['boxes'][0, k, i, j]
        torch.testing.assert_close(decoded, boxes[m], atol=1e-5, rtol=0)
    # the tall box takes the tall anchor, the wide one the wide anchor
    assert coded['anchor'].tolist() == [0, 1]


def test_box_iou_known_values():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[1.0, 1.0, 3.0, 3.0], [0.0, 0.0, 2.0, 2.0], [5.0, 5.0, 6.0, 6.0]])
    torch.testing.assert_close(box_iou(a, b), torch.tensor([[1 / 7, 1.0, 0.0]]))


def test_paired_and_generalized_iou_known_values():
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 1.0, 1.0],
                      [0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[0.0, 0.0, 2.0, 2.0], [1.0, 0.0, 3.0, 2.0], [2.0, 0.0, 3.0, 1.0],
                      [1.0, 1.0, 3.0, 3.0]])
    # equal; overlapping in a strip (hull = union); apart (hull 3, union 2); diagonal
    # (IoU 1/7, hull 9, union 7)
    expected = torch.tensor([1.0, 1 / 3, -1 / 3, 1 / 7 - 2 / 9])
    torch.testing.assert_close(generalized_iou(a, b), expected)
    # paired IoU is box_iou's diagonal; GIoU equals it wherever the hull is the union; both
    # are unchanged by scaling each axis
    torch.testing.assert_close(paired_iou(a, b), box_iou(a, b).diagonal())
    torch.testing.assert_close(generalized_iou(a[:2], b[:2]), paired_iou(a[:2], b[:2]))
    scale = torch.tensor([640.0, 360.0, 640.0, 360.0])
    torch.testing.assert_close(generalized_iou(a * scale, b * scale), expected)


def test_shared_slots_marks_boxes_with_the_same_cell_and_anchor():
    anchors = [(0.4, 0.8), (2.0, 0.5)]
    # a 2x4 grid: cells are 0.25 wide and 0.5 tall
    boxes = torch.tensor([
        [0.02, 0.05, 0.10, 0.40],  # cell (0, 0), tall: anchor 0
        [0.12, 0.10, 0.22, 0.45],  # cell (0, 0), tall: anchor 0 -> shares with the first
        [0.00, 0.20, 0.45, 0.40],  # cell (0, 0), wide: anchor 1 -> its own slot
        [0.52, 0.55, 0.60, 0.90],  # cell (1, 2), tall: alone
    ])
    assert shared_slots(boxes, (2, 4), anchors).tolist() == [True, True, False, False]
    assert shared_slots(torch.zeros(0, 4), (2, 4), anchors).shape == (0,)


def test_encode_targets_free_gives_a_shared_slot_the_best_anchor_left_in_its_cell():
    anchors = [(0.4, 0.8), (2.0, 0.5), (0.5, 0.9)]
    # a 2x4 grid: the first three boxes in cell (0, 0), tall: anchor 0 best, then 2, then 1
    boxes = torch.tensor([
        [0.02, 0.05, 0.10, 0.40],
        [0.12, 0.10, 0.22, 0.45],
        [0.05, 0.05, 0.14, 0.42],
        [0.07, 0.08, 0.16, 0.44],  # a fourth: every anchor of the cell taken, its best again
        [0.52, 0.55, 0.60, 0.90],  # cell (1, 2), alone
    ])
    best = encode_targets(boxes, (2, 4), anchors)
    free = encode_targets(boxes, (2, 4), anchors, free=True)
    assert best['anchor'].tolist() == [0, 0, 0, 0, 0]
    assert free['anchor'].tolist() == [0, 2, 1, 0, 0]
    assert torch.equal(free['row'], best['row']) and torch.equal(free['col'], best['col'])
    torch.testing.assert_close(free['txy'], best['txy'])
    # the regression targets are against the anchor each box now has
    w, h = (boxes[2, 2] - boxes[2, 0]) * 4, (boxes[2, 3] - boxes[2, 1]) * 2
    torch.testing.assert_close(free['twh'][2], torch.stack([torch.log(w / 2.0),
                                                            torch.log(h / 0.5)]))
    torch.testing.assert_close(free['twh'][[0, 3, 4]], best['twh'][[0, 3, 4]])
    # one box has nothing to share
    assert encode_targets(boxes[1:2], (2, 4), anchors, free=True)['anchor'].tolist() == [0]
