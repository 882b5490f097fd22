"""Single-image helpers: device names, preprocessing, detection in source pixels."""

import numpy as np
from pedmtl_ros.data.image import resize_frame
from pedmtl_ros.inference import detect, preprocess, resolve_device, run_frames
import pytest
import torch


def test_resolve_device_names():
    assert resolve_device('cpu') == torch.device('cpu')
    with pytest.raises(ValueError, match='must be "cpu" or "cuda'):
        resolve_device('gpu')
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match='CUDA is not available'):
            resolve_device('cuda')


def test_preprocess_resizes_and_scales_rgb():
    image = np.zeros((20, 40, 3), np.uint8)
    image[..., 0] = 255  # red
    x = preprocess(image, (10, 30))
    assert x.shape == (1, 3, 10, 30) and x.dtype == torch.float32
    assert x[0, 0].min() == 1.0 and x[0, 1:].max() == 0.0


def test_preprocess_resizes_as_the_training_frames_are():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
    x = preprocess(image, (30, 40))
    want = torch.from_numpy(resize_frame(image, (30, 40))).permute(2, 0, 1).float() / 255.0
    torch.testing.assert_close(x[0], want, rtol=0, atol=0)


@pytest.mark.parametrize('bad', [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32),
                                 np.zeros((0, 4, 3), np.uint8), np.zeros((4, 4, 4), np.uint8)])
def test_preprocess_rejects_bad_images(bad):
    with pytest.raises(ValueError, match='expected a \\[H, W, 3\\] uint8 image'):
        preprocess(bad, (8, 8))


def test_detect_scales_boxes_to_source(tiny_model):
    small = np.random.default_rng(0).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    big = small.repeat(2, axis=0).repeat(2, axis=1)  # an area 2x downscale restores small
    a = detect(tiny_model.detector, small, 0.0, 1.0, max_detections=1000)
    b = detect(tiny_model.detector, big, 0.0, 1.0, max_detections=1000)
    assert a.boxes.shape == (480, 4)
    torch.testing.assert_close(b.scores, a.scores)
    torch.testing.assert_close(b.boxes, 2 * a.boxes)


@pytest.mark.parametrize('prepared', [False, True])
def test_run_frames_equals_the_detector_on_each_preprocessed_frame(tiny_model, prepared):
    import copy
    from pedmtl_ros.engine import prepare_detector
    detector = tiny_model.detector
    height, width = detector.input_size
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, height, width, 3), dtype=np.uint8)
    frames.flags.writeable = False  # as a frame cache's memory map gives them
    fast = copy.deepcopy(detector)
    if prepared:  # folded and channels-last, as the optimized engine runs it
        prepare_detector(fast, torch.float32, (3, 3, height, width), 'cpu')
    with torch.no_grad():
        tap, raw = run_frames(fast, frames, dtype=torch.float32 if prepared else None)
        for b, frame in enumerate(frames):
            want_tap, cache = detector.trunk(preprocess(frame, (height, width)))
            want_raw = detector.rest(cache)
            torch.testing.assert_close(tap[b:b + 1], want_tap, atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(raw[b:b + 1], want_raw, atol=1e-4, rtol=1e-4)
