"""Write files so that a reader never sees a half-written one."""

import contextlib
import os
from pathlib import Path
import tempfile


@contextlib.contextmanager
def atomic_open(path):
    """
    Open a temporary file beside ``path``; rename it into place when the block succeeds.

    The file is flushed to disk before the rename, so a crash leaves the old file or the new
    one, never a torn one. When the block raises, the temporary file is removed and ``path``
    is untouched.

    :param path: the destination file
    :returns: a context manager giving the temporary file's binary handle
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would hide the file from other users
        with os.fdopen(fd, 'wb') as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path, data):
    """
    Write ``data`` to a temporary file beside ``path``, then rename it into place.

    :param path: the destination file
    :param data: the bytes to write
    :returns: the destination as a :class:`~pathlib.Path`
    """
    with atomic_open(path) as handle:
        handle.write(data)
    return Path(path)
