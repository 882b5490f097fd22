"""The sequential baseline: crops, shapes, and the streaming cache against offline."""

import numpy as np
from pedmtl_ros.model.sequential import (box_motion, crop_pedestrian, MOTION_SCALE,
                                         SequentialIntent, SequentialStream, vgg16_features)
import torch


def test_vgg16_trunk_gives_7x7_and_full_param_count():
    assert vgg16_features(8)(torch.rand(1, 3, 224, 224)).shape == (1, 64, 7, 7)
    # VGG16's 13 convs hold 14,714,688 parameters
    assert sum(p.numel() for p in vgg16_features(1).parameters()) == 14_714_688


def test_crop_pedestrian_squarifies_and_enlarges():
    image = np.zeros((100, 200, 3), np.uint8)
    image[40:60, 95:105] = 255  # a 10 x 20 "pedestrian"
    crop = crop_pedestrian(image, (95, 40, 105, 60), scale=2.0, size=40)
    # the square side is 2 x 20 = 40 px: the box fills the middle quarter width, half height
    assert crop.shape == (40, 40, 3)
    ys, xs = np.nonzero(crop[..., 0] > 127)
    assert (ys.min(), ys.max()) == (10, 29) and (xs.min(), xs.max()) == (15, 24)


def test_crop_pedestrian_pads_outside_image():
    image = np.full((50, 50, 3), 200, np.uint8)
    crop = crop_pedestrian(image, (0, 0, 10, 10), size=20)
    assert crop[0, 0].tolist() == [0, 0, 0] and crop[15, 15].tolist() == [200, 200, 200]


def test_sequential_stream_matches_offline_window():
    torch.manual_seed(0)
    model = SequentialIntent(width_divisor=8, seq_len=3).eval()
    stream = SequentialStream(model)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(4)]
    boxes = [np.array([[20.0 + t, 30, 50 + t, 90], [100, 20, 120, 70]]) for t in range(4)]
    outs = [stream.process(img, b, [7, 9]) for img, b in zip(images, boxes)]
    assert np.isnan(outs[0]).all() and np.isnan(outs[1]).all()
    crops = torch.stack([torch.from_numpy(crop_pedestrian(images[t], boxes[t][0]))
                         for t in range(1, 4)]).permute(0, 3, 1, 2).float().div(255).unsqueeze(0)
    norm = torch.tensor([[b[0][0] / 160, b[0][1] / 120, b[0][2] / 160, b[0][3] / 120]
                         for b in boxes[1:]], dtype=torch.float32).unsqueeze(0)
    with torch.no_grad():
        want = model(crops, norm).item()
    assert abs(outs[3][0] - want) < 1e-5
    assert 0.0 <= outs[3][1] <= 1.0


def test_sequential_stream_empty_frame():
    stream = SequentialStream(SequentialIntent(width_divisor=8))
    assert stream.process(np.zeros((10, 10, 3), np.uint8), np.zeros((0, 4)), []).shape == (0,)


def test_sequential_stream_fill_makes_windows_ready():
    torch.manual_seed(0)
    model = SequentialIntent(width_divisor=8, seq_len=3).eval()
    stream = SequentialStream(model)
    with torch.no_grad():
        feature = model.crop_features(torch.rand(1, 3, 224, 224))[0]
    stream.fill([4], feature, [0.1, 0.1, 0.2, 0.3])
    out = stream.process(np.zeros((50, 50, 3), np.uint8), np.array([[5.0, 5, 10, 15]]), [4])
    assert 0.0 <= out[0] <= 1.0


def test_box_motion_gives_each_box_its_change_since_the_frame_before():
    boxes = torch.tensor([[[0.1, 0.2, 0.3, 0.4], [0.1, 0.25, 0.3, 0.5], [0.2, 0.25, 0.3, 0.5]]])
    out = box_motion(boxes)
    assert out.shape == (1, 3, 8)
    torch.testing.assert_close(out[..., :4], boxes)
    torch.testing.assert_close(out[0, :, 4:], MOTION_SCALE * torch.tensor(
        [[0.0, 0, 0, 0], [0, 0.05, 0, 0.1], [0.1, 0, 0, 0]]))
