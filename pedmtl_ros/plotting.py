"""Line plots drawn with OpenCV (no matplotlib dependency), saved as PNG."""

import cv2
import numpy as np

COLOURS = [(200, 80, 30), (40, 140, 230), (60, 170, 60), (40, 40, 200), (150, 60, 160),
           (20, 160, 180)]


def tick_label(value, span):
    """
    Format an axis tick, showing a value that is zero at the axis' scale as ``0``.

    :param value: the tick's value
    :param span: the axis' extent
    :returns: the label (three significant digits)
    """
    if abs(value) < 1e-6 * abs(span):
        return '0'
    return f'{value:.3g}'


def line_plot(path, series, xlabel, ylabel, title, size=(640, 420), diagonal=False):
    """
    Plot named ``(x, y)`` series.

    :param path: the PNG to write
    :param series: ``{name: (xs, ys)}``
    :param xlabel: the x axis label
    :param ylabel: the y axis label
    :param title: the title
    :param size: ``(width, height)`` in pixels
    :param diagonal: draw the y = x chance line (for ROC curves)
    :returns: the path
    """
    width, height = size
    left, right, top, bottom = 70, 20, 40, 50
    image = np.full((height, width, 3), 255, np.uint8)
    xs = np.concatenate([np.asarray(x, float) for x, _ in series.values()] or [np.zeros(1)])
    ys = np.concatenate([np.asarray(y, float) for _, y in series.values()] or [np.zeros(1)])
    finite = np.isfinite(xs) & np.isfinite(ys)
    x0, x1 = (float(xs[finite].min()), float(xs[finite].max())) if finite.any() else (0.0, 1.0)
    y0, y1 = (float(ys[finite].min()), float(ys[finite].max())) if finite.any() else (0.0, 1.0)
    if diagonal:
        x0, x1, y0, y1 = 0.0, 1.0, 0.0, 1.0
    x1, y1 = (x1 if x1 > x0 else x0 + 1), (y1 if y1 > y0 else y0 + 1)

    def to_px(x, y):
        px = left + (np.asarray(x, float) - x0) / (x1 - x0) * (width - left - right)
        py = height - bottom - (np.asarray(y, float) - y0) / (y1 - y0) * (height - top - bottom)
        return px, py

    cv2.rectangle(image, (left, top), (width - right, height - bottom), (0, 0, 0), 1)
    for k in range(5):
        fx, fy = x0 + (x1 - x0) * k / 4, y0 + (y1 - y0) * k / 4
        px, _ = to_px(fx, y0)
        _, py = to_px(x0, fy)
        cv2.putText(image, tick_label(fx, x1 - x0), (int(px) - 12, height - bottom + 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(image, tick_label(fy, y1 - y0), (5, int(py) + 4), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1, cv2.LINE_AA)
    if diagonal:
        a, b = to_px([0, 1], [0, 1])
        cv2.line(image, (int(a[0]), int(b[0])), (int(a[1]), int(b[1])), (180, 180, 180), 1)
    for index, (name, (x, y)) in enumerate(series.items()):
        colour = COLOURS[index % len(COLOURS)]
        px, py = to_px(x, y)
        points = np.stack([px, py], axis=1)[np.isfinite(px) & np.isfinite(py)]
        if len(points) > 1:
            cv2.polylines(image, [points.astype(np.int32)], False, colour, 2, cv2.LINE_AA)
        for p in points if len(points) < 40 else []:
            cv2.circle(image, (int(p[0]), int(p[1])), 3, colour, -1)
        cv2.putText(image, name, (left + 10, top + 18 + 18 * index), cv2.FONT_HERSHEY_SIMPLEX,
                    0.5, colour, 1, cv2.LINE_AA)
    cv2.putText(image, title, (left, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(image, xlabel, (width // 2 - 30, height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, ylabel, (5, top - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.imwrite(str(path), image)
    return path
