"""
Tensors backed by a file on disk, for features a run computes once and reads many times.

An ``auxiliary`` run's taps and the sequential baseline's crop features can outgrow the RAM
on real PIE. Kept in such a tensor, they are read at memory speed while the RAM holds them,
and paged from the file past that, where anonymous memory would end the run.
"""

import math
import os
from pathlib import Path
import tempfile

import numpy as np
from pedmtl_ros.errors import InputError
import torch


def disk_tensor(directory, shape, what, channels_last=False):
    """
    Make a float16 tensor of zeros backed by an unnamed, preallocated file in ``directory``.

    The file is unlinked as it is made, so nothing is left in ``directory`` however the
    process ends, and its blocks are reserved up front (``posix_fallocate``), so a disk too
    small stops here with one line rather than killing the process (``SIGBUS``) when a page
    is first written.

    :param directory: the directory the file goes in (a frame cache's)
    :param shape: the tensor's shape
    :param what: what it will hold, for the error (``tapped features``)
    :param channels_last: lay a 4-d ``[N, C, H, W]`` out as ``[N, H, W, C]`` in the file, the
        layout of a channels-last tensor copied in, which slices and stacks then keep
    :returns: a ``shape`` float16 tensor of zeros, memory-mapped
    :raises ValueError: for a shape with no elements, or ``channels_last`` that is not 4-d
    :raises InputError: when the file cannot be made there (no space, say)
    """
    shape = tuple(int(n) for n in shape)
    size = math.prod(shape) * np.dtype(np.float16).itemsize
    if size <= 0:
        raise ValueError(f'a disk tensor needs elements, got shape {shape}')
    if channels_last and len(shape) != 4:
        raise ValueError(f'channels_last needs a 4-d shape, got {shape}')
    stored = (shape[0], shape[2], shape[3], shape[1]) if channels_last else shape
    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory) as handle:
            os.posix_fallocate(handle.fileno(), 0, size)
            array = np.memmap(handle, dtype=np.float16, mode='r+', shape=stored)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise InputError(str(directory), f'cannot hold the {size / 1e9:.2f} GB of {what} '
                                         f'({reason}); free space there or pass --cache DIR'
                         ) from exc
    tensor = torch.from_numpy(array)
    # [N, H, W, C] -> [N, C, H, W], channels-last strides
    return tensor.permute(0, 3, 1, 2) if channels_last else tensor
