"""The multitask network and constant-time association."""

from conftest import tiny_config
from pedmtl_ros.config import preset
from pedmtl_ros.errors import ConfigError
from pedmtl_ros.model.multitask import associate, intention_probs, MultitaskNet
import pytest
import torch


def test_multitask_forward_shapes(tiny_model):
    clips = torch.rand(2, 4, 3, 64, 96)
    with torch.no_grad():
        raw, intent = tiny_model(clips)
    assert raw.shape == (2, 45, 8, 12)
    assert intent.shape == (2, 5, 2, 8, 12)


def test_multitask_detection_uses_last_frame(tiny_model):
    clips = torch.rand(1, 4, 3, 64, 96)
    with torch.no_grad():
        raw, _ = tiny_model(clips)
        alone = tiny_model.detector(clips[:, -1])
    torch.testing.assert_close(raw, alone)


def test_associate_reads_same_cell_and_anchor():
    p = torch.rand(5, 8, 12)
    cells = torch.tensor([[2, 7, 4], [0, 0, 0], [7, 11, 1]])  # (row, col, anchor)
    got = associate(cells, p)
    assert got.tolist() == [p[4, 2, 7].item(), p[0, 0, 0].item(), p[1, 7, 11].item()]


def test_associate_handles_no_detections():
    assert associate(torch.zeros(0, 3, dtype=torch.long), torch.rand(5, 8, 12)).shape == (0,)


def test_intention_probs_is_softmax_crossing_column():
    logits = torch.randn(1, 5, 2, 3, 4)
    want = torch.softmax(logits, dim=2)[:, :, 1]
    torch.testing.assert_close(intention_probs(logits), want)
    assert ((0 <= want) & (want <= 1)).all()


def test_multitask_tap_layer_sets_head_channels():
    model = MultitaskNet(tiny_config(tap_layer=5))
    assert model.intent.cells[0].input_conv.in_channels == model.detector.tap_channels == 32


def test_multitask_intent_pool_keeps_the_detector_grid():
    model = MultitaskNet(tiny_config(intent_pool=2)).eval()
    raw, intent = model(torch.rand(1, 4, 3, *model.detector.input_size))
    assert intent.shape[-2:] == raw.shape[-2:] == model.detector.grid


def test_multitask_rejects_intent_pool_that_does_not_divide_the_grid():
    with pytest.raises(ConfigError, match='does not divide'):
        MultitaskNet(tiny_config(intent_pool=3))


def test_multitask_edge16_preset_has_a_stride_16_grid():
    model = MultitaskNet(preset('edge16'))
    assert model.detector.grid == (22, 40)
    assert model.detector.tap_channels == 160
