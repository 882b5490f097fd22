"""
YOLOv2 region box coding: raw head output to boxes, and boxes to regression targets.

Darknet's ``[region]`` layout puts anchor ``k``'s entries at channels ``k * (5 + C) + e`` with
``e`` = tx, ty, tw, th, objectness, then ``C`` class logits. Decoding (``get_region_box``):
``x = (col + sigmoid(tx)) / W``, ``y = (row + sigmoid(ty)) / H``,
``w = exp(tw) * anchor_w / W``, ``h = exp(th) * anchor_h / H``; objectness is a sigmoid,
classes a softmax, and a box's score is objectness times class probability.
"""

import torch


def split_region(raw, num_anchors):
    """
    View the raw head output per anchor.

    :param raw: ``[N, A * (5 + C), H, W]``
    :param num_anchors: ``A``
    :returns: ``[N, A, 5 + C, H, W]``
    :raises ValueError: when the channels do not divide into ``A`` anchors of at least 5
    """
    n, channels, h, w = raw.shape
    if channels % num_anchors or channels // num_anchors < 5:
        raise ValueError(f'{channels} channels do not split into {num_anchors} anchors')
    return raw.view(n, num_anchors, channels // num_anchors, h, w)


def decode_region(raw, anchors, image_size):
    """
    Decode raw region output into boxes and probabilities.

    :param raw: ``[N, A * (5 + C), H, W]``
    :param anchors: ``A`` pairs ``(w, h)`` in grid cells
    :param image_size: ``(height, width)`` in pixels of the image the boxes refer to
    :returns: a dict with ``boxes`` ``[N, A, H, W, 4]`` xyxy pixels, ``objectness``
        ``[N, A, H, W]`` and ``class_probs`` ``[N, A, H, W, C]``
    """
    out = split_region(raw, len(anchors))
    n, a, _, h, w = out.shape
    img_h, img_w = image_size
    anchor = torch.as_tensor(anchors, dtype=out.dtype, device=out.device)  # [A, 2]
    rows = torch.arange(h, dtype=out.dtype, device=out.device).view(1, 1, h, 1)
    cols = torch.arange(w, dtype=out.dtype, device=out.device).view(1, 1, 1, w)
    cx = (cols + torch.sigmoid(out[:, :, 0])) / w * img_w
    cy = (rows + torch.sigmoid(out[:, :, 1])) / h * img_h
    bw = torch.exp(out[:, :, 2]) * anchor[:, 0].view(1, a, 1, 1) / w * img_w
    bh = torch.exp(out[:, :, 3]) * anchor[:, 1].view(1, a, 1, 1) / h * img_h
    boxes = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], dim=-1)
    objectness = torch.sigmoid(out[:, :, 4])
    # [N, A, C, H, W] -> [N, A, H, W, C]
    class_probs = torch.softmax(out[:, :, 5:], dim=2).permute(0, 1, 3, 4, 2)
    return {'boxes': boxes, 'objectness': objectness, 'class_probs': class_probs}


def box_iou(a, b):
    """
    Compute pairwise IoU.

    :param a: ``[P, 4]`` xyxy
    :param b: ``[Q, 4]`` xyxy
    :returns: ``[P, Q]``
    """
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(dim=-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(dim=-1)
    union = area_a[:, None] + area_b[None, :] - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))


