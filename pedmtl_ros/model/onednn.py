"""
Convolutions prepacked for oneDNN, for CPU inference.

A plain ``nn.Conv2d`` reorders its weights into oneDNN's blocked format on every call. At
batch 1, on a small map (20480 input values or fewer, a kernel of 3 or less), PyTorch skips
oneDNN and runs its own im2col convolution, which for the ConvLSTM's 3x3 convolutions on a
22x40 map took 2-2.5 times as long (BENCHMARKS.md). A packed convolution reorders the weights
once, for the input size it will see, and always runs through oneDNN, with an activation as
the convolution's post-op where one follows.
"""

import torch
from torch import nn

PACKED_DTYPES = (torch.float32, torch.bfloat16)


def bf16_supported():
    """
    Tell whether oneDNN has a bfloat16 path on this CPU.

    It needs AVX-512 (BW, VL and DQ), AVX-NE-CONVERT or AMX. On a CPU with AVX2 alone, such
    as one AMD EPYC of RESULTS.md, reordering a bfloat16 weight for oneDNN fails.

    :returns: ``torch.ops.mkldnn._is_mkldnn_bf16_supported()``, ``False`` where oneDNN or that
        query is missing
    """
    query = getattr(torch.ops.mkldnn, '_is_mkldnn_bf16_supported', None)
    return bool(torch.backends.mkldnn.is_available() and query is not None and query())


def bf16_native():
    """
    Tell whether this CPU has bfloat16 arithmetic units (AMX or AVX-512 BF16).

    Without them, bfloat16 arithmetic (``torch.autocast`` on the CPU among it) is emulated, and
    slower than float32: an edge16 detector training step took 7–8 times as long on a CPU
    with AVX2 alone (RESULTS.md).

    :returns: ``True`` where ``torch.cpu`` reports AMX tiles or AVX-512 BF16
    """
    checks = ('_is_amx_tile_supported', '_is_avx512_bf16_supported')
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in checks)


def can_pack(device, dtype):
    """
    Tell whether convolutions of this device and dtype can be packed here.

    :param device: the weights' device
    :param dtype: the weights' dtype
    :returns: ``True`` with oneDNN available and on (``torch.backends.mkldnn``), on the CPU, in
        float32, or in bfloat16 where oneDNN has a bfloat16 path (:func:`bf16_supported`)
    """
    mkldnn = torch.backends.mkldnn
    return bool(mkldnn.is_available() and mkldnn.enabled and
                torch.device(device).type == 'cpu' and dtype in PACKED_DTYPES and
                (dtype != torch.bfloat16 or bf16_supported()) and
                hasattr(torch.ops.mkldnn, '_convolution_pointwise') and
                hasattr(torch.ops.mkldnn, '_reorder_convolution_weight'))


class PackedConv2d(nn.Module):
    """
    An ``nn.Conv2d`` with its weights reordered once for oneDNN, and an optional post-op.

    The output is that of the convolution it replaces (within float rounding, then the post-op),
    channels-last, for an input of any size. Inference only: the packed weights are not
    parameters (they neither train nor save), and a module holding them cannot be deep-copied.
    """

    def __init__(self, conv, input_shape, post_op='none', scalars=()):
        """
        Pack a convolution's weights.

        :param conv: an ``nn.Conv2d``, float32 or bfloat16, on the CPU
        :param input_shape: ``[N, C_in, H, W]`` of the inputs it will see
        :param post_op: oneDNN's name of the activation to fuse (``none``, ``relu``,
            ``leaky_relu``, ``sigmoid``)
        :param scalars: the activation's parameters (``leaky_relu``: its slope)
        :raises ValueError: for weights of another dtype or device
        """
        super().__init__()
        if conv.weight.device.type != 'cpu' or conv.weight.dtype not in PACKED_DTYPES:
            raise ValueError(f'{type(self).__name__} packs float32 or bfloat16 CPU weights, got '
                             f'{conv.weight.dtype} on {conv.weight.device}')
        self.in_channels, self.out_channels = conv.in_channels, conv.out_channels
        self.kernel_size = conv.kernel_size
        self.args = (list(conv.padding), list(conv.stride), list(conv.dilation), conv.groups)
        self.post_op = post_op
        self.scalars = list(scalars)
        self.shape = (conv.out_channels, conv.in_channels // conv.groups) + conv.kernel_size
        with torch.no_grad():
            self.weight = torch.ops.mkldnn._reorder_convolution_weight(
                conv.weight.detach(), *self.args, list(input_shape))  # opaque oneDNN tensor
        self.bias = None if conv.bias is None else conv.bias.detach().clone()

    def extra_repr(self):
        """
        Describe the layer.

        :returns: the weight shape, stride, padding and post-op
        """
        return (f'weight={list(self.shape)}, stride={self.args[1]}, padding={self.args[0]}, '
                f'post_op={self.post_op}')

    def forward(self, x):
        """
        Apply the convolution and its post-op.

        :param x: ``[N, C_in, H, W]``, of the weights' dtype
        :returns: ``[N, C_out, H', W']``, channels-last
        """
        pointwise = torch.ops.mkldnn._convolution_pointwise
        return pointwise(x, self.weight, self.bias, *self.args, self.post_op, self.scalars, '')
