"""Image files: PNG and OpenEXR, read and written through libraries, written atomically.

Arrays are (H, W) grey or (H, W, C) colour with row 0 at the top; colour channels are
RGB(A) here (OpenCV's BGR order is handled inside).

- PNG, 8- or 16-bit, goes through OpenCV's codec (``cv2.imencode``/``cv2.imdecode``).
- OpenEXR (float32, linear) goes through Mitsuba's ``Bitmap``: the opencv wheel
  spherecat installs (opencv-contrib-python-headless 5.1) has no EXR codec
  (``cv2.imencode(".exr", ...)`` answers "could not find encoder"). Mitsuba is imported
  only when an EXR is written or read; the renderer, which writes them, has it loaded.

Every writer encodes in memory and hands the bytes to
:func:`spherecat.io.atomic.write_bytes`.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from spherecat.io.atomic import write_bytes

#: RGB(A) <-> OpenCV's BGR(A): the same permutation both ways.
_SWAP = {3: [2, 1, 0], 4: [2, 1, 0, 3]}


def _swap_channels(image: np.ndarray) -> np.ndarray:
    return image[:, :, _SWAP[image.shape[2]]] if image.ndim == 3 and image.shape[2] in _SWAP else image


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write a uint8 or uint16 image, (H, W) grey, (H, W, 1), RGB or RGBA, as PNG atomically."""
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"image: PNG needs uint8 or uint16 pixels, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3, 4))):
        raise ValueError(f"image: expected (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got shape {image.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(_swap_channels(image)))
    if not ok:
        raise ValueError(f"image: OpenCV could not encode a {image.dtype} array of shape {image.shape} as PNG")
    return write_bytes(path, buf.tobytes())


def read_png(path: str | Path) -> np.ndarray:
    """Read a PNG as stored: uint8 or uint16, (H, W) grey or (H, W, 3|4) RGB(A).

    Raises ValueError naming the file when it is missing or not a readable image.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the image: {exc.strerror}") from None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if image is None:
        raise ValueError(f"{path}: not a readable image file ({len(data)} bytes)")
    return _swap_channels(image)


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
