"""Darknet layer semantics: reorg, maxpool and batch norm against literal ports of the C code."""

from conftest import DARKNET_CFGS, randomize_bn, shared_file, TINY_CFG
import numpy as np
from pedmtl_ros.errors import ConfigError
from pedmtl_ros.model.darknet import (BN_MOMENTUM, Darknet, darknet_reorg, DarknetBatchNorm,
                                      MaxPoolLayer, ROWS_BN_WIDTH, rows_view)
from pedmtl_ros.model.darknet_cfg import parse_cfg_text, read_cfg
from pedmtl_ros.model.darknet_weights import count_floats
import pytest
import torch


def reorg_cpu(x, w, h, c, batch, stride, forward):
    """Port ``reorg_cpu`` from Darknet's ``blas.c`` line by line."""
    out = np.zeros_like(x)
    out_c = c // (stride * stride)
    for b in range(batch):
        for k in range(c):
            for j in range(h):
                for i in range(w):
                    in_index = i + w * (j + h * (k + c * b))
                    c2 = k % out_c
                    offset = k // out_c
                    w2 = i * stride + offset % stride
                    h2 = j * stride + offset // stride
                    out_index = w2 + w * stride * (h2 + h * stride * (c2 + out_c * b))
                    if forward:
                        out[out_index] = x[in_index]
                    else:
                        out[in_index] = x[out_index]
    return out


