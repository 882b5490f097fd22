"""File-backed tensors for features computed once."""

import errno
import os

from pedmtl_ros.data.store import disk_tensor
from pedmtl_ros.errors import InputError
import pytest
import torch


def test_disk_tensor_is_zeroed_float16_in_a_file_with_no_name(tmp_path):
    store = disk_tensor(tmp_path / 'cache', (3, 2, 4, 5), 'tapped features')
    assert store.shape == (3, 2, 4, 5) and store.dtype == torch.float16
    assert not store.any()
    store[1].copy_(torch.full((2, 4, 5), 1.5))
    assert store.sum().item() == 1.5 * 40 and store[2].sum().item() == 0
    assert list((tmp_path / 'cache').iterdir()) == []


def test_disk_tensor_without_space_names_the_directory_and_contents(tmp_path, monkeypatch):
    def full(fd, offset, size):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, 'posix_fallocate', full)
    with pytest.raises(InputError, match=r'cache: cannot hold the 0\.50 GB of crop features '
                                         r'\(No space left on device\); free space there'):
        disk_tensor(tmp_path / 'cache', (10 ** 6, 1, 1, 250), 'crop features')
    assert list((tmp_path / 'cache').iterdir()) == []


def test_disk_tensor_refuses_an_empty_shape(tmp_path):
    with pytest.raises(ValueError, match=r'needs elements, got shape \(0, 4\)'):
        disk_tensor(tmp_path, (0, 4), 'tapped features')


def test_disk_tensor_channels_last_keeps_that_layout_through_copies_and_stacks(tmp_path):
    source = torch.arange(2 * 3 * 4 * 5, dtype=torch.float16).view(2, 3, 4, 5)
    source = source.contiguous(memory_format=torch.channels_last)
    store = disk_tensor(tmp_path, (2, 3, 4, 5), 'crop features', channels_last=True)
    assert store.shape == (2, 3, 4, 5)
    assert store.is_contiguous(memory_format=torch.channels_last) and not store.is_contiguous()
    store.copy_(source)
    assert torch.equal(store, source)
    # windows of rows, as the baseline's batches take them: [N, T, C, H, W], C innermost
    assert torch.stack([store[0:2], store[0:2]]).stride() == (120, 60, 1, 15, 3)
    with pytest.raises(ValueError, match='channels_last needs a 4-d shape'):
        disk_tensor(tmp_path, (2, 3, 4), 'crop features', channels_last=True)
