"""Atomic file writes shared by the results store and the saved value functions; strict JSON."""

from __future__ import annotations

import json
import math
import os
import tempfile

__all__ = ["atomic_write", "strict_json", "dumps_strict"]


def strict_json(value):
    """A copy of a JSON-able value with every NaN or infinity replaced by None (JSON's null):
    JSON has no NaN, and Python's ``NaN`` token breaks strict readers (jq, JavaScript, serde)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    return value


def dumps_strict(value, **kwargs) -> str:
    """``json.dumps`` of ``strict_json(value)``, refusing anything non-finite that is left."""
    return json.dumps(strict_json(value), allow_nan=False, **kwargs)


def _plain_mode() -> int:
    mask = os.umask(0)          # read the umask (once, at import)
    os.umask(mask)
    return 0o666 & ~mask


#: The mode a plain ``open(path, "w")`` would give (mkstemp's own is 0600: private files).
_MODE = _plain_mode()


def atomic_write(path: str, data: bytes | str, *, suffix: str = ".part") -> None:
    """Write ``data`` to ``path`` so that ``path`` is either absent/old or complete, with the
    permissions a plain write would give. The temporary file (``.tmp-*``) is removed on error."""
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=directory)
    try:
        os.fchmod(fd, _MODE)
        with os.fdopen(fd, "wb" if isinstance(data, bytes) else "w") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_directory(directory)      # the rename itself on disk: a power loss keeps the file
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _fsync_directory(directory: str) -> None:
    """Flush a directory's entries to disk (after a rename into it); best effort: some file
    systems and platforms cannot open or fsync a directory, and a kill loses nothing there."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
