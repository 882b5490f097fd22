"""Single-image inference helpers shared by the CLI and the streaming engine (no ROS)."""

import numpy as np
from pedmtl_ros.data.image import resize_frame
from pedmtl_ros.model.box_coding import decode_region
from pedmtl_ros.model.postprocess import postprocess
import torch


def resolve_device(name):
    """
    Turn a device name into a usable ``torch.device``.

    :param name: ``cpu``, ``cuda`` or ``cuda:N``
    :returns: the device
    :raises ValueError: for an unknown name, or CUDA when it is not available
    """
    if name != 'cpu' and not str(name).startswith('cuda'):
        raise ValueError(f'device must be "cpu" or "cuda[:N]", got {name!r}')
    if str(name).startswith('cuda') and not torch.cuda.is_available():
        raise ValueError(f'device {name!r} requested but CUDA is not available')
    return torch.device(name)


def preprocess(image, input_size, device='cpu'):
    """
    Resize an RGB image to the network input, as the training frames are resized.

    :param image: ``[H, W, 3]`` uint8 RGB
    :param input_size: ``(height, width)`` of the network input
    :param device: where to put the tensor
    :returns: ``[1, 3, height, width]`` float32 in [0, 1]
    :raises ValueError: when the image is not ``[H, W, 3]`` uint8 with a positive size
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape) < 1:
        raise ValueError(f'expected a [H, W, 3] uint8 image, got {image.dtype} {image.shape}')
    tensor = torch.from_numpy(np.ascontiguousarray(resize_frame(image, input_size))).to(device)
    # [H, W, 3] -> [3, H, W]
    return tensor.permute(2, 0, 1).unsqueeze(0).float().div_(255.0)


def run_frames(detector, frames, device='cpu', dtype=None):
    """
    Run a detector's trunk and rest on a batch of network-sized frames.

    :param detector: the :class:`~pedmtl_ros.model.yolov2.YOLOv2`, as it is or prepared as
        the optimized engine runs it (:func:`~pedmtl_ros.engine.prepare_detector`)
    :param frames: ``[B, H_in, W_in, 3]`` uint8 RGB at the network input size (a frame
        cache's rows)
    :param device: where the detector is
    :param dtype: a prepared detector's dtype, whose input goes channels-last in it
        (``None``: the detector as it is, float32 NCHW)
    :returns: ``(tap, raw)``: the tapped maps ``[B, C_tap, H, W]`` and the region output
        ``[B, A * (5 + C), H, W]``, in the detector's dtype
    """
    # a copy only where torch cannot take the array as it is (a read-only memory map)
    x = torch.from_numpy(np.require(frames, requirements=['C', 'W'])).to(device)
    # [B, H, W, 3] -> [B, 3, H, W]
    x = x.permute(0, 3, 1, 2).float().div_(255.0)
    if dtype is not None:
        x = x.contiguous(memory_format=torch.channels_last).to(dtype)
    tap, cache = detector.trunk(x)
    return tap, detector.rest(cache)


def detections_from_raw(raw, detector, image_size, conf_threshold, nms_threshold,
                        max_detections=300):
    """
    Decode and suppress one frame's region output.

    :param raw: ``[1, A * (5 + C), H, W]``
    :param detector: the :class:`~pedmtl_ros.model.yolov2.YOLOv2` that produced it
    :param image_size: ``(height, width)`` of the source image; boxes come out in its pixels
    :param conf_threshold: minimum score
    :param nms_threshold: NMS IoU threshold (1.0 disables suppression)
    :param max_detections: the most detections kept
    :returns: :class:`~pedmtl_ros.model.postprocess.Detections`
    """
    decoded = decode_region(raw.float(), detector.anchors, image_size)
    return postprocess(decoded, conf_threshold, nms_threshold, max_detections)[0]


@torch.inference_mode()
def detect(detector, image, conf_threshold=0.25, nms_threshold=0.45, device='cpu',
           max_detections=300):
    """
    Detect objects in one RGB image.

    :param detector: a :class:`~pedmtl_ros.model.yolov2.YOLOv2` in eval mode
    :param image: ``[H, W, 3]`` uint8 RGB
    :param conf_threshold: minimum score
    :param nms_threshold: NMS IoU threshold (1.0 disables suppression)
    :param device: the detector's device
    :param max_detections: the most detections kept
    :returns: :class:`~pedmtl_ros.model.postprocess.Detections` with boxes ``[K, 4]`` xyxy in
        the image's pixels
    """
    raw = detector(preprocess(image, detector.input_size, device))
    return detections_from_raw(raw, detector, image.shape[:2], conf_threshold, nms_threshold,
                               max_detections)
