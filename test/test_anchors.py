"""Anchor fitting: k-means under 1 - IoU recovers box shapes and writes a cfg line."""

from conftest import tiny_config
import numpy as np
from pedmtl_ros.model.anchors import format_anchors, kmeans_anchors, shape_iou
from pedmtl_ros.model.yolov2 import YOLOv2
import pytest


def test_shape_iou_matches_hand_computation():
    # (2 x 2) against (1 x 4): overlap 1 x 2 = 2, union 4 + 4 - 2 = 6
    iou = shape_iou([[2.0, 2.0]], [[1.0, 4.0], [2.0, 2.0]])
    np.testing.assert_allclose(iou, [[2.0 / 6.0, 1.0]])


def test_kmeans_anchors_recovers_separated_shapes():
    rng = np.random.default_rng(3)
    centres = np.array([[0.2, 0.5], [3.0, 0.1], [1.5, 1.5]])
    shapes = np.concatenate([c * rng.uniform(0.95, 1.05, (50, 2)) for c in centres])
    anchors, mean_iou = kmeans_anchors(rng.permutation(shapes), 3, seed=1)
    expected = centres[np.argsort(centres.prod(axis=1))]
    np.testing.assert_allclose(anchors, expected, rtol=0.05)
    assert mean_iou > 0.9
    again, _ = kmeans_anchors(rng.permutation(shapes), 3, seed=1)
    np.testing.assert_allclose(again, anchors, rtol=0.05)


@pytest.mark.parametrize('shapes, k, message', [
    ([[1.0, 1.0], [1.0, 1.0]], 2, 'fewer than k=2 distinct'),
    ([[1.0, 0.0], [2.0, 1.0]], 1, 'positive width and height'),
    ([[1.0, 1.0]], 0, 'k must be >= 1'),
])
def test_kmeans_anchors_rejects_bad_input(shapes, k, message):
    with pytest.raises(ValueError, match=message):
        kmeans_anchors(shapes, k)


def test_format_anchors_parses_back_through_the_cfg():
    anchors = np.array([[0.14938, 0.37339], [0.5, 1.25], [1.0, 2.0], [2.5, 0.5], [3.0, 3.0]])
    text = tiny_config().cfg_text
    start = text.index('anchors')
    end = text.index('\n', start)
    detector = YOLOv2(text[:start] + format_anchors(anchors) + text[end:])
    np.testing.assert_allclose(np.array(detector.anchors), anchors, atol=1e-5)
