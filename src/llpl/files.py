"""Writing a file so that no reader, and no crash, ever sees half of it (`atomic_write`), and results as
JSON through it (`to_jsonable`, `save_json`, `load_json`)."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import fields, is_dataclass
from pathlib import Path as FsPath

import numpy as np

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


def to_jsonable(obj, max_array: int | None = None):
    """Dataclasses, numpy scalars/arrays, tuples and paths as JSON types; non-finite floats stay floats
    (json writes NaN, which Python reads back; strict parsers do not). `max_array`: a longer array is
    written as its shape only ("array(n,)"), for records that should stay small."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name), max_array) for f in fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v, max_array) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v, max_array) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist() if max_array is None or obj.size <= max_array else f"array{obj.shape}"
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, FsPath):
        return str(obj)
    return obj


def save_json(obj, filename: str | FsPath) -> FsPath:
    """Write JSON atomically (a temp file in the same folder, then rename): never half a file."""
    return atomic_write(filename, json.dumps(to_jsonable(obj), indent=1))


def load_json(filename: str | FsPath):
    fn = FsPath(filename)
    try:
        return json.loads(fn.read_text())
    except FileNotFoundError:
        raise
    except ValueError as exc:
        raise ValueError(f"{fn}: not valid JSON: {exc}") from exc
