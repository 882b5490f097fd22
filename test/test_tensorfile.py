"""The safetensors reader and writer, against the safetensors package itself."""

from hypothesis import given, settings, strategies as st
from pedmtl_ros.tensorfile import DTYPES, dumps, header, load_file, loads, save_file
import pytest
import torch

# the reference: the safetensors package (pip only, as it has no rosdep key)
reference = pytest.importorskip('safetensors.torch')
reference_load, reference_save = reference.load, reference.save


def _tensors():
    generator = torch.Generator().manual_seed(0)
    out = {}
    for name, dtype in DTYPES.items():
        values = torch.randn((2, 3), generator=generator) * 50
        out[f'{name.lower()}.matrix'] = values.to(dtype)
    out['scalar'] = torch.tensor(3.5)
    out['empty'] = torch.zeros((0, 4))
    out['strided'] = torch.arange(12.0).reshape(3, 4).t()  # not contiguous
    return out


def _assert_same(got, want):
    assert sorted(got) == sorted(want)
    for name in want:
        assert got[name].dtype == want[name].dtype and got[name].shape == want[name].shape
        assert torch.equal(got[name], want[name]), name


def test_tensorfile_writes_what_the_safetensors_package_reads():
    tensors = _tensors()
    data = dumps(tensors, {'format': 'x', 'fps': '10.0'})
    _assert_same(reference_load(data), tensors)
    assert header(data)['__metadata__'] == {'format': 'x', 'fps': '10.0'}
    assert (8 + int.from_bytes(data[:8], 'little')) % 8 == 0  # the data start aligned


def test_tensorfile_reads_what_the_safetensors_package_writes():
    tensors = {k: v.contiguous() for k, v in _tensors().items()}  # the package wants them so
    _assert_same(loads(reference_save(tensors, metadata={'a': 'b'})), tensors)
    assert header(reference_save(tensors, metadata={'a': 'b'}))['__metadata__'] == {'a': 'b'}


def test_tensorfile_files_round_trip(tmp_path):
    tensors = _tensors()
    save_file(tensors, tmp_path / 'x.safetensors', {'k': 'v'})
    _assert_same(load_file(tmp_path / 'x.safetensors'), tensors)


@settings(max_examples=40, deadline=None)
@given(shapes=st.dictionaries(st.text('abc.', min_size=1, max_size=6),
                              st.lists(st.integers(0, 4), max_size=3), max_size=4),
       dtype=st.sampled_from(sorted(DTYPES)))
def test_tensorfile_round_trips_any_shapes_through_the_package(shapes, dtype):
    tensors = {name: torch.arange(float(torch.Size(shape).numel())).reshape(shape).to(
        DTYPES[dtype]) for name, shape in shapes.items()}
    _assert_same(loads(dumps(tensors)), tensors)
    _assert_same(reference_load(dumps(tensors)), tensors)


def _bytes(entries, data=b''):
    import json
    text = json.dumps(entries).encode()
    return len(text).to_bytes(8, 'little') + text + data


@pytest.mark.parametrize('data,problem', [
    (b'1234', 'fewer than the 8 of a header length'),
    ((1000).to_bytes(8, 'little') + b'{}', 'runs past the end'),
    ((2).to_bytes(8, 'little') + b'\xff\xfe', 'not JSON'),
    (_bytes([1, 2]), 'not a JSON object'),
    (_bytes({'w': {'dtype': 'F32', 'shape': [2], 'data_offsets': [0, 4]}}, bytes(4)),
     'do not hold'),
    (_bytes({'w': {'dtype': 'Q8', 'shape': [1], 'data_offsets': [0, 1]}}, bytes(1)),
     'a bad header entry'),
    (_bytes({'w': {'dtype': 'U8', 'shape': [2], 'data_offsets': [1, 3]}}, bytes(3)),
     'gap or overlap at byte 0'),
    (_bytes({'w': {'dtype': 'U8', 'shape': [2], 'data_offsets': [0, 2]}}, bytes(3)),
     '1 bytes after the last tensor')])
def test_tensorfile_refuses_malformed_data_in_one_line(data, problem):
    with pytest.raises(ValueError, match=problem) as caught:
        loads(data)
    assert '\n' not in str(caught.value)


def test_tensorfile_refuses_what_the_format_cannot_hold():
    with pytest.raises(ValueError, match='no dtype torch.complex64'):
        dumps({'z': torch.zeros(2, dtype=torch.complex64)})
    with pytest.raises(ValueError, match='strings to strings'):
        dumps({}, {'fps': 10.0})
