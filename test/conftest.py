"""Shared fixtures: a tiny cfg with the paper's topology, and the ../shared reference data."""

from pathlib import Path

from pedmtl_ros.config import ModelConfig
from pedmtl_ros.model.onednn import bf16_supported
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
# the detector in bfloat16 (precision bf16) needs oneDNN's bfloat16 path: AVX-512 or AMX, not
# AVX2 alone; where it is missing, the tests of the refusal run instead
needs_bf16 = pytest.mark.skipif(not bf16_supported(),
                                reason='no oneDNN bfloat16 on this CPU (AVX-512 or AMX)')
SHARED = REPO.parent / 'shared'
DARKNET_CFGS = SHARED / 'data' / 'darknet'

# The paper topology in miniature: conv/maxpool trunk, a passthrough conv + reorg from the
# 16x24 level, a route joining it to the head, 5 anchors and 4 classes on an 8x12 grid.
# Conv layer 4 (32x8x12) is the tap.
TINY_CFG = """
[net]
width=96
height=64
channels=3

[convolutional]
batch_normalize=1
filters=8
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=2
padding=0

[convolutional]
batch_normalize=1
filters=16
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=2
padding=0

[convolutional]
batch_normalize=1
filters=16
size=3
stride=1
pad=1
activation=leaky

[maxpool]
size=2
stride=2
padding=0

[convolutional]
batch_normalize=1
filters=32
size=3
stride=1
pad=1
activation=leaky

[convolutional]
batch_normalize=1
filters=32
size=3
stride=1
pad=1
activation=leaky

[route]
layers=-4

[convolutional]
batch_normalize=1
filters=8
size=1
stride=1
pad=1
activation=leaky

[reorg]
stride=2

[route]
layers=-1,-4

[convolutional]
batch_normalize=1
filters=32
size=3
stride=1
pad=1
activation=leaky

[convolutional]
size=1
stride=1
pad=1
filters=45
activation=linear

[region]
anchors=1.0,1.5, 2.0,3.0, 3.0,2.0, 0.5,1.0, 4.0,4.0
classes=4
coords=4
num=5
"""
TINY_TAP = 4


def tiny_config(**overrides):
    """
    Build a small :class:`ModelConfig` on :data:`TINY_CFG`.

    :param overrides: fields to change
    :returns: the config
    """
    values = {'cfg_text': TINY_CFG, 'tap_layer': TINY_TAP, 'seq_len': 4,
              'lstm_hidden': (8, 8, 8), 'name': 'tiny'}
    values.update(overrides)
    return ModelConfig(**values)


def randomize_bn(module, seed=0):
    """
    Give every Darknet batch norm non-trivial statistics so tests see them.

    :param module: any module
    :param seed: the generator seed
    """
    from pedmtl_ros.model.darknet import DarknetBatchNorm
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for bn in module.modules():
            if isinstance(bn, DarknetBatchNorm):
                n = bn.weight.numel()
                bn.weight.copy_(0.5 + torch.rand(n, generator=generator))
                bn.bias.copy_(torch.randn(n, generator=generator) * 0.1)
                bn.running_mean.copy_(torch.randn(n, generator=generator) * 0.1)
                bn.running_var.copy_(0.5 + torch.rand(n, generator=generator))


@pytest.fixture
def tiny_model():
    """
    Give a seeded tiny multitask model in eval mode.

    :returns: a :class:`~pedmtl_ros.model.multitask.MultitaskNet`
    """
    from pedmtl_ros.model.multitask import MultitaskNet
    torch.manual_seed(0)
    model = MultitaskNet(tiny_config())
    randomize_bn(model)
    return model.eval()


def shared_file(*parts):
    """
    Return a file under ../shared, or skip the test when it is absent.

    :param parts: path components below ``shared/``
    :returns: the path
    """
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f'{path} is absent (reference data lives in ../shared)')
    return path
