"""Atomic file writes: a reader sees the old file or the complete new one, never a part.

Every writer encodes in memory, writes a temporary file in the destination's folder
(same file system, so the rename is atomic), flushes it to disk and renames it over
the destination with :func:`os.replace`. A crash leaves at most a stray
``.<name>.<random>.tmp`` file, which no reader opens; the destination is untouched.

Standard library only, so that writing a JSON file (truth.json, calib.json) loads
neither OpenCV, Mitsuba nor numpy; images are written by :mod:`spherecat.io.images`.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

# mkstemp creates files 0600; finished files get the usual permissions of new files.
_UMASK = os.umask(0)
os.umask(_UMASK)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def _json_safe(value: Any) -> Any:
    """Turn numpy values into JSON ones; non-finite floats become null.

    numpy arrays and scalars are recognised by their ``tolist`` method (it gives plain
    Python lists and numbers), so this module never imports numpy.
    """
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: str | Path, obj: Any, *, indent: int | None = 1) -> Path:
    """Write ``obj`` as JSON (UTF-8, trailing newline) atomically.

    numpy arrays and scalars are converted; NaN and infinities become ``null``, so the
    file is strict JSON.
    """
    text = json.dumps(_json_safe(obj), indent=indent, allow_nan=False)
    return write_bytes(path, (text + "\n").encode("utf-8"))
