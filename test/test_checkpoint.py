"""Checkpoints: identical reload, and one-line errors for bad files."""

import pickle

from conftest import tiny_config
from pedmtl_ros.checkpoint import load_checkpoint, save_checkpoint
from pedmtl_ros.errors import CheckpointError
from pedmtl_ros.model.multitask import MultitaskNet
import pytest
import torch


def _saved(tmp_path, tiny_model, name='ck.safetensors'):
    path = tmp_path / name
    save_checkpoint(path, tiny_model, fps=10.0, extra={'epoch': 3},
                    tensors={'step': torch.tensor([7])})
    return path


def test_checkpoint_reloads_identically(tmp_path, tiny_model):
    loaded = load_checkpoint(_saved(tmp_path, tiny_model))
    assert loaded['config'] == tiny_model.config
    assert loaded['fps'] == 10.0
    assert loaded['extra'] == {'epoch': 3}
    assert loaded['tensors']['step'].tolist() == [7]
    clips = torch.rand(1, 4, 3, 64, 96)
    with torch.no_grad():
        for a, b in zip(tiny_model(clips), loaded['model'](clips)):
            torch.testing.assert_close(a, b, rtol=0, atol=0)


def _error(path):
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    message = str(info.value)
    assert '\n' not in message and str(path) in message
    return message


def test_checkpoint_missing_file(tmp_path):
    assert 'cannot read checkpoint' in _error(tmp_path / 'absent.safetensors')


def test_checkpoint_truncated_file(tmp_path, tiny_model):
    path = _saved(tmp_path, tiny_model)
    path.write_bytes(path.read_bytes()[:-100])
    assert 'not a valid safetensors file' in _error(path)
    path.write_bytes(b'\x01\x02')
    assert 'truncated' in _error(path)


def test_checkpoint_refuses_pickle(tmp_path):
    class Boom:
        def __reduce__(self):
            return (exec, ('import pathlib; pathlib.Path("pwned").touch()',))

    path = tmp_path / 'evil.pt'
    path.write_bytes(pickle.dumps({'state': Boom()}))
    message = _error(path)
    assert 'safetensors' in message
    assert not (tmp_path / 'pwned').exists() and not (tmp_path.cwd() / 'pwned').exists()


def test_checkpoint_mismatched_tensors(tmp_path, tiny_model):
    path = _saved(tmp_path, tiny_model)
    wider = MultitaskNet(tiny_config(lstm_hidden=(8, 8, 16)))
    # a checkpoint whose config says one thing and whose tensors say another
    pytest.importorskip('safetensors')  # an independent writer (no rosdep key: pip only)
    from safetensors.torch import load_file, save_file
    from safetensors import safe_open
    with safe_open(str(path), 'pt') as handle:
        metadata = handle.metadata()
    tensors = load_file(str(path))
    tensors.update({f'model.{k}': v for k, v in wider.state_dict().items()
                    if k.startswith('intent.cells.2')})
    save_file(tensors, str(path), metadata=metadata)
    assert 'tensors do not match the model config' in _error(path)


def test_checkpoint_foreign_safetensors(tmp_path):
    pytest.importorskip('safetensors')
    from safetensors.torch import save_file
    path = tmp_path / 'other.safetensors'
    save_file({'w': torch.zeros(2)}, str(path))
    assert 'not a pedmtl_ros-checkpoint file' in _error(path)


def test_checkpoint_save_rejects_bad_fps(tmp_path, tiny_model):
    with pytest.raises(ValueError, match='fps'):
        save_checkpoint(tmp_path / 'x.safetensors', tiny_model, fps=0)
    assert list(tmp_path.iterdir()) == []


def test_checkpoint_save_refuses_a_model_prepared_for_inference(tmp_path, tiny_model):
    from pedmtl_ros.engine import StreamingEngine
    with StreamingEngine(tiny_model, optimize=True) as engine:
        prepared = engine.model
    with pytest.raises(ValueError, match='prepared for inference'):
        save_checkpoint(tmp_path / 'prepared.safetensors', prepared, fps=10.0)
    assert not (tmp_path / 'prepared.safetensors').exists()
    tiny_model.intent.fold_tanh()  # folded alone, its doubled weights would load as trained
    with pytest.raises(ValueError, match='prepared for inference'):
        save_checkpoint(tmp_path / 'folded.safetensors', tiny_model, fps=10.0)
