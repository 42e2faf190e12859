"""Writing a file so that no reader, and no crash, ever sees half of it: `atomic_write`."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path as FsPath

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write(fn: str | FsPath, data: bytes | str) -> FsPath:
    """Write `data` (text as UTF-8) to `fn` through a temporary file in the same folder, flushed to disk,
    and a rename: a reader sees the old file or the new one. The folder is created. The file gets the mode
    a plain open() would give it (0666 less the umask; the temporary file's own is 0600)."""
    fn = FsPath(fn)
    if fn.is_dir():  # os.replace would fail only after the work, with the temporary file's name
        raise IsADirectoryError(f"{fn} is a folder, not a file: nothing was written")
    fn.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=fn.parent, prefix=f".{fn.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, fn)
    except BaseException:
        FsPath(tmp).unlink(missing_ok=True)
        raise
    return fn
