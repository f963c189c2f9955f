"""Plug-ins: run the validation suite on your own projection or calibration function.

Two kinds of hook, each found by name:

- a **projector** replaces the forward projection (3D point -> pixel) that the suite
  checks and re-projects with::

      def project(rig: spherecat.Rig, points) -> result
      # points: (..., 3) mm, camera frame. result: an object with ``pixels`` (..., 2)
      # and ``valid`` (...) bool, or a tuple (pixels, valid). Pixels follow OpenCV
      # (centres at integers); NaN or valid=False where the point has no visible image.

- a **calibrator** replaces the mirror calibration::

      def calibrate(dataset_dir, init_center=None, init_radius=None, seed=0) -> result
      # result: like spherecat.calib.calibrate.CalibrationResult: at least ``mirror``
      # (SphericalMirror), ``poses`` (one Pose or None per view, in truth.json order),
      # ``std`` ({"center": (3,), "radius": float}), ``residuals_px`` (M, 2),
      # ``rms_px``, ``mean_px``, ``max_px``, ``success``, ``status``, ``message``.

A name is resolved, in this order, as:

1. ``"default"``: spherecat's own function;
2. an entry point of the group ``spherecat.projectors`` / ``spherecat.calibrators``
   (``importlib.metadata``), which an installed package declares in its
   ``pyproject.toml``::

       [project.entry-points."spherecat.projectors"]
       my-fp = "mypackage.fp:project"

3. ``"module:function"`` (an importable module), or ``"path/to/file.py:function"``.

Names that match nothing raise ValueError listing what is available.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

PROJECTORS = "spherecat.projectors"
CALIBRATORS = "spherecat.calibrators"


@dataclass(frozen=True)
class Projector:
    """A named forward projection. Calling it returns ``(pixels (..., 2), valid (...))``,
    with pixels NaN wherever ``valid`` is False."""

    name: str
    function: Callable

    def __call__(self, rig, points):
        points = np.asarray(points, dtype=float)
        result = self.function(rig, points)
        if isinstance(result, tuple):
            pixels, valid = result[0], result[1]
        else:
            pixels, valid = result.pixels, result.valid
        pixels = np.array(pixels, dtype=float)
        valid = np.asarray(valid, dtype=bool) & np.all(np.isfinite(pixels), axis=-1)
        if pixels.shape != points.shape[:-1] + (2,) or valid.shape != points.shape[:-1]:
            raise ValueError(
                f"projector {self.name!r}: returned pixels {pixels.shape} and valid {valid.shape} "
                f"for points {points.shape}; expected {points.shape[:-1] + (2,)} and {points.shape[:-1]}"
            )
        pixels[~valid] = np.nan
        return pixels, valid


@dataclass(frozen=True)
class Calibrator:
    """A named calibration function with the signature of
    :func:`spherecat.calib.calibrate.calibrate_dataset`."""

    name: str
    function: Callable

    def __call__(self, dataset_dir, init_center=None, init_radius=None, seed=0):
        return self.function(dataset_dir, init_center=init_center, init_radius=init_radius, seed=seed)


def _default_projector(rig, points):
    return rig.project(points)


def _default_calibrator(dataset_dir, init_center=None, init_radius=None, seed=0):
    from spherecat.calib.calibrate import calibrate_dataset

    return calibrate_dataset(dataset_dir, init_center=init_center, init_radius=init_radius, seed=seed)


def projector(name: str | None = None) -> Projector:
    """Resolve a projector by name (see the module docstring); None means "default"."""
    name = name or "default"
    if name == "default":
        return Projector("default", _default_projector)
    return Projector(name, _resolve(name, PROJECTORS, "projector"))


def calibrator(name: str | None = None) -> Calibrator:
    """Resolve a calibrator by name (see the module docstring); None means "default"."""
    name = name or "default"
    if name == "default":
        return Calibrator("default", _default_calibrator)
    return Calibrator(name, _resolve(name, CALIBRATORS, "calibrator"))


def available(group: str) -> list[str]:
    """Names registered under an entry-point group, plus "default"."""
    return ["default"] + sorted(ep.name for ep in importlib.metadata.entry_points(group=group))


def _resolve(name: str, group: str, what: str) -> Callable:
    for ep in importlib.metadata.entry_points(group=group):
        if ep.name == name:
            return _check_callable(ep.load(), name, what)
    module_name, sep, attr = name.rpartition(":")
    if not sep or not module_name or not attr:
        raise ValueError(
            f"{what} {name!r}: not a registered {what} (available: {', '.join(available(group))}) "
            "and not of the form module:function or path/to/file.py:function"
        )
    if module_name.endswith(".py"):
        module = _load_file(Path(module_name), name, what)
    else:
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            raise ValueError(f"{what} {name!r}: cannot import module {module_name!r} ({exc})") from None
    try:
        function = getattr(module, attr)
    except AttributeError:
        raise ValueError(f"{what} {name!r}: module {module_name!r} has no attribute {attr!r}") from None
    return _check_callable(function, name, what)


def _load_file(path: Path, name: str, what: str):
    if not path.is_file():
        raise ValueError(f"{what} {name!r}: no such file {str(path)!r}")
    module_name = f"spherecat_hook_{path.stem}_{abs(hash(str(path.resolve())))}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    try:
        spec.loader.exec_module(module)
    except Exception:
        del sys.modules[module_name]
        raise
    return module


def _check_callable(obj, name: str, what: str) -> Callable:
    if not callable(obj):
        raise ValueError(f"{what} {name!r}: resolves to {type(obj).__name__}, which is not callable")
    return obj
