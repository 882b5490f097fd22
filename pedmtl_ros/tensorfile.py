"""
Read and write the safetensors format without the ``safetensors`` package.

The format (https://huggingface.co/docs/safetensors) is an 8-byte little-endian header length,
a JSON header naming each tensor's dtype, shape and byte range, and the tensors' bytes. It
reads without unpickling anything. Having the few lines here instead of the package leaves
the runtime with dependencies rosdep can install (the package has no rosdep key); the test
suite checks both ways against the package itself.
"""

import json

import torch

DTYPES = {'F64': torch.float64, 'F32': torch.float32, 'F16': torch.float16,
          'BF16': torch.bfloat16, 'I64': torch.int64, 'I32': torch.int32, 'I16': torch.int16,
          'I8': torch.int8, 'U8': torch.uint8, 'BOOL': torch.bool}
NAMES = {dtype: name for name, dtype in DTYPES.items()}
# the most header bytes read: the package's own limit
MAX_HEADER = 100_000_000


def dumps(tensors, metadata=None):
    """
    Serialise tensors, safetensors-style.

    :param tensors: ``{name: tensor}`` of the dtypes in :data:`DTYPES`, any device
    :param metadata: ``{str: str}`` for the header's ``__metadata__``
    :returns: the file's bytes
    :raises ValueError: for a dtype the format has no name for, or metadata that are not
        strings
    """
    header, chunks, offset = {}, [], 0
    if metadata:
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
            raise ValueError('safetensors metadata must map strings to strings')
        header['__metadata__'] = dict(metadata)
    for name in sorted(tensors):
        tensor = tensors[name].detach().to('cpu').contiguous()
        if tensor.dtype not in NAMES:
            raise ValueError(f'tensor {name!r}: safetensors has no dtype {tensor.dtype}')
        raw = tensor.reshape(-1).view(torch.uint8).numpy().tobytes()
        header[name] = {'dtype': NAMES[tensor.dtype], 'shape': list(tensor.shape),
                        'data_offsets': [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    text = json.dumps(header, separators=(',', ':')).encode()
    text += b' ' * (-len(text) % 8)  # the tensors' bytes start 8-byte aligned
    return len(text).to_bytes(8, 'little') + text + b''.join(chunks)


def header(data):
    """
    Read a safetensors header.

    :param data: the file's bytes
    :returns: the parsed JSON header (``__metadata__`` included, where present)
    :raises ValueError: when the data are too short, the header runs past the end or is not a
        JSON object
    """
    if len(data) < 8:
        raise ValueError(f'{len(data)} bytes, fewer than the 8 of a header length')
    size = int.from_bytes(data[:8], 'little')
    if size > min(len(data) - 8, MAX_HEADER):
        raise ValueError(f'the header length {size} runs past the end ({len(data)} bytes)')
    try:
        parsed = json.loads(bytes(data[8:8 + size]))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f'the header is not JSON ({exc})') from None
    if not isinstance(parsed, dict):
        raise ValueError('the header is not a JSON object')
    return parsed


def loads(data):
    """
    Read every tensor of safetensors bytes.

    :param data: the file's bytes
    :returns: ``{name: tensor}`` on the CPU, sharing one writable copy of the data
    :raises ValueError: for a malformed header, an unknown dtype, or byte ranges that do not
        match the shapes or leave gaps or overlaps
    """
    entries = header(data)
    start = 8 + int.from_bytes(data[:8], 'little')
    buffer = bytearray(data[start:])
    tensors, spans = {}, []
    for name, entry in entries.items():
        if name == '__metadata__':
            continue
        try:
            dtype, shape = DTYPES[entry['dtype']], [int(n) for n in entry['shape']]
            begin, end = (int(n) for n in entry['data_offsets'])
        except (KeyError, TypeError, ValueError):
            raise ValueError(f'tensor {name!r}: a bad header entry {entry!r}') from None
        count = 1
        for n in shape:
            count *= n
        itemsize = torch.empty((), dtype=dtype).element_size()
        if min(shape, default=0) < 0 or not 0 <= begin <= end <= len(buffer) or \
                end - begin != count * itemsize:
            raise ValueError(f'tensor {name!r}: bytes {begin}..{end} do not hold {dtype} of '
                             f'shape {shape} in {len(buffer)} bytes of data')
        spans.append((begin, end))
        if count == 0:
            tensors[name] = torch.empty(shape, dtype=dtype)
            continue
        flat = torch.frombuffer(buffer, dtype=torch.uint8, count=end - begin, offset=begin)
        tensors[name] = flat.view(dtype).reshape(shape)
    spans.sort()
    covered = 0
    for begin, end in spans:
        if begin != covered:
            raise ValueError(f'the tensors leave a gap or overlap at byte {covered}')
        covered = end
    if covered != len(buffer):
        raise ValueError(f'{len(buffer) - covered} bytes after the last tensor')
    return tensors


def save_file(tensors, path, metadata=None):
    """
    Write tensors to a safetensors file.

    :param tensors: ``{name: tensor}``
    :param path: the file
    :param metadata: ``{str: str}``
    """
    with open(path, 'wb') as handle:
        handle.write(dumps(tensors, metadata))


def load_file(path):
    """
    Read a safetensors file.

    :param path: the file
    :returns: ``{name: tensor}``
    :raises ValueError: for a malformed file
    """
    with open(path, 'rb') as handle:
        return loads(handle.read())
