"""
Checkpoints: safetensors tensors plus the model config and training frame rate as metadata.

Loading never unpickles: a file that is not safetensors (a pickled ``.pt`` included) is
refused with a one-line :class:`~pedmtl_ros.errors.CheckpointError`.
"""

import json
from pathlib import Path

from pedmtl_ros.atomic import atomic_write_bytes
from pedmtl_ros.config import ModelConfig
from pedmtl_ros.errors import CheckpointError, ConfigError
from pedmtl_ros.model.multitask import MultitaskNet
from pedmtl_ros.tensorfile import dumps, header, loads
import torch

FORMAT = 'pedmtl_ros-checkpoint'
VERSION = '1'
DEMO_WEIGHTS = Path(__file__).resolve().parent / 'weights' / 'pedmtl-edge16-demo.safetensors'


def default_checkpoint():
    """
    Locate the shipped demo weights.

    :returns: the path of the demo checkpoint inside the package
    :raises CheckpointError: when the package ships none
    """
    if not DEMO_WEIGHTS.is_file():
        raise CheckpointError(str(DEMO_WEIGHTS), 'no checkpoint given and no demo weights are '
                                                 'shipped in this build; pass one '
                                                 '(-p checkpoint:=FILE or --checkpoint FILE)')
    return DEMO_WEIGHTS


def save_checkpoint(path, model, fps, extra=None, tensors=None):
    """
    Write a checkpoint atomically.

    :param path: the ``.safetensors`` file
    :param model: a :class:`~pedmtl_ros.model.multitask.MultitaskNet`
    :param fps: the frame rate the intention window was trained at
    :param extra: JSON-serialisable training facts (epoch, metrics...) for the metadata
    :param tensors: further named tensors to store (optimiser state...), prefixed ``extra.``
    :returns: the path
    :raises ValueError: for a non-positive ``fps``, or a model prepared for inference (the
        optimized engine's copy: a ConvLSTM with its tanh folded into doubled weights, or
        packed convolutions, whose weights are not in its state)
    """
    if not fps > 0:
        raise ValueError(f'fps must be positive, got {fps}')
    from pedmtl_ros.model.onednn import PackedConv2d
    if any(getattr(m, 'tanh_folded', False) or isinstance(m, PackedConv2d)
           for m in model.modules()):
        raise ValueError('this model was prepared for inference (its ConvLSTM tanh folded or '
                         'its convolutions packed), so its state is not its weights: save '
                         'the model it was copied from')
    state = {f'model.{k}': v.detach().cpu().contiguous() for k, v in
             model.state_dict().items()}
    for key, value in (tensors or {}).items():
        state[f'extra.{key}'] = value.detach().cpu().contiguous()
    metadata = {'format': FORMAT, 'version': VERSION, 'model_config': model.config.to_json(),
                'fps': repr(float(fps)), 'extra': json.dumps(extra or {}, sort_keys=True)}
    return atomic_write_bytes(path, dumps(state, metadata))


def _parse(path):
    """
    Read and validate a checkpoint file.

    :param path: the file
    :returns: ``(tensors, metadata)``
    :raises CheckpointError: when it is missing, truncated, not safetensors or not ours
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(str(path), f'cannot read checkpoint ({exc.strerror})') from None
    if len(data) < 8:
        raise CheckpointError(str(path), f'truncated: {len(data)} bytes')
    try:
        header_len = int.from_bytes(data[:8], 'little')
        if header_len > len(data) - 8:
            raise CheckpointError(str(path), 'truncated or not a safetensors file (header '
                                             'runs past the end; pickled checkpoints are '
                                             'refused)')
        metadata = header(data).get('__metadata__') or {}
        tensors = loads(data)
    except CheckpointError:
        raise
    except (ValueError, AttributeError) as exc:
        raise CheckpointError(str(path), f'not a valid safetensors file '
                                         f'({str(exc).splitlines()[0][:120]})') from None
    if metadata.get('format') != FORMAT:
        raise CheckpointError(str(path), f'not a {FORMAT} file (metadata format='
                                         f'{metadata.get("format")!r})')
    if metadata.get('version') != VERSION:
        raise CheckpointError(str(path), f'checkpoint version {metadata.get("version")!r}, '
                                         f'this build reads {VERSION!r}')
    return tensors, metadata


def load_checkpoint(path, device='cpu'):
    """
    Rebuild a model from a checkpoint.

    :param path: the ``.safetensors`` file
    :param device: where to put the model
    :returns: a dict with ``model`` (in eval mode), ``config``, ``fps``, ``extra`` and
        ``tensors`` (the ``extra.`` tensors, prefix removed)
    :raises CheckpointError: when the file is missing, truncated, unsafe, or its tensors do
        not match the model its config describes
    """
    tensors, metadata = _parse(path)
    try:
        config = ModelConfig.from_json(metadata['model_config'])
        model = MultitaskNet(config)
        fps = float(metadata['fps'])
        extra = json.loads(metadata.get('extra', '{}'))
    except (KeyError, ValueError, TypeError, ConfigError) as exc:
        raise CheckpointError(str(path), f'bad model config in metadata ({exc})') from None
    state = {k[len('model.'):]: v for k, v in tensors.items() if k.startswith('model.')}
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
    if missing or unexpected or shapes:
        details = [f'{len(missing)} missing (e.g. {missing[0]})' if missing else '',
                   f'{len(unexpected)} unexpected (e.g. {unexpected[0]})' if unexpected else '',
                   f'{len(shapes)} of another shape (e.g. {shapes[0]}: '
                   f'{tuple(state[shapes[0]].shape)} vs {tuple(expected[shapes[0]].shape)})'
                   if shapes else '']
        raise CheckpointError(str(path), 'tensors do not match the model config: '
                                         + ', '.join(d for d in details if d))
    model.load_state_dict(state)
    model.to(torch.device(device)).eval()
    extras = {k[len('extra.'):]: v for k, v in tensors.items() if k.startswith('extra.')}
    return {'model': model, 'config': config, 'fps': fps, 'extra': extra, 'tensors': extras}
