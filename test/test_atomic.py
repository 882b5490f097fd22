"""Atomic file writes."""

from pedmtl_ros.atomic import atomic_open, atomic_write_bytes
import pytest


def test_atomic_write_bytes_replaces_whole_file(tmp_path):
    path = tmp_path / 'f.bin'
    atomic_write_bytes(path, b'old')
    atomic_write_bytes(path, b'new contents')
    assert path.read_bytes() == b'new contents'
    assert [p.name for p in tmp_path.iterdir()] == ['f.bin']


def _write_text_as_bytes(path):
    atomic_write_bytes(path, 'not bytes')


def _interrupt_a_stream(path):
    with atomic_open(path) as handle:
        handle.write(b'partial')
        raise KeyboardInterrupt


@pytest.mark.parametrize('write, error', [(_write_text_as_bytes, TypeError),
                                          (_interrupt_a_stream, KeyboardInterrupt)])
def test_atomic_write_failure_keeps_old_file_and_no_temp(tmp_path, write, error):
    path = tmp_path / 'f.bin'
    path.write_bytes(b'old')
    with pytest.raises(error):
        write(path)
    assert path.read_bytes() == b'old'
    assert [p.name for p in tmp_path.iterdir()] == ['f.bin']


def test_atomic_write_bytes_honours_umask(tmp_path):
    import os
    path = atomic_write_bytes(tmp_path / 'f.bin', b'x')
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_atomic_open_streams_then_replaces(tmp_path):
    path = tmp_path / 'f.bin'
    path.write_bytes(b'old')
    with atomic_open(path) as handle:
        handle.write(b'head body')
        handle.seek(0)
        handle.write(b'HEAD')
        assert path.read_bytes() == b'old'
    assert path.read_bytes() == b'HEAD body'
    assert [p.name for p in tmp_path.iterdir()] == ['f.bin']
