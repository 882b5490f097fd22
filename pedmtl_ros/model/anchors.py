"""
Anchor priors fitted to a dataset's boxes, as YOLOv2 chose its own (Redmon & Farhadi, 2017).

k-means on box shapes with the distance ``1 - IoU`` of boxes sharing a centre, so that large
boxes do not dominate as they would with Euclidean distance. Shapes and anchors are ``(w, h)``
in grid cells, the unit of a Darknet ``[region]`` layer's ``anchors =`` line.
"""

import numpy as np


def shape_iou(shapes, anchors):
    """
    Compute the IoU of box shapes placed on a common centre.

    :param shapes: ``[M, 2]`` widths and heights
    :param anchors: ``[K, 2]`` widths and heights
    :returns: ``[M, K]``
    """
    shapes, anchors = np.asarray(shapes, np.float64), np.asarray(anchors, np.float64)
    inter = (np.minimum(shapes[:, None, 0], anchors[None, :, 0]) *
             np.minimum(shapes[:, None, 1], anchors[None, :, 1]))
    union = (shapes[:, 0] * shapes[:, 1])[:, None] + (anchors[:, 0] * anchors[:, 1])[None] - inter
    return inter / union


def kmeans_anchors(shapes, k, seed=0, iterations=300):
    """
    Fit ``k`` anchors to box shapes by k-means under ``1 - IoU``.

    Initialised by k-means++ (seeded); each centre is the median of its members, and the loop
    ends when no assignment changes.

    :param shapes: ``[M, 2]`` positive widths and heights (grid cells)
    :param k: the number of anchors
    :param seed: the seed of the initialisation
    :param iterations: the most update rounds
    :returns: ``(anchors, mean_iou)``: ``[k, 2]`` sorted by area, and the mean over shapes of
        the best anchor's IoU
    :raises ValueError: for fewer distinct shapes than ``k``, or a non-positive shape
    """
    shapes = np.asarray(shapes, np.float64).reshape(-1, 2)
    if k < 1:
        raise ValueError(f'k must be >= 1, got {k}')
    if shapes.size and (shapes <= 0).any():
        raise ValueError('box shapes must have positive width and height')
    if len(np.unique(shapes, axis=0)) < k:
        raise ValueError(f'{len(shapes)} box shapes hold fewer than k={k} distinct shapes')
    rng = np.random.default_rng(seed)
    centres = shapes[[rng.integers(len(shapes))]]
    while len(centres) < k:
        distance = (1.0 - shape_iou(shapes, centres).max(axis=1)) ** 2
        pick = rng.choice(len(shapes), p=distance / distance.sum())
        centres = np.vstack([centres, shapes[pick]])
    assigned = None
    for _ in range(iterations):
        nearest = shape_iou(shapes, centres).argmax(axis=1)
        if assigned is not None and np.array_equal(nearest, assigned):
            break
        assigned = nearest
        centres = np.array([np.median(shapes[nearest == c], axis=0) if (nearest == c).any()
                            else centres[c] for c in range(k)])
    centres = centres[np.argsort(centres.prod(axis=1))]
    return centres, float(shape_iou(shapes, centres).max(axis=1).mean())


def format_anchors(anchors):
    """
    Write anchors as a Darknet cfg line.

    :param anchors: ``[K, 2]`` widths and heights in grid cells
    :returns: ``anchors = w0,h0, w1,h1, ...`` with 5 decimals
    """
    return 'anchors = ' + ', '.join(f'{w:.5f},{h:.5f}' for w, h in anchors)
