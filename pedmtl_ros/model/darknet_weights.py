"""
Read and write Darknet ``.weights`` files.

Layout: a header of ``major, minor, revision`` (int32) and ``seen`` (uint64 when
``major * 10 + minor >= 2``, else int32), then for every convolutional layer in order: biases,
then (with batch norm) scales, rolling mean and rolling variance, then the weights, all
little-endian float32. A file may hold fewer layers than the network (``darknet partial``
writes such files, e.g. ``darknet19_448.conv.23``); it must then end at a layer boundary.
"""

from pathlib import Path

import numpy as np
from pedmtl_ros.atomic import atomic_write_bytes
from pedmtl_ros.errors import WeightsError
from pedmtl_ros.model.darknet import ConvLayer
import torch


def _conv_tensors(layer):
    """
    List a conv layer's tensors in Darknet's file order.

    :param layer: a :class:`ConvLayer`
    :returns: a list of tensors: biases, [scales, mean, variance], weights
    """
    if layer.bn is None:
        return [layer.conv.bias, layer.conv.weight]
    bn = layer.bn
    return [bn.bias, bn.weight, bn.running_mean, bn.running_var, layer.conv.weight]


def _convs(net):
    return [layer for layer in net.layers if isinstance(layer, ConvLayer)]


def count_floats(net):
    """
    Count the floats a full weights file for ``net`` holds (what Darknet reports).

    :param net: a :class:`~pedmtl_ros.model.darknet.Darknet`
    :returns: biases, batch-norm scales and rolling statistics, and weights of every conv
    """
    return sum(t.numel() for layer in _convs(net) for t in _conv_tensors(layer))


def read_header(data, path):
    """
    Parse the header of a weights file.

    :param data: the file's bytes
    :param path: the file, for messages
    :returns: ``(major, minor, revision, seen, header_bytes)``
    :raises WeightsError: when the file is too short for its header
    """
    if len(data) < 12:
        raise WeightsError(path, f'truncated header ({len(data)} bytes)')
    major, minor, revision = (int(v) for v in np.frombuffer(data[:12], '<i4'))
    wide = major * 10 + minor >= 2 and major < 1000 and minor < 1000
    size = 20 if wide else 16
    if len(data) < size:
        raise WeightsError(path, f'truncated header ({len(data)} bytes)')
    seen = int(np.frombuffer(data[12:size], '<u8' if wide else '<i4')[0])
    return major, minor, revision, seen, size


def load_darknet_weights(net, path):
    """
    Load a weights file into a network built from the matching cfg.

    :param net: a :class:`~pedmtl_ros.model.darknet.Darknet`
    :param path: the ``.weights`` file
    :returns: ``(loaded_convs, seen)``, the number of conv layers filled and the header's count
        of images seen in training
    :raises WeightsError: when the file is missing, ends inside a layer, or has bytes left over
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise WeightsError(str(path), f'cannot read weights ({exc.strerror})') from None
    _, _, _, seen, offset = read_header(data, str(path))
    body = len(data) - offset
    if body % 4:
        raise WeightsError(str(path), f'body of {body} bytes is not a whole number of floats')
    floats = np.frombuffer(data, '<f4', offset=offset)
    position = 0
    loaded = 0
    convs = _convs(net)
    for number, layer in enumerate(convs, start=1):
        if position == floats.size:
            break
        tensors = _conv_tensors(layer)
        need = sum(t.numel() for t in tensors)
        if position + need > floats.size:
            raise WeightsError(str(path), f'file ends inside conv layer {number} (needs {need} '
                                          f'floats, {floats.size - position} left)')
        with torch.no_grad():
            for tensor in tensors:
                chunk = floats[position:position + tensor.numel()]
                tensor.copy_(torch.from_numpy(chunk.copy()).view_as(tensor))
                position += tensor.numel()
        loaded += 1
    if position != floats.size:
        raise WeightsError(str(path), f'{floats.size - position} floats left over after all '
                                      f'{len(convs)} conv layers: the cfg does not match')
    return loaded, seen


def save_darknet_weights(net, path, seen=0, major=0, minor=2, revision=0):
    """
    Write a network's conv layers as a Darknet weights file, atomically.

    :param net: a :class:`~pedmtl_ros.model.darknet.Darknet`
    :param path: the output file
    :param seen: images seen in training, for the header
    :param major: header version major
    :param minor: header version minor (``major * 10 + minor >= 2`` writes ``seen`` as uint64)
    :param revision: header revision
    :returns: the number of floats written
    """
    wide = major * 10 + minor >= 2 and major < 1000 and minor < 1000
    parts = [np.array([major, minor, revision], '<i4').tobytes(),
             np.array([seen], '<u8' if wide else '<i4').tobytes()]
    count = 0
    for layer in _convs(net):
        for tensor in _conv_tensors(layer):
            values = tensor.detach().cpu().float().numpy().astype('<f4').ravel()
            parts.append(values.tobytes())
            count += values.size
    atomic_write_bytes(path, b''.join(parts))
    return count