def _paired_overlap(a, b):
    """
    Compute the intersection and union areas of paired boxes.

    :param a: ``[M, 4]`` xyxy
    :param b: ``[M, 4]`` xyxy, paired with ``a`` row by row
    :returns: ``(inter, union)``, each ``[M]`` (the union at least 1e-12)
    """
    lt = torch.maximum(a[:, :2], b[:, :2])
    rb = torch.minimum(a[:, 2:], b[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(dim=-1)
    area_a = (a[:, 2:] - a[:, :2]).clamp(min=0).prod(dim=-1)
    area_b = (b[:, 2:] - b[:, :2]).clamp(min=0).prod(dim=-1)
    return inter, (area_a + area_b - inter).clamp(min=1e-12)


def paired_iou(a, b):
    """
    Compute the IoU of paired boxes (the diagonal of :func:`box_iou`, without the rest).

    :param a: ``[M, 4]`` xyxy
    :param b: ``[M, 4]`` xyxy, paired with ``a`` row by row
    :returns: ``[M]``
    """
    inter, union = _paired_overlap(a, b)
    return inter / union


def generalized_iou(a, b):
    """
    Compute the generalised IoU of paired boxes (Rezatofighi et al., CVPR 2019).

    GIoU is IoU minus the share of the pair's enclosing box that neither box covers: 1 for
    equal boxes, down to -1 for distant ones, and, unlike IoU, it still has a gradient when
    the boxes do not overlap. Like IoU it does not change when the x and y axes are scaled, so
    boxes normalised by the image size give the pixel value.

    :param a: ``[M, 4]`` xyxy
    :param b: ``[M, 4]`` xyxy, paired with ``a`` row by row
    :returns: ``[M]``
    """
    inter, union = _paired_overlap(a, b)
    hull = (torch.maximum(a[:, 2:], b[:, 2:]) - torch.minimum(a[:, :2], b[:, :2])).prod(dim=-1)
    hull = hull.clamp(min=1e-12)
    return inter / union - (hull - union) / hull


def encode_targets(boxes, grid, anchors, free=False):
    """
    Find each ground-truth box's responsible cell and anchor, and its regression targets.

    The responsible cell holds the box centre; the responsible anchor has the best shape-only
    IoU with the box (Darknet's ``bias_match``). Two boxes of a frame may then share a cell
    and anchor, one output for both. With ``free``, the boxes of one frame take their anchors
    in turn, in the order given, and a box whose best anchor in its cell is taken gets the
    best one still free there (the best again when all are taken), so that each can be
    detected.

    :param boxes: ``[M, 4]`` xyxy of one frame with ``free``, normalised to [0, 1] by the
        image size
    :param grid: ``(H, W)``
    :param anchors: ``A`` pairs ``(w, h)`` in grid cells
    :param free: resolve shared cells and anchors as above
    :returns: a dict with ``row``, ``col``, ``anchor`` ``[M]`` (long) and ``txy`` ``[M, 2]``
        (centre offsets in the cell, sigmoid space), ``twh`` ``[M, 2]`` (log scale vs anchor)
    """
    h, w = grid
    anchor = torch.as_tensor(anchors, dtype=boxes.dtype, device=boxes.device)
    cx = (boxes[:, 0] + boxes[:, 2]) / 2 * w
    cy = (boxes[:, 1] + boxes[:, 3]) / 2 * h
    bw = ((boxes[:, 2] - boxes[:, 0]) * w).clamp(min=1e-6)
    bh = ((boxes[:, 3] - boxes[:, 1]) * h).clamp(min=1e-6)
    col = cx.floor().clamp(0, w - 1)
    row = cy.floor().clamp(0, h - 1)
    inter = torch.minimum(bw[:, None], anchor[None, :, 0]) * \
        torch.minimum(bh[:, None], anchor[None, :, 1])
    union = bw[:, None] * bh[:, None] + anchor[None, :, 0] * anchor[None, :, 1] - inter
    best = (inter / union).argmax(dim=1)
    if free and boxes.shape[0] > 1:
        best = _free_anchors(inter / union, row.long().tolist(), col.long().tolist())
    txy = torch.stack([cx - col, cy - row], dim=1).clamp(0, 1)
    twh = torch.stack([torch.log(bw / anchor[best, 0]), torch.log(bh / anchor[best, 1])], dim=1)
    return {'row': row.long(), 'col': col.long(), 'anchor': best, 'txy': txy, 'twh': twh}


def _free_anchors(shape_iou, rows, cols):
    # shape_iou: [M, A]; each box in turn takes its best anchor not yet taken in its cell
    # stable: among equal IoUs the lower anchor first, as argmax picks it
    ranked = shape_iou.argsort(dim=1, descending=True, stable=True).tolist()  # [M, A] ids
    taken, chosen = set(), []
    for order, row, col in zip(ranked, rows, cols):
        anchor = next((k for k in order if (row, col, k) not in taken), order[0])
        taken.add((row, col, anchor))
        chosen.append(anchor)
    return torch.tensor(chosen, dtype=torch.long, device=shape_iou.device)


def shared_slots(boxes, grid, anchors):
    """
    Mark the boxes whose responsible cell and anchor another box of the frame also has.

    Under Darknet's assignment such boxes have one output between them, and the region loss
    trains it towards each: a property of the grid and the anchors, before any training
    (:func:`encode_targets` with ``free`` gives them outputs of their own where the cell has
    anchors left).

    :param boxes: ``[M, 4]`` xyxy of one frame, normalised to [0, 1] by the image size
    :param grid: ``(H, W)``
    :param anchors: ``A`` pairs ``(w, h)`` in grid cells
    :returns: ``[M]`` bool
    """
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.bool)
    coded = encode_targets(boxes, grid, anchors)
    h, w = grid
    slot = (coded['anchor'] * h + coded['row']) * w + coded['col']  # [M]
    _, inverse, counts = torch.unique(slot, return_inverse=True, return_counts=True)
    return counts[inverse] > 1
