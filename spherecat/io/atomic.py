"""Atomic file writes: a reader sees the old file or the complete new one, never a part.

Every writer encodes in memory, writes a temporary file in the destination's folder
(same file system, so the rename is atomic), flushes it to disk and renames it over
the destination with :func:`os.replace`. A crash leaves at most a stray
``.<name>.<random>.tmp`` file, which no reader opens; the destination is untouched.

PNG goes through OpenCV's encoder (``cv2.imencode``), 8- or 16-bit grey or colour.
OpenEXR (float32, linear) goes through Mitsuba's Bitmap, imported only when an EXR is
written or read: the opencv wheel is built without OpenEXR. Arrays are (H, W) or
(H, W, C) with row 0 at the top; colour channels are RGB here (OpenCV's BGR order is
handled inside).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

import cv2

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
    """Turn numpy values into JSON ones; non-finite floats become null."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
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


def _encode_png(image: np.ndarray) -> bytes:
    if image.ndim == 3 and image.shape[2] == 3:
        image = image[:, :, ::-1]
    elif image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, [2, 1, 0, 3]]
    elif image.ndim != 2 and not (image.ndim == 3 and image.shape[2] == 1):
        raise ValueError(f"image: expected (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got shape {image.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise ValueError(f"image: OpenCV could not encode a {image.dtype} array of shape {image.shape} as PNG")
    return buf.tobytes()


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write a uint8 or uint16 image (grey, RGB or RGBA) as PNG atomically."""
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"image: PNG needs uint8 or uint16 pixels, got {image.dtype}")
    return write_bytes(path, _encode_png(image))


def write_exr(path: str | Path, image: np.ndarray) -> Path:
    """Write a linear float image, (H, W) grey or (H, W, 3) RGB, as float32 OpenEXR atomically."""
    import mitsuba as mi

    image = np.asarray(image, dtype=np.float32)
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3))):
        raise ValueError(f"image: expected (H, W), (H, W, 1) or (H, W, 3), got shape {image.shape}")
    stream = mi.MemoryStream()
    mi.Bitmap(np.ascontiguousarray(image)).write(stream, mi.Bitmap.FileFormat.OpenEXR)
    return write_bytes(path, bytes(stream.raw_buffer()))


def read_exr(path: str | Path) -> np.ndarray:
    """Read an OpenEXR file as float32: (H, W) for grey, (H, W, 3) RGB for colour."""
    import mitsuba as mi

    try:
        bitmap = mi.Bitmap(str(path))
    except RuntimeError as exc:
        raise ValueError(f"{path}: not a readable EXR file ({exc})") from None
    image = np.array(bitmap, dtype=np.float32)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    return image
