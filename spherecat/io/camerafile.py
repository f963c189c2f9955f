"""Camera files: spherecat's ``camera.json`` and OpenCV's FileStorage calibration files.

:func:`load_camera` reads either format and returns a :class:`CameraFile`: the
:class:`~spherecat.model.camera.Camera` and, when the file has one, the covariance of
its intrinsics. :func:`write_camera` writes spherecat's format.

spherecat's ``camera.json`` (``"schema": "spherecat.camera/1"``)
    ``width``, ``height`` (px), ``K`` (3x3, px), ``dist`` (OpenCV order, 4, 5 or 8
    terms), and optionally ``names`` (the estimated intrinsics, in the order of
    ``covariance``), ``covariance`` (n x n, in the units of the names: px for fx, fy,
    cx, cy, skew; none for distortion terms), ``std`` ({name: value}), ``rms_px``,
    ``n_views``, ``views`` (per-view rms) and ``source`` (where the intrinsics came
    from). ``spherecat intrinsics`` writes it.

OpenCV FileStorage (YAML ``.yml``/``.yaml``, XML ``.xml``, JSON ``.json``)
    ``camera_matrix`` (3x3), ``distortion_coefficients`` (4, 5 or 8 terms; 12 and 14
    are OpenCV's thin-prism and tilted models, which the camera does not support),
    ``image_width`` and ``image_height``: what OpenCV's calibration sample
    (samples/cpp/calibration.cpp) writes. It is read with ``cv2.FileStorage``; OpenCV is
    imported only for these files, so reading spherecat's own format loads neither
    OpenCV nor Mitsuba. Such files carry no covariance.

A ``.json`` file is spherecat's when it has the ``schema`` key, OpenCV's otherwise.
Every problem is a :class:`CameraFileError` (a ValueError) reading
``PATH: field: problem``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherecat.io.atomic import write_json
from spherecat.model.camera import Camera

SCHEMA = "spherecat.camera/1"
#: Suffixes read with cv2.FileStorage.
OPENCV_SUFFIXES = (".yml", ".yaml", ".xml", ".json")
#: Lengths of OpenCV's distortion vector that the camera model supports.
SUPPORTED_DIST = (4, 5, 8)


class CameraFileError(ValueError):
    """A camera file that cannot be used: ``PATH: field: problem``."""


@dataclass(frozen=True)
class CameraFile:
    """What a camera file holds.

    camera: the camera (intrinsics, distortion, image size).
    covariance: (n, n) covariance of the intrinsics named by ``names``, or None when
        the file gives none (OpenCV files, or intrinsics typed in by hand).
    names: the estimated intrinsics, in the order of ``covariance`` (empty without one).
    source: where the intrinsics came from (the file, or what the file says).
    """

    camera: Camera
    covariance: np.ndarray | None
    names: tuple[str, ...]
    source: str

    @property
    def std(self) -> dict[str, float]:
        """{name: standard deviation} of the estimated intrinsics ({} without a covariance)."""
        if self.covariance is None:
            return {}
        return dict(zip(self.names, np.sqrt(np.diag(self.covariance)).tolist()))


def _fail(path: Path, field: str, problem: str) -> CameraFileError:
    return CameraFileError(f"{path}: {field}: {problem}")


def _matrix(path: Path, field: str, value, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A finite float64 array from a file value, or a CameraFileError naming the field."""
    if value is None:
        raise _fail(path, field, "missing")
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(path, field, f"expected numbers, got {value!r}") from None
    if shape is not None and arr.shape != shape:
        raise _fail(path, field, f"expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise _fail(path, field, "entries must be finite")
    return arr


def _size(path: Path, field: str, value) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise _fail(path, field, f"expected a positive integer, got {value!r}")
    return value


def _camera(path: Path, fields: tuple[str, str, str, str], K, dist, width, height) -> Camera:
    """The Camera from parsed values; ``fields`` names them in the file (K, dist, w, h)."""
    K = _matrix(path, fields[0], K, (3, 3))
    dist = _matrix(path, fields[1], dist).ravel()
    if dist.size not in SUPPORTED_DIST:
        raise _fail(path, fields[1], f"{dist.size} terms; supported are {', '.join(map(str, SUPPORTED_DIST))} "
                                     "(k1, k2, p1, p2[, k3[, k4, k5, k6]])")
    size = (_size(path, fields[2], width), _size(path, fields[3], height))
    try:
        return Camera(K, dist, size)
    except ValueError as exc:  # the model names its argument: K, dist or size
        raise CameraFileError(f"{path}: {exc}") from None


def _read_spherecat(path: Path, data: dict) -> CameraFile:
    if data.get("schema") != SCHEMA:
        raise _fail(path, "schema", f"expected {SCHEMA!r}, got {data.get('schema')!r}")
    camera = _camera(path, ("K", "dist", "width", "height"),
                     data.get("K"), data.get("dist"), data.get("width"), data.get("height"))
    names = data.get("names") or []
    cov = data.get("covariance")
    if cov is None:
        return CameraFile(camera, None, (), str(data.get("source") or path))
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise _fail(path, "names", f"expected a list of intrinsic names, got {names!r}")
    cov = _matrix(path, "covariance", cov, (len(names), len(names)))
    scale = np.sqrt(np.outer(np.abs(np.diag(cov)), np.abs(np.diag(cov))))
    if np.any(np.abs(cov - cov.T) > 1e-9 * scale) or np.any(np.diag(cov) < 0):
        raise _fail(path, "covariance", "must be symmetric with a non-negative diagonal")
    return CameraFile(camera, cov, tuple(names), str(data.get("source") or path))


def _read_opencv(path: Path) -> CameraFile:
    import cv2  # only OpenCV's own formats need it

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise _fail(path, "file", "cv2.FileStorage cannot parse it")

        def node(name: str):
            n = fs.getNode(name)
            if n.empty() or n.isNone():
                raise _fail(path, name, "missing")
            return n

        K = node("camera_matrix").mat()
        dist = node("distortion_coefficients").mat()
        width = node("image_width").real()
        height = node("image_height").real()
    finally:
        fs.release()
    return CameraFile(_camera(path, ("camera_matrix", "distortion_coefficients", "image_width", "image_height"),
                              K, dist, width, height), None, (), str(path))


def load_camera(path: str | Path) -> CameraFile:
    """Read a camera file (either format, see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "file", "not found" if not path.exists() else "not a file")
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(path.read_text(encoding="utf-8-sig"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise _fail(path, "file", f"not valid JSON ({exc})") from None
        if isinstance(data, dict) and "schema" in data:
            return _read_spherecat(path, data)
    elif path.suffix.lower() not in OPENCV_SUFFIXES:
        raise _fail(path, "file", f"unknown suffix {path.suffix!r}; expected {', '.join(OPENCV_SUFFIXES)}")
    return _read_opencv(path)


def camera_dict(camera: Camera) -> dict:
    """The camera's part of a camera.json or calib.json: width, height, K, dist."""
    return {"width": camera.width, "height": camera.height, "K": camera.K.tolist(), "dist": camera.dist.tolist()}


def write_camera(path: str | Path, camera: Camera, *, covariance=None, names=(), source: str = "",
                 **extra) -> Path:
    """Write spherecat's camera.json atomically; ``extra`` adds fields (rms_px, views, ...).

    covariance: (n, n) over ``names`` (intrinsic names), or None.
    """
    out = {"schema": SCHEMA, **camera_dict(camera), "source": source}
    if covariance is not None:
        cov = np.asarray(covariance, dtype=np.float64)
        if cov.shape != (len(names), len(names)):
            raise ValueError(f"covariance: expected shape ({len(names)}, {len(names)}), got {cov.shape}")
        out.update(names=list(names), covariance=cov.tolist(),
                   std={n: math.sqrt(max(v, 0.0)) for n, v in zip(names, np.diag(cov))})
    out.update(extra)
    return write_json(path, out)
