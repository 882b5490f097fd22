"""Detection postprocessing: score thresholding and class-wise non-maximum suppression."""

from dataclasses import dataclass

import numpy as np
from pedmtl_ros.model.box_coding import box_iou
import torch


def nms(boxes, scores, iou_threshold):
    """
    Greedy non-maximum suppression.

    A box is suppressed when its IoU with a kept, higher-scoring box is strictly greater than
    ``iou_threshold``, so ``1.0`` suppresses nothing.

    :param boxes: ``[K, 4]`` xyxy
    :param scores: ``[K]``
    :param iou_threshold: the IoU above which a box is suppressed
    :returns: indices of the kept boxes ``[K']`` (long), highest score first
    """
    order = scores.argsort(descending=True)
    if order.numel() == 0 or iou_threshold >= 1.0:
        return order
    ranked = boxes[order]
    # [K, K]: may box j stay beside box i (by rank); the greedy pass runs in numpy, whose
    # row operations cost a microsecond where a tensor's cost ten
    compatible = (box_iou(ranked, ranked) <= iou_threshold).cpu().numpy()
    keep = np.ones(order.numel(), dtype=bool)
    for i in range(order.numel()):
        if keep[i]:
            keep[i + 1:] &= compatible[i, i + 1:]
    return order[torch.from_numpy(keep).to(order.device)]


def batched_nms(boxes, scores, labels, iou_threshold):
    """
    Run :func:`nms` independently for every class.

    :param boxes: ``[K, 4]`` xyxy
    :param scores: ``[K]``
    :param labels: ``[K]`` class ids
    :param iou_threshold: see :func:`nms`
    :returns: kept indices ``[K']``, highest score first
    """
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    # shift every class into its own region so boxes of different classes never overlap
    offset = (boxes.max() - boxes.min() + 1) * labels.to(boxes.dtype)
    return nms(boxes + offset[:, None], scores, iou_threshold)


@dataclass(frozen=True)
class Detections:
    """
    Detections of one image.

    :param boxes: ``[K, 4]`` xyxy pixels
    :param scores: ``[K]`` objectness times class probability
    :param labels: ``[K]`` class ids
    :param cells: ``[K, 3]`` (row i, col j, anchor k) of the grid cell each came from
    """

    boxes: torch.Tensor
    scores: torch.Tensor
    labels: torch.Tensor
    cells: torch.Tensor


def postprocess(decoded, conf_threshold=0.25, nms_threshold=0.45, max_detections=300):
    """
    Threshold and suppress decoded region output.

    :param decoded: the dict of :func:`~pedmtl_ros.model.box_coding.decode_region`
    :param conf_threshold: the minimum score (objectness times best class probability)
    :param nms_threshold: the class-wise NMS IoU threshold; ``1.0`` disables suppression
    :param max_detections: the most detections kept per image
    :returns: a list of :class:`Detections`, one per image
    :raises ValueError: for thresholds outside [0, 1]
    """
    if not 0.0 <= conf_threshold <= 1.0 or not 0.0 <= nms_threshold <= 1.0:
        raise ValueError(f'thresholds must lie in [0, 1], got conf={conf_threshold}, '
                         f'nms={nms_threshold}')
    boxes = decoded['boxes']
    n, a, h, w, _ = boxes.shape
    best_prob, best_class = decoded['class_probs'].max(dim=-1)  # [N, A, H, W]
    scores = decoded['objectness'] * best_prob
    results = []
    for b in range(n):
        mask = scores[b] > conf_threshold
        k, i, j = mask.nonzero(as_tuple=True)
        box, score, label = boxes[b][mask], scores[b][mask], best_class[b][mask]
        keep = batched_nms(box, score, label, nms_threshold)[:max_detections]
        cells = torch.stack([i, j, k], dim=1)[keep]
        results.append(Detections(box[keep], score[keep], label[keep], cells))
    return results
