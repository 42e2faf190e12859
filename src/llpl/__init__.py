"""llpl: life-long policy learning for path-tracking control (Gong et al.)."""

import os as _os

__version__ = "0.1.0"


def _numba_cache_dir() -> str:
    """A numba cache folder keyed by the source of every module that compiles with numba.

    numba's on-disk cache is keyed by each function's own file only: when a compiled callee in another file
    changes (say `models.outputs`, called from `integrate.advance`), the caller's cached machine code still
    holds the old callee. Keying the folder by a hash of all compiling modules (and the CommonRoad package
    they compile) makes any such change a clean recompile instead of silently stale code.
    """
    import hashlib
    from importlib import metadata
    from pathlib import Path

    h = hashlib.sha256()
    for fn in sorted(Path(__file__).parent.rglob("*.py")):
        text = fn.read_bytes()
        if b"numba" in text:
            h.update(fn.relative_to(Path(__file__).parent).as_posix().encode() + b"\0" + text)
    try:
        h.update(metadata.version("commonroad-vehicle-models").encode())
    except metadata.PackageNotFoundError:
        pass
    base = _os.environ.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
    return _os.path.join(base, "llpl", "numba", h.hexdigest()[:16])


if "NUMBA_CACHE_DIR" not in _os.environ:  # a user's own choice wins
    _os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()
    import sys as _sys

    if "numba" in _sys.modules:  # imported before us: its config has already read the environment
        _sys.modules["numba"].config.CACHE_DIR = _os.environ["NUMBA_CACHE_DIR"]
