"""Darknet weights files: the header, the per-layer order, partial and bad files."""

from conftest import randomize_bn, TINY_CFG
import numpy as np
from pedmtl_ros.errors import WeightsError
from pedmtl_ros.model.darknet import Darknet
from pedmtl_ros.model.darknet_cfg import parse_cfg_text
from pedmtl_ros.model.darknet_weights import (count_floats, load_darknet_weights, read_header,
                                              save_darknet_weights)
import pytest
import torch


def _net(seed, text=TINY_CFG):
    torch.manual_seed(seed)
    net = Darknet(parse_cfg_text(text))
    randomize_bn(net, seed)
    return net.eval()


def _assert_same(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        torch.testing.assert_close(sa[key], sb[key], rtol=0, atol=0, msg=key)


@pytest.mark.parametrize('major,minor,seen_bytes', [(0, 2, 8), (0, 1, 4), (1, 0, 8)])
def test_weights_round_trip(tmp_path, major, minor, seen_bytes):
    source, target = _net(0), _net(1)
    path = tmp_path / 'tiny.weights'
    written = save_darknet_weights(source, path, seen=123456, major=major, minor=minor)
    assert written == count_floats(source)
    assert path.stat().st_size == 12 + seen_bytes + 4 * written
    loaded, seen = load_darknet_weights(target, path)
    assert (loaded, seen) == (len(target.conv_layers), 123456)
    _assert_same(source, target)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(source(x), target(x))


def test_weights_file_order_is_biases_scales_mean_var_weights(tmp_path):
    net = _net(0)
    path = tmp_path / 'order.weights'
    save_darknet_weights(net, path)
    floats = np.fromfile(path, '<f4', offset=20)
    first = net.layers[0]
    n = first.conv.weight.shape[0]
    expected = torch.cat([first.bn.bias, first.bn.weight, first.bn.running_mean,
                          first.bn.running_var, first.conv.weight.flatten()]).detach().numpy()
    np.testing.assert_array_equal(floats[:expected.size], expected)
    assert expected.size == 4 * n + first.conv.weight.numel()


def test_weights_partial_file_fills_leading_convs(tmp_path):
    # like darknet19_448.conv.23: a file written from the first layers of a larger network
    cut = TINY_CFG.index('[maxpool]', TINY_CFG.index('[maxpool]') + 1)
    prefix = _net(0, TINY_CFG[:cut])
    path = tmp_path / 'partial.weights'
    save_darknet_weights(prefix, path)
    full = _net(1)
    untouched = full.layers[-2].conv.weight.detach().clone()
    loaded, _ = load_darknet_weights(full, path)
    assert loaded == len(prefix.conv_layers) == 2
    torch.testing.assert_close(full.layers[0].conv.weight, prefix.layers[0].conv.weight)
    torch.testing.assert_close(full.layers[-2].conv.weight, untouched)


def test_weights_rejects_file_ending_inside_layer(tmp_path):
    path = tmp_path / 'cut.weights'
    save_darknet_weights(_net(0), path)
    path.write_bytes(path.read_bytes()[:-40])
    target = _net(1)
    last = len(target.conv_layers)
    with pytest.raises(WeightsError, match=f'file ends inside conv layer {last} ') as info:
        load_darknet_weights(target, path)
    assert str(path) in str(info.value)


def test_weights_rejects_leftover_floats(tmp_path):
    path = tmp_path / 'long.weights'
    save_darknet_weights(_net(0), path)
    path.write_bytes(path.read_bytes() + b'\0' * 16)
    with pytest.raises(WeightsError, match='4 floats left over'):
        load_darknet_weights(_net(1), path)


def test_weights_rejects_missing_and_truncated_header(tmp_path):
    with pytest.raises(WeightsError, match='cannot read weights'):
        load_darknet_weights(_net(0), tmp_path / 'absent.weights')
    with pytest.raises(WeightsError, match='truncated header'):
        read_header(b'\0' * 15, 'short.weights')
