"""Write files so that a reader never sees a half-written one."""

import os
from pathlib import Path
import tempfile


def atomic_write_bytes(path, data):
    """
    Write ``data`` to a temporary file beside ``path``, then rename it into place.

    :param path: the destination file
    :param data: the bytes to write
    :returns: the destination as a :class:`~pathlib.Path`
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would hide the file from other users
        with os.fdopen(fd, 'wb') as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
