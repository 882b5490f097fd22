"""
Losses: the YOLOv2 region loss and the masked intention loss.

Targets are one dict per image: ``boxes`` ``[M, 4]`` xyxy normalised to [0, 1], ``labels``
``[M]`` class ids and ``intent`` ``[M]`` (1 crossing, 0 not crossing, -1 unknown or not a
pedestrian). Both losses assign a ground-truth box to the grid cell holding its centre and
the anchor of best shape IoU (:func:`~pedmtl_ros.model.box_coding.encode_targets`; with the
model's ``anchor_assignment`` ``free``, the best anchor still free in that cell), so the
intention loss supervises exactly the ``(i, j, k)`` that association reads at inference.
"""

from dataclasses import dataclass

from pedmtl_ros.model.box_coding import (box_iou, decode_region, encode_targets,
                                         generalized_iou, paired_iou, split_region)
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class RegionLossConfig:
    """
    Darknet ``[region]`` loss scales.

    :param object_scale: weight of the objectness error of responsible anchors
    :param noobject_scale: weight of the objectness of anchors matching no object
    :param class_scale: weight of the class error
    :param coord_scale: weight of the box error (further scaled by ``2 - w * h``)
    :param thresh: predictions with IoU above this with any object are not penalised as
        background
    :param rescore: train objectness towards the IoU of the prediction (else towards 1)
    :param iou_scale: weight of ``1 - GIoU`` between each responsible prediction and its
        box, a box error that does not shrink with the box as the squared offsets in grid
        cells do (0: Darknet's loss)
    :param free_anchors: give a box whose best anchor another box of its image has in the
        same cell the best anchor still free there (the model's ``anchor_assignment`` is
        ``free``; Darknet: ``False``, and both boxes train that one output)
    """

    object_scale: float = 5.0
    noobject_scale: float = 1.0
    class_scale: float = 1.0
    coord_scale: float = 1.0
    thresh: float = 0.6
    rescore: bool = True
    iou_scale: float = 0.0
    free_anchors: bool = False


def assign(targets, grid, anchors, free=False):
    """
    Assign every ground-truth box to a responsible cell and anchor.

    :param targets: one dict per image (see the module docstring)
    :param grid: ``(H, W)``
    :param anchors: ``A`` pairs ``(w, h)`` in grid cells
    :param free: resolve shared cells and anchors within each image, in its boxes' order
        (:func:`~pedmtl_ros.model.box_coding.encode_targets`)
    :returns: a dict of flat tensors over all ``M`` boxes of the batch: ``image``, ``row``,
        ``col``, ``anchor``, ``label``, ``intent`` (long), ``txy``, ``twh`` ``[M, 2]`` and
        ``box`` ``[M, 4]``
    """
    parts = []
    for index, target in enumerate(targets):
        boxes = target['boxes']
        if boxes.numel() == 0:
            continue
        coded = encode_targets(boxes, grid, anchors, free)
        coded['image'] = torch.full_like(coded['row'], index)
        coded['label'] = target['labels'].long()
        coded['intent'] = target.get('intent', torch.full_like(coded['row'], -1)).long()
        coded['box'] = boxes
        parts.append(coded)
    if not parts:
        return None
    return {key: torch.cat([p[key] for p in parts]) for key in parts[0]}


def region_loss(raw, targets, anchors, config=RegionLossConfig()):
    """
    Compute the YOLOv2 region loss (sum of squared errors as Darknet, class cross-entropy).

    :param raw: ``[N, A * (5 + C), H, W]``
    :param targets: one dict per image (see the module docstring)
    :param anchors: ``A`` pairs ``(w, h)`` in grid cells
    :param config: a :class:`RegionLossConfig`
    :returns: a dict of scalars ``total``, ``coord``, ``iou``, ``obj``, ``noobj``, ``cls``,
        each summed over the batch and divided by ``N`` (``iou`` is 0 when
        ``config.iou_scale`` is)
    """
    out = split_region(raw, len(anchors))  # [N, A, 5+C, H, W]
    n, a, _, h, w = out.shape
    decoded = decode_region(raw, anchors, (1.0, 1.0))
    pred_boxes = decoded['boxes']  # [N, A, H, W, 4] normalised
    objectness = decoded['objectness']  # [N, A, H, W]
    background = torch.ones_like(objectness, dtype=torch.bool)
    with torch.no_grad():
        for index, target in enumerate(targets):
            if target['boxes'].numel():
                iou = box_iou(pred_boxes[index].reshape(-1, 4), target['boxes'])
                background[index] &= (iou.max(dim=1).values <= config.thresh).view(a, h, w)
    zero = raw.sum() * 0.0
    coord = giou = obj = cls = zero
    match = assign(targets, (h, w), anchors, config.free_anchors)
    if match is not None:
        b, k, i, j = match['image'], match['anchor'], match['row'], match['col']
        background[b, k, i, j] = False
        cell = out[b, k, :, i, j]  # [M, 5+C]
        size = (match['box'][:, 2:] - match['box'][:, :2]).prod(dim=1)
        weight = config.coord_scale * (2.0 - size)
        coord = (weight[:, None] * ((torch.sigmoid(cell[:, :2]) - match['txy']) ** 2 +
                                    (cell[:, 2:4] - match['twh']) ** 2)).sum()
        if config.iou_scale:
            giou = config.iou_scale * (1.0 - generalized_iou(pred_boxes[b, k, i, j],
                                                             match['box'])).sum()
        if config.rescore:
            goal = paired_iou(pred_boxes[b, k, i, j], match['box']).detach()
        else:
            goal = torch.ones_like(size)
        obj = config.object_scale * ((objectness[b, k, i, j] - goal) ** 2).sum()
        cls = config.class_scale * F.cross_entropy(cell[:, 5:], match['label'], reduction='sum')
    noobj = config.noobject_scale * (objectness[background] ** 2).sum()
    total = coord + giou + obj + noobj + cls
    return {key: value / n for key, value in
            (('total', total), ('coord', coord), ('iou', giou), ('obj', obj), ('noobj', noobj),
             ('cls', cls))}


def intention_loss(intent_logits, targets, anchors, free_anchors=False):
    """
    Compute the intention cross-entropy on the cells and anchors responsible for pedestrians.

    Only ground-truth boxes with a known intention (``intent`` 0 or 1) contribute; every other
    cell and anchor gets no gradient.

    :param intent_logits: ``[N, A, N_I, H, W]``
    :param targets: one dict per image (see the module docstring)
    :param anchors: ``A`` pairs ``(w, h)`` in grid cells
    :param free_anchors: assign as :class:`RegionLossConfig` ``free_anchors`` (the region
        loss's targets must list the image's boxes in the same order, first)
    :returns: ``(loss, count)``: the mean cross-entropy over supervised pedestrians (0 when
        there are none) and their number
    """
    n, a, _, h, w = intent_logits.shape
    match = assign(targets, (h, w), anchors, free_anchors)
    if match is None or not (match['intent'] >= 0).any():
        return intent_logits.sum() * 0.0, 0
    known = match['intent'] >= 0
    b, k = match['image'][known], match['anchor'][known]
    i, j = match['row'][known], match['col'][known]
    logits = intent_logits[b, k, :, i, j]  # [M, N_I]
    return F.cross_entropy(logits, match['intent'][known]), int(known.sum())