def forward_maxpool(x, size, stride, pad):
    """Port ``forward_maxpool_layer`` from Darknet's ``maxpool_layer.c`` line by line."""
    batch, c, h, w = x.shape
    out_h = (h + pad - size) // stride + 1
    out_w = (w + pad - size) // stride + 1
    offset = -(pad // 2)  # C's -l.pad/2 truncates towards zero
    flat = x.ravel()
    out = np.zeros((batch, c, out_h, out_w), dtype=x.dtype)
    for b in range(batch):
        for k in range(c):
            for i in range(out_h):
                for j in range(out_w):
                    best = -np.inf
                    for n in range(size):
                        for m in range(size):
                            cur_h = offset + i * stride + n
                            cur_w = offset + j * stride + m
                            if 0 <= cur_h < h and 0 <= cur_w < w:
                                best = max(best, flat[cur_w + w * (cur_h + h * (k + b * c))])
                    out[b, k, i, j] = best
    return out


def test_darknet_reorg_matches_c_loop():
    x = torch.randn(2, 8, 6, 4)
    got = darknet_reorg(x, 2)
    # the non-reverse layer calls reorg_cpu(input, l.w, l.h, l.c, batch, stride, 0, output)
    want = reorg_cpu(x.numpy().ravel(), 4, 6, 8, 2, 2, False)
    assert got.shape == (2, 32, 3, 2)
    np.testing.assert_array_equal(got.numpy().ravel(), want)


def test_darknet_reorg_differs_from_textbook_space_to_depth():
    x = torch.arange(2 * 4 * 4 * 4, dtype=torch.float32).view(2, 4, 4, 4)
    textbook = torch.nn.functional.pixel_unshuffle(x, 2)
    assert not torch.equal(darknet_reorg(x, 2), textbook)


def test_darknet_reorg_rejects_indivisible_shape():
    with pytest.raises(ValueError, match='does not divide'):
        darknet_reorg(torch.zeros(1, 6, 4, 4), 2)


@pytest.mark.parametrize('size,stride,pad,h,w', [
    (2, 2, 1, 7, 5),   # Darknet's default padding=size-1 on odd sizes (ceil)
    (2, 2, 0, 45, 9),  # the paper cfg: padding=0 floors 45 -> 22
    (2, 1, 1, 5, 6),   # yolov2-tiny's stride-1 pool keeps the size
    (3, 1, 2, 4, 5),   # a centred 3x3 window
    (3, 2, 2, 6, 7),
])
def test_maxpool_matches_c_loop(size, stride, pad, h, w):
    x = torch.randn(2, 3, h, w)
    got = MaxPoolLayer(size, stride, pad)(x)
    np.testing.assert_array_equal(got.numpy(), forward_maxpool(x.numpy(), size, stride, pad))


def test_maxpool_training_gradient_matches_the_strided_views():
    # in training the layer pools with max_pool2d; without autograd, with strided views
    layer = MaxPoolLayer(2, 2, 1)
    x = torch.randn(2, 3, 6, 8, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(2, 3, 3, 4, dtype=torch.float64)
    (layer(x) * weight).sum().backward()
    with torch.no_grad():
        pooled = layer(x)
    views = torch.stack([x[..., dy::2, dx::2] for dy in (0, 1) for dx in (0, 1)])
    want = torch.zeros_like(x)
    winner = views.argmax(0)  # [2, 3, 3, 4]: which of the four views holds each maximum
    for index, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        want[..., dy::2, dx::2] = weight * (winner == index)
    assert x.grad is not None
    torch.testing.assert_close(x.grad, want, rtol=0, atol=0)
    torch.testing.assert_close(layer(x).detach(), pooled, rtol=0, atol=0)


def test_batchnorm_eval_uses_darknet_epsilon():
    bn = DarknetBatchNorm(3)
    randomize_bn(bn, seed=1)
    bn.running_var.copy_(torch.tensor([1e-8, 0.25, 4.0]))
    x = torch.randn(2, 3, 4, 5)
    mean, var = bn.running_mean.view(1, 3, 1, 1), bn.running_var.view(1, 3, 1, 1)
    want = (x - mean) / (var.sqrt() + 1e-6) * bn.weight.view(1, 3, 1, 1) + \
        bn.bias.view(1, 3, 1, 1)
    torch.testing.assert_close(bn.eval()(x), want.detach())


def test_batchnorm_train_updates_rolling_statistics():
    bn = DarknetBatchNorm(2).train()
    x = torch.randn(4, 2, 3, 3) * 3 + 1
    bn(x)
    batch_mean = x.mean(dim=(0, 2, 3))
    batch_var = x.var(dim=(0, 2, 3), unbiased=True)
    m = BN_MOMENTUM
    torch.testing.assert_close(bn.running_mean, m * batch_mean)
    torch.testing.assert_close(bn.running_var, (1 - m) + m * batch_var)


def darknet_train_bn(bn, x):
    """Normalise by the batch statistics as Darknet's ``forward_batchnorm_layer`` does."""
    mean, var = x.mean(dim=(0, 2, 3)), x.var(dim=(0, 2, 3), unbiased=True)
    scale = bn.weight / (var.sqrt() + 1e-6)
    return x * scale.view(1, -1, 1, 1) + (bn.bias - mean * scale).view(1, -1, 1, 1)


@pytest.mark.parametrize('shape', [(2, 3, 4, 5), (1, 2, 1, 3), (8, 4, 9, 16)])
def test_batchnorm_train_matches_darknet_form_and_its_gradient(shape):
    # the fused training op differs from Darknet's form only where the epsilon sits
    bn = DarknetBatchNorm(shape[1]).double().train()
    randomize_bn(bn, seed=2)
    x = (torch.randn(shape, dtype=torch.float64) * 2 + 1).requires_grad_()
    weight = torch.randn(shape, dtype=torch.float64)
    got = bn(x)
    grads = torch.autograd.grad((got * weight).sum(), (x, bn.weight, bn.bias))
    want = darknet_train_bn(bn, x)
    wants = torch.autograd.grad((want * weight).sum(), (x, bn.weight, bn.bias))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    for grad, expected in zip(grads, wants):
        torch.testing.assert_close(grad, expected, rtol=1e-4, atol=1e-4)
    # and not by chance: without the unbiased-variance factor they part by more than 1e-5
    assert (got - want).abs().max() < 1e-5 < (torch.nn.functional.batch_norm(
        x, None, None, bn.weight, bn.bias, True, 0.0, 1e-12) - want).abs().max()


@pytest.mark.parametrize('shape', [(2, 8, 6, 10), (1, 3, 3, 5), (4, 8, 2, 2)])
def test_batchnorm_train_channels_last_few_channels_matches_the_fused_op(shape):
    # channels-last maps under 16 channels train through row sums: the same outputs,
    # gradients and rolling statistics as the fused op on the same values
    bn = DarknetBatchNorm(shape[1]).train()
    randomize_bn(bn, seed=4)
    fused = DarknetBatchNorm(shape[1]).train()
    fused.load_state_dict(bn.state_dict())
    values = torch.randn(shape) * 3 + 2
    weight = torch.randn(shape)
    x = values.contiguous(memory_format=torch.channels_last).requires_grad_()
    got = bn(x)
    assert type(got.grad_fn).__name__ == 'RowsBatchNormBackward'
    assert got.is_contiguous(memory_format=torch.channels_last)
    grads = torch.autograd.grad((got * weight).sum(), (x, bn.weight, bn.bias))
    y = values.clone().requires_grad_()
    want = fused(y)
    assert type(want.grad_fn).__name__ != 'RowsBatchNormBackward'
    wants = torch.autograd.grad((want * weight).sum(), (y, fused.weight, fused.bias))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    for grad, expected in zip(grads, wants):
        torch.testing.assert_close(grad, expected, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(bn.running_mean, fused.running_mean)
    torch.testing.assert_close(bn.running_var, fused.running_var)


def test_batchnorm_train_channels_last_without_input_gradient_trains_its_weights():
    # an input that needs no gradient (a frozen conv before it): only weight and bias get one
    bn = DarknetBatchNorm(8).train()
    randomize_bn(bn, seed=5)
    fused = DarknetBatchNorm(8).train()
    fused.load_state_dict(bn.state_dict())
    values = torch.randn(2, 8, 4, 6) * 2 - 1
    got = bn(values.contiguous(memory_format=torch.channels_last))
    want = fused(values)
    weight = torch.randn(values.shape)
    grads = torch.autograd.grad((got * weight).sum(), (bn.weight, bn.bias))
    wants = torch.autograd.grad((want * weight).sum(), (fused.weight, fused.bias))
    for grad, expected in zip(grads, wants):
        torch.testing.assert_close(grad, expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize('layout, channels, dtype', [
    (torch.contiguous_format, 8, torch.float32), (torch.channels_last, 16, torch.float32),
    (torch.channels_last, 8, torch.float64)])
def test_batchnorm_train_keeps_the_fused_op_elsewhere(layout, channels, dtype):
    bn = DarknetBatchNorm(channels).to(dtype).train()
    x = torch.randn(2, channels, 4, 6, dtype=dtype).contiguous(memory_format=layout)
    assert type(bn(x.requires_grad_()).grad_fn).__name__ != 'RowsBatchNormBackward'


def test_rows_view_is_a_view_of_whole_pixels():
    x = torch.randn(2, 8, 3, 4).contiguous(memory_format=torch.channels_last)
    rows, k = rows_view(x)
    assert k * 8 >= ROWS_BN_WIDTH and rows.shape == (2 * 3 * 4 // k, k * 8)
    assert rows.data_ptr() == x.data_ptr()
    # row 0 holds pixels (0, 0, 0), (0, 0, 1), ... with their channels side by side
    torch.testing.assert_close(rows[0, 8:16], x[0, :, 0, 1])
    odd = torch.randn(1, 8, 3, 5).contiguous(memory_format=torch.channels_last)
    assert rows_view(odd)[1] == 1  # 15 pixels: one a row


def test_batchnorm_train_one_value_a_channel_returns_the_bias():
    bn = DarknetBatchNorm(3).train()
    randomize_bn(bn, seed=3)
    mean, var = bn.running_mean.clone(), bn.running_var.clone()
    x = torch.randn(1, 3, 1, 1)
    torch.testing.assert_close(bn(x), bn.bias.detach().view(1, 3, 1, 1))
    m = BN_MOMENTUM
    torch.testing.assert_close(bn.running_mean, (1 - m) * mean + m * x.flatten())
    torch.testing.assert_close(bn.running_var, (1 - m) * var)


def test_darknet_paper_cfg_shapes():
    from pedmtl_ros.config import config_dir
    _, sections = read_cfg(config_dir() / 'pedmtl-yolov2.cfg')
    net = Darknet(sections).eval()
    assert (net.height, net.width) == (360, 640)
    assert net.shapes[-1] == (45, 11, 20)  # A * (5 + C) = 5 * 9
    assert net.shapes[net.conv_index(18)] == (1024, 11, 20)
    # the passthrough starts at the 22x40 level, as 26x26 does at 416x416
    assert (512, 22, 40) in net.shapes
    with torch.no_grad():
        out = net(torch.rand(1, 3, 360, 640))
    assert out.shape == (1, 45, 11, 20)


@pytest.mark.parametrize('name,grid,channels', [
    ('yolov2-voc.cfg', (13, 13), 125), ('yolov2.cfg', (19, 19), 425),
    ('yolov2-tiny-voc.cfg', (13, 13), 125), ('yolov2-tiny.cfg', (13, 13), 425),
    ('darknet19.cfg', (1, 1), 1000), ('darknet19_448.cfg', (1, 1), 1000)])
def test_darknet_builds_shared_cfgs(name, grid, channels):
    _, sections = read_cfg(shared_file('data', 'darknet', name))
    net = Darknet(sections)
    assert net.shapes[-1] == (channels,) + grid


def test_darknet_yolov2_voc_count_equals_darknets():
    _, sections = read_cfg(shared_file('data', 'darknet', 'yolov2-voc.cfg'))
    net = Darknet(sections)
    # Darknet prints 50,676,061 for yolov2-voc.cfg: every float its weights file holds
    assert count_floats(net) == 50_676_061
    trainable = sum(p.numel() for p in net.parameters())
    rolling = sum(b.numel() for b in net.buffers())
    assert trainable + rolling == count_floats(net)


def test_darknet_forward_runs_tiny_cfg():
    net = Darknet(parse_cfg_text(TINY_CFG)).eval()
    with torch.no_grad():
        out = net(torch.rand(2, 3, 64, 96))
    assert out.shape == (2, 45, 8, 12)


@pytest.mark.parametrize('edit,message', [
    (('layers=-4', 'layers=-40'), 'must name earlier layers'),
    (('classes=4', 'classes=5'), 'region needs'),
    (('activation=leaky', 'activation=swishy'), 'unsupported activation'),
    (('[reorg]', '[upsample]'), 'unsupported layer type'),
])
def test_darknet_rejects_inconsistent_cfg(edit, message):
    text = TINY_CFG.replace(*edit)
    with pytest.raises(ConfigError, match=message):
        Darknet(parse_cfg_text(text, 'bad.cfg'))


def test_darknet_shared_dir_holds_real_cfgs():
    assert shared_file('data', 'darknet', 'yolov2-voc.cfg').parent == DARKNET_CFGS


def test_fuse_batchnorm_keeps_outputs():
    import copy
    from pedmtl_ros.model.darknet import fuse_batchnorm
    net = Darknet(parse_cfg_text(TINY_CFG)).eval()
    randomize_bn(net, seed=3)
    fused = copy.deepcopy(net)
    assert fuse_batchnorm(fused) == 7  # every conv but the linear output conv
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(fused(x), net(x), atol=1e-4, rtol=1e-4)


@pytest.mark.skipif(not torch.backends.mkldnn.is_available(), reason='needs oneDNN')
def test_pack_convolutions_keeps_outputs_at_other_sizes_and_layouts():
    import copy
    from pedmtl_ros.model.darknet import fuse_batchnorm, pack_convolutions, PackedConvLayer
    net = Darknet(parse_cfg_text(TINY_CFG)).eval()
    randomize_bn(net, seed=4)
    packed = copy.deepcopy(net)
    fuse_batchnorm(packed)
    example = torch.rand(1, 3, 64, 96).contiguous(memory_format=torch.channels_last)
    assert pack_convolutions(packed, example) == len(net.conv_layers)
    assert all(isinstance(packed.layers[i], PackedConvLayer) for i in net.conv_layers)
    assert 'post_op=leaky_relu' in repr(packed.layers[0])
    assert 'post_op=none' in repr(packed.layers[net.conv_layers[-1]])  # the linear output
    for shape, layout in (((1, 3, 64, 96), torch.channels_last),
                          ((2, 3, 32, 64), torch.contiguous_format)):
        x = torch.rand(shape).contiguous(memory_format=layout)
        with torch.no_grad():
            torch.testing.assert_close(packed(x), net(x), atol=1e-4, rtol=1e-4)


def test_packed_conv_layer_refuses_what_it_cannot_fuse():
    from pedmtl_ros.model.darknet import ConvLayer, PackedConvLayer
    layer = ConvLayer(3, 4, 3, 1, 1, 1, True, torch.nn.LeakyReLU(0.1))
    with pytest.raises(ValueError, match='batch norm folded first'):
        PackedConvLayer(layer, (1, 3, 8, 8))
    layer = ConvLayer(3, 4, 3, 1, 1, 1, False, torch.nn.Softmax(dim=1))
    with pytest.raises(ValueError, match='cannot fuse activation Softmax'):
        PackedConvLayer(layer, (1, 3, 8, 8))
    layer = ConvLayer(3, 4, 3, 1, 1, 1, False, torch.nn.ReLU()).double()
    with pytest.raises(ValueError, match='float32 or bfloat16 CPU weights, got torch.float64'):
        PackedConvLayer(layer, (1, 3, 8, 8))


@pytest.mark.parametrize('dtype,enabled', [(torch.float64, True), (torch.float32, False)])
def test_pack_convolutions_leaves_the_net_alone_without_float32_and_onednn(dtype, enabled):
    from pedmtl_ros.model.darknet import fuse_batchnorm, pack_convolutions
    net = Darknet(parse_cfg_text(TINY_CFG)).eval().to(dtype)
    fuse_batchnorm(net)
    with torch.backends.mkldnn.flags(enabled=enabled):
        assert pack_convolutions(net, torch.rand(1, 3, 64, 96, dtype=dtype)) == 0
    assert not any(type(layer).__name__ == 'PackedConvLayer' for layer in net.layers)
