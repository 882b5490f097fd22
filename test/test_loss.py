"""Region loss, masked intention loss and the gradient paths of both training modes."""

from conftest import tiny_config
from pedmtl_ros.model.box_coding import decode_region, generalized_iou
from pedmtl_ros.model.loss import assign, intention_loss, region_loss, RegionLossConfig
from pedmtl_ros.model.multitask import MultitaskNet
import torch

ANCHORS = ((1.0, 1.5), (2.0, 3.0), (3.0, 2.0), (0.5, 1.0), (4.0, 4.0))


def _targets():
    return [
        {'boxes': torch.tensor([[0.10, 0.10, 0.20, 0.40], [0.50, 0.50, 0.70, 0.60]]),
         'labels': torch.tensor([0, 2]), 'intent': torch.tensor([1, -1])},
        {'boxes': torch.tensor([[0.60, 0.20, 0.65, 0.45]]), 'labels': torch.tensor([0]),
         'intent': torch.tensor([0])},
    ]


def test_intention_loss_gradient_only_on_responsible_cells():
    logits = torch.randn(2, 5, 2, 8, 12, requires_grad=True)
    loss, count = intention_loss(logits, _targets(), ANCHORS)
    loss.backward()
    assert count == 2  # the vehicle (intent -1) is not supervised
    match = assign(_targets(), (8, 12), ANCHORS)
    known = match['intent'] >= 0
    mask = torch.zeros(2, 5, 8, 12, dtype=torch.bool)
    mask[match['image'][known], match['anchor'][known], match['row'][known],
         match['col'][known]] = True
    grad = logits.grad.abs().sum(dim=2)  # [N, A, H, W]
    assert (grad[mask] > 0).all()
    assert (grad[~mask] == 0).all()


def test_intention_loss_zero_without_pedestrians():
    logits = torch.randn(1, 5, 2, 8, 12, requires_grad=True)
    empty = [{'boxes': torch.zeros(0, 4), 'labels': torch.zeros(0), 'intent': torch.zeros(0)}]
    loss, count = intention_loss(logits, empty, ANCHORS)
    loss.backward()
    assert count == 0 and loss.item() == 0.0
    assert (logits.grad == 0).all()


def test_intention_loss_is_cross_entropy_of_target_class():
    logits = torch.zeros(1, 5, 2, 8, 12)
    target = [{'boxes': torch.tensor([[0.1, 0.1, 0.2, 0.4]]), 'labels': torch.tensor([0]),
               'intent': torch.tensor([1])}]
    match = assign(target, (8, 12), ANCHORS)
    logits[0, match['anchor'][0], :, match['row'][0], match['col'][0]] = torch.tensor([0., 2.])
    loss, _ = intention_loss(logits, target, ANCHORS)
    assert abs(loss.item() - (-torch.log_softmax(torch.tensor([0., 2.]), 0)[1]).item()) < 1e-6


def _two_in_one_slot():
    # two pedestrians of one shape in one cell of the 8x12 grid, and a third elsewhere
    return [{'boxes': torch.tensor([[0.10, 0.10, 0.16, 0.40], [0.11, 0.12, 0.17, 0.42],
                                    [0.60, 0.20, 0.65, 0.45]]),
             'labels': torch.tensor([0, 0, 0]), 'intent': torch.tensor([1, 0, 1])}]


def test_free_anchors_give_both_boxes_of_a_shared_slot_their_own_output():
    targets = _two_in_one_slot()
    shared = assign(targets, (8, 12), ANCHORS)
    free = assign(targets, (8, 12), ANCHORS, free=True)
    slot = [tuple(int(match[k][m]) for k in ('anchor', 'row', 'col')) for match in
            (shared, free) for m in range(3)]
    assert slot[0] == slot[1] and len(set(slot[3:])) == 3 and slot[3] == slot[0]
    # the intention loss reads each pedestrian's own slot: the second's label 0 at its new one
    logits = torch.zeros(1, 5, 2, 8, 12)
    k, i, j = slot[4]
    logits[0, k, :, i, j] = torch.tensor([3.0, 0.0])
    loss, count = intention_loss(logits, targets, ANCHORS, free_anchors=True)
    expected = (2 * torch.log(torch.tensor(2.0)) - torch.log_softmax(torch.tensor([3., 0.]), 0)[0])
    assert count == 3
    assert abs(loss.item() - expected.item() / 3) < 1e-6
    # and the region loss trains three outputs as objects, not two
    raw = torch.zeros(1, 45, 8, 12)
    both = [region_loss(raw, targets, ANCHORS, RegionLossConfig(free_anchors=free))['noobj']
            for free in (False, True)]
    assert both[1] < both[0]


