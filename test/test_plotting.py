"""OpenCV line plots."""

import cv2
from pedmtl_ros.plotting import line_plot, tick_label


def test_line_plot_writes_png_with_lines(tmp_path):
    path = line_plot(tmp_path / 'p.png', {'a': ([0, 1, 2], [1, 3, 2]), 'b': ([0, 2], [0, 1])},
                     'x', 'y', 'title')
    image = cv2.imread(str(path))
    assert image.shape == (420, 640, 3)
    coloured = (image.max(axis=2).astype(int) - image.min(axis=2)) > 60
    assert coloured.sum() > 200  # the two series are drawn in colour


def test_line_plot_roc_diagonal(tmp_path):
    path = line_plot(tmp_path / 'roc.png', {'auc': ([0, 0, 1], [0, 1, 1])}, 'fpr', 'tpr', 'roc',
                     diagonal=True)
    assert cv2.imread(str(path)) is not None


def test_tick_label_rounds_scale_zero_and_keeps_three_digits():
    assert tick_label(1.22e-06, 599.0) == '0'
    assert tick_label(149.75, 599.0) == '150'
    assert tick_label(0.001, 0.01) == '0.001'
