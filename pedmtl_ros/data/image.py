"""
The one way frames are resized, for training, for bags and for inference (no ROS, no torch).

Shrinking averages pixel areas (``cv2.INTER_AREA``), which keeps the fine texture of a
1920x1080 frame from aliasing into a 640x360 one; the network then sees at inference what it
was trained on.
"""

import cv2


def resize_frame(image, size):
    """
    Resize an image to ``(height, width)``, as the training frames are resized.

    :param image: ``[H, W, C]`` uint8
    :param size: ``(height, width)``
    :returns: ``[height, width, C]`` uint8 (the image itself when it has that size)
    """
    height, width = size
    if image.shape[:2] == (height, width):
        return image
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