def test_region_loss_falls_when_fitting_one_batch():
    torch.manual_seed(0)
    raw = torch.zeros(2, 45, 8, 12, requires_grad=True)
    optimizer = torch.optim.Adam([raw], lr=0.05)
    losses = []
    for _ in range(60):
        parts = region_loss(raw, _targets(), ANCHORS)
        optimizer.zero_grad()
        parts['total'].backward()
        optimizer.step()
        losses.append(parts['total'].item())
    assert losses[-1] < 0.2 * losses[0]
    assert set(parts) == {'total', 'coord', 'iou', 'obj', 'noobj', 'cls'}
    assert parts['iou'].item() == 0.0  # Darknet's loss by default


def test_region_loss_iou_term_is_one_minus_giou_of_responsible_predictions():
    torch.manual_seed(0)
    raw = torch.randn(2, 45, 8, 12)
    config = RegionLossConfig(iou_scale=2.0)
    parts = region_loss(raw, _targets(), ANCHORS, config)
    match = assign(_targets(), (8, 12), ANCHORS)
    boxes = decode_region(raw, ANCHORS, (1.0, 1.0))['boxes']  # [N, A, H, W, 4]
    pred = boxes[match['image'], match['anchor'], match['row'], match['col']]
    expected = 2.0 * (1.0 - generalized_iou(pred, match['box'])).sum() / 2
    torch.testing.assert_close(parts['iou'], expected)
    without = region_loss(raw, _targets(), ANCHORS)
    torch.testing.assert_close(parts['total'] - without['total'], expected)


def test_region_loss_iou_term_trains_the_boxes():
    torch.manual_seed(0)
    raw = torch.zeros(2, 45, 8, 12, requires_grad=True)
    optimizer = torch.optim.Adam([raw], lr=0.05)
    config = RegionLossConfig(iou_scale=1.0, coord_scale=0.0)
    first = None
    for _ in range(60):
        parts = region_loss(raw, _targets(), ANCHORS, config)
        optimizer.zero_grad()
        parts['total'].backward()
        optimizer.step()
        first = parts['iou'].item() if first is None else first
    assert parts['iou'].item() < 0.2 * first


def test_region_loss_background_only_penalises_objectness():
    raw = torch.randn(1, 45, 8, 12, requires_grad=True)
    empty = [{'boxes': torch.zeros(0, 4), 'labels': torch.zeros(0, dtype=torch.long)}]
    parts = region_loss(raw, empty, ANCHORS)
    parts['total'].backward()
    grad = raw.grad.view(1, 5, 9, 8, 12).abs().sum(dim=(0, 3, 4))
    assert (grad[:, 4] > 0).all()
    assert (grad[:, [0, 1, 2, 3, 5, 6, 7, 8]] == 0).all()


def _clips():
    torch.manual_seed(3)
    return torch.rand(2, 4, 3, 64, 96)


def _grads(module):
    return [p.grad for p in module.parameters()]


def test_auxiliary_mode_trains_only_intention_head():
    torch.manual_seed(0)
    model = MultitaskNet(tiny_config())
    model.train()
    model.freeze_detector()
    raw, intent = model(_clips())
    loss, _ = intention_loss(intent, _targets(), model.detector.anchors)
    loss.backward()
    assert all(g is None for g in _grads(model.detector))
    assert all(g is not None and g.abs().sum() > 0 for g in _grads(model.intent))
    assert not raw.requires_grad


def test_multitask_mode_intention_loss_reaches_shared_trunk():
    torch.manual_seed(0)
    model = MultitaskNet(tiny_config()).train()
    _, intent = model(_clips())
    loss, _ = intention_loss(intent, _targets(), model.detector.anchors)
    loss.backward()
    layers = list(model.detector.net.layers)
    trunk = [p.grad for layer in layers[:model.detector.split] for p in layer.parameters()]
    rest = [p.grad for layer in layers[model.detector.split:] for p in layer.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in trunk)
    assert all(g is None for g in rest)  # the detector's own head gets nothing from intention


def test_multitask_mode_both_losses_reach_every_parameter():
    torch.manual_seed(0)
    model = MultitaskNet(tiny_config()).train()
    raw, intent = model(_clips())
    det = region_loss(raw, _targets(), model.detector.anchors)['total']
    aux, _ = intention_loss(intent, _targets(), model.detector.anchors)
    (det + aux).backward()
    assert all(p.grad is not None for p in model.parameters())
