"""
Build a Darknet network from cfg sections, reproducing Darknet's layer semantics.

Darknet conventions kept here: leaky ReLU slope 0.1; batch norm as
``(x - mean) / (sqrt(var) + 1e-6)`` (training's fused form differs only in where the epsilon
sits: :class:`DarknetBatchNorm`); maxpool output
``(w + padding - size) // stride + 1`` with ``padding // 2`` on the top-left; ``route`` indices
relative to the current layer; ``reorg`` indexed exactly as ``reorg_cpu`` (forward=0) indexes.
"""

import math

from pedmtl_ros.errors import ConfigError
from pedmtl_ros.model.onednn import can_pack, PackedConv2d
import torch
from torch import nn
import torch.nn.functional as F

BN_EPS = 1e-6
# under the square root in training's fused batch norm: 1 / sqrt(1e-12) is Darknet's
# 1 / (0 + 1e-6) on a constant channel
TRAIN_BN_EPS = 1e-12
# Darknet updates rolling statistics at 0.01 over 80k+ iterations; the short CPU trainings
# here move the weights too fast for such a slow average, so they use PyTorch's 0.1
BN_MOMENTUM = 0.1
LEAKY_SLOPE = 0.1
# channels-last maps of fewer channels than this train through sums over the rows of their
# memory (:class:`RowsBatchNorm`): at ``[8, 8, 360, 640]`` (edge16's first conv over a batch of
# 8) PyTorch's fused kernel took 38-65 ms forward and 54-201 ms backward on this project's
# CPU, the row sums 14-37 and 18-44 ms; from 16 channels the fused kernel is the faster
ROWS_BN_CHANNELS = 16
# the rows the row sums reduce hold at least this many values (a wide, vectorized reduction)
ROWS_BN_WIDTH = 64


