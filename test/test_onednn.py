"""Convolutions prepacked for oneDNN."""

import types

from pedmtl_ros.model.onednn import bf16_native, bf16_supported, can_pack, PackedConv2d
import pytest
import torch

needs_onednn = pytest.mark.skipif(not torch.backends.mkldnn.is_available(),
                                  reason='needs oneDNN')


@needs_onednn
@pytest.mark.parametrize('post_op,act', [('none', torch.nn.Identity()),
                                         ('relu', torch.nn.ReLU()),
                                         ('leaky_relu', torch.nn.LeakyReLU(0.1))])
def test_packed_conv2d_equals_the_convolution_and_its_activation(post_op, act):
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(3, 8, 3, padding=1).eval()
    packed = PackedConv2d(conv, (1, 3, 5, 7), post_op, [0.1] if post_op == 'leaky_relu' else [])
    assert (packed.in_channels, packed.out_channels, packed.kernel_size) == (3, 8, (3, 3))
    assert f'post_op={post_op}' in repr(packed)
    # the size it was packed for, another batch and size, and either layout in
    for shape, layout in (((1, 3, 5, 7), torch.contiguous_format),
                          ((2, 3, 4, 6), torch.channels_last)):
        x = torch.randn(shape).contiguous(memory_format=layout)
        with torch.inference_mode():
            got, want = packed(x), act(conv(x))
        assert got.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_packed_conv2d_refuses_weights_it_cannot_pack():
    with pytest.raises(ValueError, match='PackedConv2d packs float32 or bfloat16 CPU weights, '
                                         'got torch.float64 on cpu'):
        PackedConv2d(torch.nn.Conv2d(3, 4, 3).double(), (1, 3, 8, 8))


def test_can_pack_needs_onednn_on_the_cpu_in_float32_or_bfloat16():
    available = torch.backends.mkldnn.is_available()
    assert can_pack('cpu', torch.float32) == available
    assert can_pack('cpu', torch.bfloat16) == (available and bf16_supported())
    assert not can_pack('cpu', torch.float64)
    assert not can_pack('cuda', torch.float32)
    with torch.backends.mkldnn.flags(enabled=False):
        assert not can_pack('cpu', torch.float32)


@needs_onednn
def test_bf16_supported_follows_onednn_and_gates_bf16_packing(monkeypatch):
    for answer in (False, True):
        monkeypatch.setattr(torch.ops.mkldnn, '_is_mkldnn_bf16_supported', lambda: answer)
        assert bf16_supported() is answer
        assert can_pack('cpu', torch.bfloat16) is answer
        assert can_pack('cpu', torch.float32)  # float32 packs either way
    # a torch without the query: deleting the attribute is not enough, since torch.ops
    # namespaces look a registered op up again on the next access (and find it on a CPU with
    # AVX-512 BF16), so the namespace is replaced by one that has no ops
    monkeypatch.setattr(torch.ops, 'mkldnn', types.SimpleNamespace())
    assert bf16_supported() is False
    assert not can_pack('cpu', torch.bfloat16)


def test_bf16_native_needs_amx_or_avx512_bf16(monkeypatch):
    for amx, avx512 in ((False, False), (True, False), (False, True)):
        monkeypatch.setattr(torch.cpu, '_is_amx_tile_supported', lambda: amx)
        monkeypatch.setattr(torch.cpu, '_is_avx512_bf16_supported', lambda: avx512)
        assert bf16_native() is (amx or avx512)
    monkeypatch.delattr(torch.cpu, '_is_amx_tile_supported')
    monkeypatch.delattr(torch.cpu, '_is_avx512_bf16_supported')
    assert bf16_native() is False
