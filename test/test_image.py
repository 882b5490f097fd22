"""The one resize of frames: training, bags and inference."""

import numpy as np
from pedmtl_ros.data.image import resize_frame


def test_resize_frame_returns_an_image_of_its_own_size_as_it_is():
    image = np.zeros((6, 9, 3), np.uint8)
    assert resize_frame(image, (6, 9)) is image
    assert resize_frame(image, (3, 4)).shape == (3, 4, 3)


def test_resize_frame_averages_areas_when_shrinking():
    # one bright column in three: shrunk 3x, every pixel is their mean, with no aliasing
    stripes = np.zeros((12, 30, 3), np.uint8)
    stripes[:, ::3] = 255
    out = resize_frame(stripes, (4, 10)).astype(int)
    assert np.abs(out - 85).max() <= 1
