"""YOLOv2 trunk/rest split at the tapped conv layer."""

from conftest import randomize_bn, TINY_CFG, TINY_TAP
from pedmtl_ros.config import preset
from pedmtl_ros.errors import ConfigError
from pedmtl_ros.model.yolov2 import YOLOv2
import pytest
import torch


def _tiny(tap=TINY_TAP):
    torch.manual_seed(0)
    model = YOLOv2(TINY_CFG, tap)
    randomize_bn(model)
    return model.eval()


def test_yolov2_trunk_then_rest_equals_forward():
    model = _tiny()
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        tap, cache = model.trunk(x)
        split = model.rest(cache)
        whole = model(x)
    assert tap.shape == (2, 32, 8, 12)
    torch.testing.assert_close(split, whole)
    # the trunk keeps only the tap and the passthrough source
    assert sorted(cache) == [4, 6]


def test_yolov2_tap_is_output_of_nth_conv_after_bn_and_activation():
    model = _tiny()
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        tap, _ = model.trunk(x)
        y = x
        for layer in list(model.net.layers)[:6]:
            y = layer(y)
        conv = model.net.layers[6]  # conv layer 4 of the cfg
        before_act = conv.bn(conv.conv(y))
    assert model.net.conv_index(TINY_TAP) == 6
    assert (before_act < 0).any()
    torch.testing.assert_close(tap, torch.nn.functional.leaky_relu(before_act, 0.1))


def test_yolov2_region_metadata():
    model = _tiny()
    assert (model.num_anchors, model.num_classes, model.grid) == (5, 4, (8, 12))
    assert model.anchors[1] == (2.0, 3.0)
    assert model.input_size == (64, 96)


@pytest.mark.parametrize('layer,channels', [(17, 512), (18, 1024), (19, 1024), (20, 1024)])
def test_yolov2_paper_taps_for_table2_layers(layer, channels):
    model = YOLOv2(preset('paper').cfg_text, layer)
    assert model.tap_channels == channels
    assert model.grid == (11, 20)


def test_yolov2_rejects_tap_on_another_grid():
    with pytest.raises(ConfigError, match='association needs them equal'):
        YOLOv2(TINY_CFG, 2)
    with pytest.raises(ConfigError, match='out of range'):
        YOLOv2(TINY_CFG, 99)


def test_yolov2_rejects_cfg_without_region():
    text = TINY_CFG[:TINY_CFG.index('[region]')]
    with pytest.raises(ConfigError, match='must end with a \\[region\\]'):
        YOLOv2(text)


def test_yolov2_freeze_trunk_stops_the_trunk_and_leaves_the_rest_training():
    model = _tiny().train()
    model.freeze_trunk()
    frozen = list(model.net.layers)[:model.split]
    assert not any(p.requires_grad for layer in frozen for p in layer.parameters())
    assert not any(layer.training for layer in frozen)  # batch-norm statistics stay
    rest = list(model.net.layers)[model.split:]
    assert all(p.requires_grad for layer in rest for p in layer.parameters())
    assert all(layer.training for layer in rest)
    with pytest.raises(ValueError, match='a plain detector has no tapped conv'):
        _tiny(tap=None).freeze_trunk()