def rows_view(x):
    """
    View a channels-last map's memory as rows of whole pixels.

    :param x: ``[N, C, H, W]``, channels-last contiguous
    :returns: ``(rows, k)``: ``rows`` is ``[N * H * W / k, k * C]``, ``k`` pixels a row (a
        power of two, so that a row holds at least :data:`ROWS_BN_WIDTH` values where the
        pixel count allows)
    """
    n, c, h, w = x.shape
    pixels = n * h * w
    k = 1
    while k * c < ROWS_BN_WIDTH and pixels % (2 * k) == 0:
        k *= 2
    # [N, C, H, W] channels-last -> [N, H, W, C] (contiguous) -> [N H W / k, k C]: views
    return x.permute(0, 2, 3, 1).reshape(pixels // k, k * c), k


class RowsBatchNorm(torch.autograd.Function):
    """
    Training batch norm of a channels-last map, as ``F.batch_norm`` computes it, by row sums.

    The statistics are per-column sums of :func:`rows_view`'s rows, combined in float64, the
    variance over the centred values; the outputs are one ``addcmul``. Against a float64
    reference at ``[8, 8, 360, 640]`` its outputs were within 5e-7, ``F.batch_norm``'s
    channels-last kernel's within 9e-4.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, running_mean, running_var, momentum, eps):
        """
        Normalise by the batch statistics; update the rolling ones (unbiased variance).

        :param ctx: autograd's context
        :param x: ``[N, C, H, W]`` float32, channels-last contiguous, more than one value a
            channel
        :param weight: ``[C]``
        :param bias: ``[C]``
        :param running_mean: ``[C]``, updated in place
        :param running_var: ``[C]``, updated in place
        :param momentum: the rolling statistics' update rate
        :param eps: added to the biased variance under the square root
        :returns: ``[N, C, H, W]`` channels-last
        """
        n, c, h, w = x.shape
        rows, k = rows_view(x)
        count = rows.shape[0] * k
        mean = rows.sum(0).double().view(k, c).sum(0) / count
        centred = torch.sub(rows, mean.float().repeat(k)).square_()
        var = centred.sum(0).double().view(k, c).sum(0) / count
        del centred
        invstd = torch.rsqrt(var + eps).float()
        mean = mean.float()
        scale = weight * invstd
        y = torch.addcmul((bias - mean * scale).repeat(k), rows, scale.repeat(k))
        running_mean.mul_(1 - momentum).add_(momentum * mean)
        running_var.mul_(1 - momentum).add_(momentum * var.float() * (count / (count - 1)))
        ctx.save_for_backward(x, weight, mean, invstd)
        # [N H W / k, k C] -> [N, H, W, C] -> [N, C, H, W] channels-last: views
        return y.view(n, h, w, c).permute(0, 3, 1, 2)

    @staticmethod
    def backward(ctx, grad):
        """
        Back-propagate ``grad`` through the normalisation.

        :param ctx: autograd's context
        :param grad: ``[N, C, H, W]``
        :returns: the gradients of ``x`` (``[N, C, H, W]`` channels-last; ``None`` where it
            needs none), ``weight`` and ``bias`` (``[C]``), and ``None`` for the rest
        """
        x, weight, mean, invstd = ctx.saved_tensors
        n, c, h, w = x.shape
        rows, k = rows_view(x)
        grads, _ = rows_view(grad.contiguous(memory_format=torch.channels_last))
        count = rows.shape[0] * k
        grad_bias = grads.sum(0).view(k, c).sum(0)
        # sum(grad * xhat), xhat = (x - mean) * invstd
        grad_weight = ((grads * rows).sum(0).view(k, c).sum(0) - mean * grad_bias) * invstd
        if not ctx.needs_input_grad[0]:
            return None, grad_weight, grad_bias, None, None, None, None
        # dx = weight * invstd * (grad - grad_bias / count - xhat * grad_weight / count)
        #    = a * grad + b * x + (-a * grad_bias / count - b * mean)
        a = weight * invstd
        b = -a * invstd * grad_weight / count
        dx = torch.addcmul((-a * grad_bias / count - b * mean).repeat(k), grads, a.repeat(k))
        dx.addcmul_(rows, b.repeat(k))
        return (dx.view(n, h, w, c).permute(0, 3, 1, 2), grad_weight, grad_bias,
                None, None, None, None)


class DarknetBatchNorm(nn.Module):
    """
    Batch norm with Darknet's epsilon placement: ``(x - mean) / (sqrt(var) + 1e-6)``.

    ``weight`` holds Darknet's ``scales``, ``bias`` its ``biases``; the rolling statistics are
    buffers, updated in training at :data:`BN_MOMENTUM` with the unbiased batch variance, as
    Darknet does. Inference (and :func:`fuse_batchnorm`) uses Darknet's form exactly. Training
    normalises with PyTorch's fused batch norm, ``(x - mean) / sqrt(var + 1e-12)`` over the
    biased batch variance, its weight scaled to Darknet's unbiased one. Its forward and
    backward passes take a quarter to a third of the time of the same arithmetic spelled out
    (25.8 against 76.5 ms at ``[8, 16, 180, 320]`` on this project's CPU); a float32
    channels-last map of under :data:`ROWS_BN_CHANNELS` channels on the CPU takes
    :class:`RowsBatchNorm` instead, the same arithmetic faster there. The two forms differ
    only in where the epsilon sits, by about ``1e-6 / sqrt(var)`` relative (both give about
    ``1e6`` on a constant channel).
    """

    def __init__(self, channels):
        """
        Create the parameters and rolling statistics.

        :param channels: the number of channels
        """
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer('running_mean', torch.zeros(channels))
        self.register_buffer('running_var', torch.ones(channels))

    def forward(self, x):
        """
        Normalise, scale and shift.

        :param x: ``[N, C, H, W]``
        :returns: ``[N, C, H, W]``
        """
        count = x.numel() // x.shape[1]  # values a channel
        if self.training and count > 1:
            # the fused op divides by the biased deviation, sqrt((count - 1) / count) times
            # Darknet's unbiased one: the weight takes that factor
            weight = self.weight * math.sqrt((count - 1) / count)
            if (x.shape[1] < ROWS_BN_CHANNELS and x.dtype == torch.float32 and
                    x.device.type == 'cpu' and
                    x.is_contiguous(memory_format=torch.channels_last)):
                return RowsBatchNorm.apply(x, weight, self.bias, self.running_mean,
                                           self.running_var, BN_MOMENTUM, TRAIN_BN_EPS)
            return F.batch_norm(x, self.running_mean, self.running_var, weight, self.bias,
                                True, BN_MOMENTUM, TRAIN_BN_EPS)
        if self.training:
            # one value a channel: it is its own mean, with no variance, and leaves the bias
            mean = x.mean(dim=(0, 2, 3))
            with torch.no_grad():
                self.running_mean.mul_(1 - BN_MOMENTUM).add_(BN_MOMENTUM * mean)
                self.running_var.mul_(1 - BN_MOMENTUM)
            return (x - mean[None, :, None, None]) * (self.weight / BN_EPS)[None, :, None, None] \
                + self.bias[None, :, None, None]
        mean, var = self.running_mean, self.running_var
        scale = self.weight / (var.sqrt() + BN_EPS)
        shift = self.bias - mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


def activation(name, where):
    """
    Make a Darknet activation.

    :param name: ``leaky``, ``linear``, ``relu`` or ``logistic``
    :param where: the section, for messages
    :returns: an ``nn.Module``
    :raises ConfigError: for an unsupported activation
    """
    if name == 'leaky':
        return nn.LeakyReLU(LEAKY_SLOPE)
    if name == 'linear':
        return nn.Identity()
    if name == 'relu':
        return nn.ReLU()
    if name == 'logistic':
        return nn.Sigmoid()
    raise ConfigError(where, f'unsupported activation {name!r}')


class ConvLayer(nn.Module):
    """``[convolutional]``: conv, optional batch norm, activation."""

    def __init__(self, in_channels, filters, size, stride, padding, groups, batch_normalize,
                 act):
        """
        Create the layer.

        :param in_channels: input channels
        :param filters: output channels
        :param size: kernel size
        :param stride: stride
        :param padding: zero padding on every side
        :param groups: convolution groups
        :param batch_normalize: whether a batch norm follows (the conv then has no bias)
        :param act: the activation module
        """
        super().__init__()
        self.conv = nn.Conv2d(in_channels, filters, size, stride, padding, groups=groups,
                              bias=not batch_normalize)
        self.bn = DarknetBatchNorm(filters) if batch_normalize else None
        self.act = act

    def forward(self, x):
        """
        Apply the layer.

        :param x: ``[N, C_in, H, W]``
        :returns: ``[N, filters, H', W']``
        """
        x = self.conv(x)
        if self.bn is not None:
            x = self.bn(x)
        return self.act(x)


def fuse_batchnorm(module):
    """
    Fold every Darknet batch norm into its convolution, in place (inference only).

    ``conv(x) * scale + shift`` becomes one convolution with weights ``W * scale`` and bias
    ``b * scale + shift``, where ``scale = gamma / (sqrt(var) + 1e-6)`` and
    ``shift = beta - mean * scale``: the same output in one pass fewer.

    :param module: any module holding :class:`ConvLayer` s (eval mode)
    :returns: the number of layers fused
    """
    fused = 0
    for layer in module.modules():
        if isinstance(layer, ConvLayer) and layer.bn is not None:
            bn, conv = layer.bn, layer.conv
            with torch.no_grad():
                scale = bn.weight / (bn.running_var.sqrt() + BN_EPS)
                shift = bn.bias - bn.running_mean * scale
                new = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size,
                                conv.stride, conv.padding, groups=conv.groups, bias=True)
                new.to(conv.weight.device, conv.weight.dtype)
                new.weight.copy_(conv.weight * scale[:, None, None, None])
                new.bias.copy_(shift if conv.bias is None else conv.bias * scale + shift)
            layer.conv, layer.bn = new, None
            fused += 1
    return fused


# oneDNN's names of the activations it can run as a convolution's post-op
_POST_OPS = {nn.LeakyReLU: 'leaky_relu', nn.Identity: 'none', nn.ReLU: 'relu',
             nn.Sigmoid: 'sigmoid'}


class PackedConvLayer(PackedConv2d):
    """
    A batch-norm-folded :class:`ConvLayer` for CPU inference through oneDNN.

    The weights are reordered once, into the blocked format oneDNN picks for the input size
    given, instead of on every call, and the activation runs as the convolution's post-op
    instead of as a second pass over the output (:class:`~pedmtl_ros.model.onednn.PackedConv2d`).
    """

    def __init__(self, layer, input_shape):
        """
        Pack a layer's weights.

        :param layer: a :class:`ConvLayer` without batch norm (:func:`fuse_batchnorm`), float32
            or bfloat16, on the CPU, with a leaky, linear, relu or logistic activation
        :param input_shape: ``[N, C_in, H, W]`` of the inputs it will see
        :raises ValueError: for a layer with batch norm, another activation, dtype or device
        """
        if layer.bn is not None:
            raise ValueError('PackedConvLayer needs the batch norm folded first '
                             '(fuse_batchnorm)')
        post_op = _POST_OPS.get(type(layer.act))
        if post_op is None:
            raise ValueError(f'PackedConvLayer cannot fuse activation {type(layer.act).__name__}')
        scalars = [layer.act.negative_slope] if post_op == 'leaky_relu' else []
        super().__init__(layer.conv, input_shape, post_op, scalars)


def pack_convolutions(net, images):
    """
    Replace a network's folded convolutions with :class:`PackedConvLayer` s, in place.

    One forward pass on ``images`` records each layer's input size. Where oneDNN is missing or
    switched off (``torch.backends.mkldnn``), or the images are not float32 or bfloat16 on
    the CPU (the network's dtype), nothing changes.

    :param net: a :class:`Darknet` in eval mode, its batch norms folded (:func:`fuse_batchnorm`)
    :param images: ``[N, channels, height, width]``, the size inference will use
    :returns: the number of layers packed
    """
    if not can_pack(images.device, images.dtype):
        return 0
    shapes = {}
    hooks = [layer.register_forward_pre_hook(
        lambda layer, inputs: shapes.__setitem__(layer, tuple(inputs[0].shape)))
        for layer in net.layers if isinstance(layer, ConvLayer)]
    try:
        with torch.no_grad():
            net(images)
    finally:
        for hook in hooks:
            hook.remove()
    packed = 0
    for index, layer in enumerate(net.layers):
        # the images ran through the network, so its weights are of their dtype, on the CPU
        if isinstance(layer, ConvLayer) and layer.bn is None and type(layer.act) in _POST_OPS:
            net.layers[index] = PackedConvLayer(layer, shapes[layer])
            packed += 1
    return packed


class MaxPoolLayer(nn.Module):
    """``[maxpool]`` with Darknet's padding: ``padding // 2`` before, the rest after."""

    def __init__(self, size, stride, padding):
        """
        Create the layer.

        :param size: window size
        :param stride: stride
        :param padding: Darknet's total padding (default ``size - 1``)
        """
        super().__init__()
        self.size, self.stride, self.padding = size, stride, padding

    def out_size(self, n):
        """
        Compute one output dimension.

        :param n: the input dimension
        :returns: ``(n + padding - size) // stride + 1``
        """
        return (n + self.padding - self.size) // self.stride + 1

    def forward(self, x):
        """
        Pool, ignoring padded positions.

        :param x: ``[N, C, H, W]``
        :returns: ``[N, C, H', W']``
        """
        h, w = x.shape[-2:]
        oh, ow = self.out_size(h), self.out_size(w)
        s = self.stride
        inside = self.size == s and oh * s <= h and ow * s <= w
        if inside and torch.is_grad_enabled() and x.requires_grad:
            # in training, max_pool2d: its backward scatters through the saved indices, where
            # that of the strided views below compares and masks the whole input s * s times
            return F.max_pool2d(x, s, s)
        if inside:
            # non-overlapping windows inside the image: the elementwise max of the s * s
            # strided views, about 8x faster on the CPU than max_pool2d or amax over a
            # reshape (measured at 8x360x640, one thread: 1.3 ms against 10.9 and 15.3)
            out = x[..., 0:oh * s:s, 0:ow * s:s]
            for dy in range(s):
                for dx in range(s):
                    if dy or dx:
                        out = torch.maximum(out, x[..., dy:oh * s:s, dx:ow * s:s])
            return out
        before = self.padding // 2
        pads = []
        for n in (w, h):
            after = (self.out_size(n) - 1) * self.stride + self.size - n - before
            pads += [before, max(after, 0)]
        if any(pads):
            x = F.pad(x, pads, value=float('-inf'))
        return F.max_pool2d(x, self.size, self.stride)


def darknet_reorg(x, stride):
    """
    Reorganise space to depth exactly as Darknet's ``reorg_cpu(..., forward=0)`` does.

    Darknet's YOLOv2 passthrough does not compute the textbook space-to-depth: it reads the
    input buffer as if it were ``[C / s^2, H * s, W * s]`` and writes it as ``[C, H, W]``,
    which is then read as ``[C * s^2, H / s, W / s]``. Weights trained in Darknet depend on it.

    :param x: ``[N, C, H, W]`` with ``C`` divisible by ``s^2`` and ``H, W`` by ``s``
    :param stride: ``s``
    :returns: ``[N, C * s^2, H / s, W / s]``
    :raises ValueError: when the shape does not divide by the stride
    """
    n, c, h, w = x.shape
    s = stride
    if c % (s * s) or h % s or w % s:
        raise ValueError(f'reorg stride {s} does not divide input [C={c}, H={h}, W={w}]')
    # buffer read as [N, C/s^2, H, s, W, s]: (c2, j, dy, i, dx)
    view = x.reshape(n, c // (s * s), h, s, w, s)
    # [N, c2, j, dy, i, dx] -> [N, dy, dx, c2, j, i]: out channel k = (dy*s + dx)*C/s^2 + c2
    out = view.permute(0, 3, 5, 1, 2, 4)
    return out.reshape(n, c * s * s, h // s, w // s)


class ReorgLayer(nn.Module):
    """``[reorg]``: see :func:`darknet_reorg`."""

    def __init__(self, stride):
        """
        Create the layer.

        :param stride: the reorg stride
        """
        super().__init__()
        self.stride = stride

    def forward(self, x):
        """
        Reorganise.

        :param x: ``[N, C, H, W]``
        :returns: ``[N, C * s^2, H / s, W / s]``
        """
        return darknet_reorg(x, self.stride)


class RouteLayer(nn.Module):
    """``[route]``: concatenate earlier outputs along channels."""

    def __init__(self, sources):
        """
        Create the layer.

        :param sources: absolute indices of the layers to concatenate
        """
        super().__init__()
        self.sources = tuple(sources)


class GlobalAvgPool(nn.Module):
    """``[avgpool]``: mean over the spatial grid."""

    def forward(self, x):
        """
        Average.

        :param x: ``[N, C, H, W]``
        :returns: ``[N, C, 1, 1]``
        """
        return x.mean(dim=(2, 3), keepdim=True)


class ChannelSoftmax(nn.Module):
    """``[softmax]``: softmax over channels."""

    def forward(self, x):
        """
        Apply the softmax.

        :param x: ``[N, C, H, W]``
        :returns: ``[N, C, H, W]``
        """
        return torch.softmax(x, dim=1)


class RegionLayer(nn.Module):
    """``[region]``: an identity in the graph; decoding lives in :mod:`box_coding`."""

    def __init__(self, anchors, num_classes, coords):
        """
        Keep the region parameters.

        :param anchors: ``(w, h)`` pairs in grid cells
        :param num_classes: the class count
        :param coords: the box coordinate count (4)
        """
        super().__init__()
        self.anchors = tuple(anchors)
        self.num_classes = num_classes
        self.coords = coords

    def forward(self, x):
        """
        Return the raw head output unchanged.

        :param x: ``[N, A * (5 + C), H, W]``
        :returns: the same tensor
        """
        return x


def _build_layer(section, index, shapes):
    """
    Build one layer and compute its output shape.

    :param section: the cfg section
    :param index: the layer's index (0 is the first layer after ``[net]``)
    :param shapes: the ``(C, H, W)`` outputs of the earlier layers, ``[-1]`` the input
    :returns: ``(module, (C, H, W))``
    :raises ConfigError: for inconsistent options
    """
    c, h, w = shapes[-1]
    kind = section.kind
    if kind == 'convolutional':
        filters = section.get_int('filters')
        size = section.get_int('size', 1)
        stride = section.get_int('stride', 1)
        padding = size // 2 if section.get_int('pad', 0) else section.get_int('padding', 0)
        groups = section.get_int('groups', 1)
        if min(filters, size, stride, groups) < 1 or c % groups or filters % groups:
            raise ConfigError(section.where(), 'filters, size, stride and groups must be '
                                               'positive and divide the channels')
        layer = ConvLayer(c, filters, size, stride, padding, groups,
                          bool(section.get_int('batch_normalize', 0)),
                          activation(section.get_str('activation', 'logistic'),
                                     section.where()))
        oh = (h + 2 * padding - size) // stride + 1
        ow = (w + 2 * padding - size) // stride + 1
        return layer, (filters, oh, ow)
    if kind == 'maxpool':
        stride = section.get_int('stride', 1)
        size = section.get_int('size', stride)
        layer = MaxPoolLayer(size, stride, section.get_int('padding', size - 1))
        return layer, (c, layer.out_size(h), layer.out_size(w))
    if kind == 'route':
        sources = [i if i >= 0 else index + i for i in section.get_ints('layers')]
        if not sources or any(not 0 <= i < index for i in sources):
            raise ConfigError(section.where(), f'route layers {sources} must name earlier '
                                               'layers')
        src_shapes = [shapes[i + 1] for i in sources]
        if len({s[1:] for s in src_shapes}) != 1:
            raise ConfigError(section.where(), f'route inputs differ in size: {src_shapes}')
        return RouteLayer(sources), (sum(s[0] for s in src_shapes),) + src_shapes[0][1:]
    if kind == 'reorg':
        stride = section.get_int('stride', 2)
        for flag in ('reverse', 'flatten', 'extra'):
            if section.get_int(flag, 0):
                raise ConfigError(section.where(), f'reorg option {flag} is not supported')
        if c % (stride * stride) or h % stride or w % stride:
            raise ConfigError(section.where(), f'reorg stride {stride} does not divide its '
                                               f'input [C={c}, H={h}, W={w}]')
        return ReorgLayer(stride), (c * stride * stride, h // stride, w // stride)
    if kind == 'region':
        num = section.get_int('num', 1)
        classes = section.get_int('classes')
        coords = section.get_int('coords', 4)
        anchors = section.get_floats('anchors')
        if len(anchors) != 2 * num:
            raise ConfigError(section.where(), f'{len(anchors)} anchor values for num={num} '
                                               f'(need {2 * num})')
        if coords != 4 or c != num * (coords + 1 + classes):
            raise ConfigError(section.where(), f'input has {c} channels, region needs '
                                               f'num*(coords+1+classes) = '
                                               f'{num * (coords + 1 + classes)} with coords=4')
        pairs = [(anchors[2 * i], anchors[2 * i + 1]) for i in range(num)]
        return RegionLayer(pairs, classes, coords), (c, h, w)
    if kind == 'avgpool':
        return GlobalAvgPool(), (c, 1, 1)
    if kind == 'softmax':
        return ChannelSoftmax(), (c, h, w)
    return nn.Identity(), (c, h, w)  # cost, dropout: identities at inference


class Darknet(nn.Module):
    """A network built from cfg sections, runnable in slices for the trunk/head split."""

    def __init__(self, sections):
        """
        Build every layer.

        :param sections: parsed cfg sections, ``[net]`` first
        :raises ConfigError: when a layer is inconsistent with its inputs
        """
        super().__init__()
        net = sections[0]
        self.width = net.get_int('width')
        self.height = net.get_int('height')
        self.channels = net.get_int('channels', 3)
        if min(self.width, self.height, self.channels) < 1:
            raise ConfigError(net.where(), 'width, height and channels must be positive')
        self.kinds = []
        shapes = [(self.channels, self.height, self.width)]
        layers = []
        for index, section in enumerate(sections[1:]):
            layer, shape = _build_layer(section, index, shapes)
            if min(shape) < 1:
                raise ConfigError(section.where(), f'output shape {shape} is empty')
            layers.append(layer)
            self.kinds.append(section.kind)
            shapes.append(shape)
        self.layers = nn.ModuleList(layers)
        self.shapes = shapes[1:]
        self.conv_layers = [i for i, k in enumerate(self.kinds) if k == 'convolutional']

    def conv_index(self, number):
        """
        Find the layer index of the ``number``-th convolutional layer.

        :param number: 1-based convolution count
        :returns: the 0-based layer index
        :raises ValueError: when the network has fewer convolutions
        """
        if not 1 <= number <= len(self.conv_layers):
            raise ValueError(f'conv layer {number} out of range 1..{len(self.conv_layers)}')
        return self.conv_layers[number - 1]

    def kept_outputs(self, split):
        """
        List the outputs of layers ``< split`` that layers ``>= split`` read.

        :param split: the index of the first layer of the second slice
        :returns: a sorted tuple of layer indices (always including ``split - 1``)
        """
        keep = {split - 1}
        for layer in list(self.layers)[split:]:
            if isinstance(layer, RouteLayer):
                keep.update(i for i in layer.sources if i < split)
        return tuple(sorted(i for i in keep if i >= 0))

    def run(self, x, start, stop, cache, keep):
        """
        Run layers ``start .. stop - 1``.

        :param x: the input of layer ``start``, ``[N, C, H, W]``
        :param start: the first layer index
        :param stop: one past the last layer index
        :param cache: outputs of earlier layers that routes read, ``{index: tensor}``
        :param keep: indices whose outputs to add to ``cache``
        :returns: the output of layer ``stop - 1``
        """
        for index in range(start, stop):
            layer = self.layers[index]
            if isinstance(layer, RouteLayer):
                parts = [cache[i] for i in layer.sources]
                x = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
            else:
                x = layer(x)
            if index in keep:
                cache[index] = x
        return x

    def routed(self):
        """
        List every layer index that a route reads.

        :returns: a set of indices
        """
        out = set()
        for layer in self.layers:
            if isinstance(layer, RouteLayer):
                out.update(layer.sources)
        return out

    def forward(self, x):
        """
        Run the whole network.

        :param x: ``[N, channels, height, width]``
        :returns: the last layer's output
        """
        return self.run(x, 0, len(self.layers), {}, self.routed())
