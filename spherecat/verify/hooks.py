"""Plug-ins: run the validation suite on your own projection or calibration function.

Two kinds of hook, each found by name and checked where it meets spherecat:

- a **projector** replaces the forward projection (3D point -> pixel) that the suite
  checks and re-projects with::

      def project(rig: spherecat.Rig, points) -> result
      # points: (..., 3) mm, camera frame. result: an object with ``pixels`` (..., 2)
      # and ``valid`` (...) bool, or a tuple (pixels, valid). Pixels follow OpenCV
      # (centres at integers); NaN or valid=False where the point has no visible image.

- a **calibrator** replaces the mirror calibration::

      def calibrate(dataset_dir, init_center=None, init_radius=None, seed=0) -> result
      # result: anything with the fields of CalibratorResult (attributes or mapping
      # keys); spherecat.calib.calibrate.CalibrationResult is one.

A hook whose signature cannot take these arguments, or whose file or module cannot be
loaded (a syntax error), is refused when it is resolved; a result of the wrong shape,
type or range is refused where it comes back; an exception raised inside a plug-in is
reported as ``projector 'pj.py:boom' raised RuntimeError: boom``. Each is a
:class:`HookError`, a ValueError: ``spherecat validate`` exits 2 with its one line.

A name is resolved, in this order, as:

1. ``"default"``: spherecat's own function;
2. an entry point of the group ``spherecat.projectors`` / ``spherecat.calibrators``
   (``importlib.metadata``), which an installed package declares in its
   ``pyproject.toml``::

       [project.entry-points."spherecat.projectors"]
       my-fp = "mypackage.fp:project"

3. ``"module:function"`` (an importable module), or ``"path/to/file.py:function"``.

Names that match nothing raise HookError listing what is available.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import inspect
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np

import spherecat
from spherecat.model.mirror import SphericalMirror

PROJECTORS = "spherecat.projectors"
CALIBRATORS = "spherecat.calibrators"
PROJECTOR_CALL = "project(rig, points)"
CALIBRATOR_CALL = "calibrate(dataset_dir, init_center=None, init_radius=None, seed=0)"


class HookError(ValueError):
    """A hook that cannot be used: unknown, not callable, the wrong signature, or a
    result that is not what the contract says. The message names the hook."""


class CalibratorResult(Protocol):
    """What a calibrator hook returns: the fields the comparison with the truth reads.

    Required:

    - ``mirror``: :class:`spherecat.SphericalMirror`, or None when the fit failed;
    - ``poses``: ``[(view id, pose)]`` of the views calibrated, where a pose has (or
      maps) ``rvec`` (3,) Rodrigues, rad, and ``tvec`` (3,) mm, board -> camera;
    - ``std``: the mirror's standard deviations, ``center`` (3,) mm and ``radius`` mm
      (attributes or a mapping);
    - ``covariance``: (n, n), n >= 4, the mirror parameters (cx, cy, cz, r) first;
    - ``success`` (bool), ``status`` (str), ``message`` (str).

    Optional (NaN, 0 or empty when absent): ``rms_px``, ``sigma_px``, ``time_s``,
    ``nfev``, ``n_points``, ``n_views``, ``correlation_radius_center_distance``,
    ``pose_std`` ``[(view id, (6,) std of rvec and tvec)]``, ``skipped``
    ``[(view id, reason)]``, ``rig`` (the calibrated :class:`spherecat.Rig`, when the
    calibrator refined intrinsics too).
    """

    mirror: SphericalMirror | None
    poses: Sequence
    std: Any
    covariance: Any
    success: bool
    status: str
    message: str


@dataclass(frozen=True)
class CalibrationOutput:
    """A calibrator's result after the contract check: what validate compares with
    the truth. ``poses``: ``{view id: spherecat.Pose}``; ``std_center`` (3,) and
    ``std_radius``, mm; ``covariance`` (4, 4) of (cx, cy, cz, r); ``pose_std``:
    ``{view id: (6,)}``; ``result``: the object the calibrator returned."""

    mirror: SphericalMirror | None
    poses: dict
    std_center: np.ndarray
    std_radius: float
    covariance: np.ndarray
    success: bool
    status: str
    message: str
    rms_px: float = math.nan
    sigma_px: float = math.nan
    time_s: float = math.nan
    nfev: int = 0
    n_points: int = 0
    n_views: int = 0
    correlation_radius_center_distance: float = math.nan
    pose_std: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)
    rig: Any = None
    result: Any = None


@dataclass(frozen=True)
class Projector:
    """A named forward projection. Calling it returns ``(pixels (..., 2), valid (...))``,
    with pixels NaN wherever ``valid`` is False; HookError when the result is not that."""

    name: str
    function: Callable

    def __call__(self, rig, points):
        points = np.asarray(points, dtype=float)
        result = _call(self, "projector", rig, points)
        pixels, valid = _projector_arrays(result, self.name)
        if pixels.shape != points.shape[:-1] + (2,) or valid.shape != points.shape[:-1]:
            raise HookError(
                f"projector {self.name!r}: returned pixels {pixels.shape} and valid {valid.shape} "
                f"for points {points.shape}; expected {points.shape[:-1] + (2,)} and {points.shape[:-1]}"
            )
        valid = valid & np.all(np.isfinite(pixels), axis=-1)
        pixels[~valid] = np.nan
        return pixels, valid


def _projector_arrays(result, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(pixels float, valid bool) of a projector's result; HookError naming ``name``."""
    if isinstance(result, tuple) and len(result) == 2:
        pixels, valid = result
    elif hasattr(result, "pixels") and hasattr(result, "valid"):
        pixels, valid = result.pixels, result.valid
    else:
        raise HookError(f"projector {name!r}: returned {type(result).__name__}; expected a tuple "
                        "(pixels, valid) or an object with .pixels and .valid")
    try:
        return np.array(pixels, dtype=float), np.asarray(valid, dtype=bool)
    except (TypeError, ValueError) as exc:
        raise HookError(f"projector {name!r}: pixels and valid must be numeric arrays ({exc})") from None


@dataclass(frozen=True)
class Calibrator:
    """A named calibration function with the signature of
    :func:`spherecat.calib.calibrate.calibrate_dataset`; calling it returns the checked
    :class:`CalibrationOutput`."""

    name: str
    function: Callable

    def __call__(self, dataset_dir, init_center=None, init_radius=None, seed=0) -> CalibrationOutput:
        result = _call(self, "calibrator", dataset_dir, init_center=init_center, init_radius=init_radius, seed=seed)
        return check_calibration(result, self.name, view_ids=_truth_view_ids(dataset_dir))


def _call(hook, what: str, *args, **kwargs):
    """``hook.function(*args, **kwargs)``; an exception raised inside a plug-in (not
    spherecat's own "default", whose errors name their files) becomes a HookError."""
    if hook.name == "default":
        return hook.function(*args, **kwargs)
    try:
        return hook.function(*args, **kwargs)
    except Exception as exc:
        raise HookError(f"{what} {hook.name!r} raised {type(exc).__name__}: {exc}") from exc


def _truth_view_ids(dataset_dir) -> set | None:
    """The view ids of ``dataset_dir``/truth.json, or None when the folder has no truth."""
    from spherecat.render.truth import TRUTH_FILE, load_truth

    path = Path(dataset_dir) / TRUTH_FILE
    return {v.id for v in load_truth(path).views} if path.is_file() else None


def check_calibration(result, name: str, view_ids=None) -> CalibrationOutput:
    """``result`` checked against :class:`CalibratorResult`; HookError naming the
    calibrator ``name`` and the field that is missing or malformed. ``view_ids``: the
    views of the data set (its truth), when known; a pose of any other view is refused.

    Ranges: standard deviations, ``rms_px``, ``sigma_px`` and ``time_s`` are >= 0 (or
    NaN where optional); counts are integers >= 0. A fit reported successful with a
    mirror has a standard deviation (not NaN; inf marks an undetermined unknown) and a
    covariance that is not all NaN: spherecat's own calibrator gives NaN only when it
    has fewer residuals than unknowns, which it never reports as converged."""
    where = f"calibrator {name!r}: result"
    missing = [k for k in ("mirror", "poses", "std", "covariance", "success", "status", "message")
               if _field(result, k, _MISSING) is _MISSING]
    if missing:
        raise HookError(f"{where}: {type(result).__name__} has no {', '.join(missing)} (see CalibratorResult in "
                        "spherecat/verify/hooks.py)")
    mirror = _field(result, "mirror")
    if mirror is not None and not isinstance(mirror, SphericalMirror):
        raise HookError(f"{where}.mirror: expected a spherecat.SphericalMirror or None, got {type(mirror).__name__}")
    std = _field(result, "std")
    cov = _array(_field(result, "covariance"), f"{where}.covariance", ndim=2)
    if mirror is not None and (cov.shape[0] < 4 or cov.shape[0] != cov.shape[1]):
        raise HookError(f"{where}.covariance: expected a square (n, n) matrix with n >= 4, got {cov.shape}")
    poses = _poses(_field(result, "poses"), f"{where}.poses", view_ids)
    success = _typed(_field(result, "success"), (bool, np.bool_), f"{where}.success", bool)
    std_center = _spread(_array(_field(std, "center", None), f"{where}.std.center", shape=(3,)),
                         f"{where}.std.center", success and mirror is not None)
    std_radius = float(_spread(_number(_field(std, "radius", None), f"{where}.std.radius"),
                               f"{where}.std.radius", success and mirror is not None))
    if success and mirror is not None and cov.size and np.isnan(cov).all():
        raise HookError(f"{where}.covariance: all NaN for a successful fit with a mirror")
    rig = _field(result, "rig", None)
    if rig is not None and not isinstance(rig, spherecat.Rig):
        raise HookError(f"{where}.rig: expected a spherecat.Rig or None, got {type(rig).__name__}")
    return CalibrationOutput(
        mirror=mirror, poses=poses, std_center=std_center, std_radius=std_radius,
        covariance=cov[:4, :4] if cov.shape[0] >= 4 else np.full((4, 4), np.nan),
        success=success,
        status=_typed(_field(result, "status"), str, f"{where}.status", str),
        message=_typed(_field(result, "message"), str, f"{where}.message", str),
        rms_px=_spread(_number(_field(result, "rms_px", math.nan), f"{where}.rms_px"), f"{where}.rms_px"),
        sigma_px=_spread(_number(_field(result, "sigma_px", math.nan), f"{where}.sigma_px"), f"{where}.sigma_px"),
        time_s=_spread(_number(_field(result, "time_s", math.nan), f"{where}.time_s"), f"{where}.time_s"),
        nfev=_count(_field(result, "nfev", 0), f"{where}.nfev"),
        n_points=_count(_field(result, "n_points", 0), f"{where}.n_points"),
        n_views=_count(_field(result, "n_views", len(poses)), f"{where}.n_views"),
        correlation_radius_center_distance=_number(
            _field(result, "correlation_radius_center_distance", math.nan), f"{where}.correlation_radius_center_distance"),
        pose_std={i: _array(s, f"{where}.pose_std[{i!r}]", shape=(6,)) for i, s in _pairs(
            _field(result, "pose_std", ()), f"{where}.pose_std")},
        skipped=[list(s) for s in _pairs(_field(result, "skipped", ()), f"{where}.skipped")],
        rig=rig, result=result,
    )


_MISSING = object()


def _field(obj, name: str, default=None):
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _pairs(items, where: str) -> list[tuple]:
    if isinstance(items, (str, bytes)) or not isinstance(items, Sequence):
        raise HookError(f"{where}: expected a list of (view id, value) pairs, got {type(items).__name__}")
    for k, item in enumerate(items):
        if not (isinstance(item, Sequence) and len(item) == 2 and isinstance(item[0], str)):
            raise HookError(f"{where}[{k}]: expected a (view id, value) pair with a str id, got {item!r:.80}")
    return [tuple(item) for item in items]


def _poses(items, where: str, view_ids=None) -> dict:
    out = {}
    for view_id, pose in _pairs(items, where):
        if view_id in out:
            raise HookError(f"{where}: view {view_id!r} given twice")
        if view_ids is not None and view_id not in view_ids:
            raise HookError(f"{where}: {view_id!r} is not a view of the data set's truth.json "
                            f"(its views: {', '.join(sorted(view_ids))})")
        try:
            out[view_id] = spherecat.Pose(_field(pose, "rvec"), _field(pose, "tvec"))  # the stable public name
        except (TypeError, ValueError) as exc:
            raise HookError(f"{where}[{view_id!r}]: expected rvec (3,) and tvec (3,): {exc}") from None
    return out


def _array(value, where: str, shape=None, ndim=None) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise HookError(f"{where}: expected numbers, got {type(value).__name__}") from None
    if (shape is not None and a.shape != shape) or (ndim is not None and a.ndim != ndim):
        raise HookError(f"{where}: expected shape {shape or f'of {ndim} dimensions'}, got {a.shape}")
    return a


def _number(value, where: str) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise HookError(f"{where}: expected a number, got {type(value).__name__}")
    return float(value)


def _spread(value, where: str, required: bool = False):
    """``value`` (a float or an array): a standard deviation or another size, >= 0 or
    inf; NaN only where not ``required``. HookError otherwise."""
    a = np.asarray(value)
    if np.any(a < 0) or (required and np.isnan(a).any()):
        raise HookError(f"{where}: expected values >= 0{' (not NaN)' if required else ''}, got {value}")
    return value


def _count(value, where: str) -> int:
    """``value`` as an integer >= 0: an int, or a float with an integer value."""
    number = _number(value, where)
    if not (math.isfinite(number) and number >= 0 and number == int(number)):
        raise HookError(f"{where}: expected an integer >= 0, got {value!r}")
    return int(number)


def _typed(value, types, where: str, convert):
    if not isinstance(value, types):
        raise HookError(f"{where}: expected {convert.__name__}, got {type(value).__name__}")
    return convert(value)


def _default_projector(rig, points):
    return rig.project(points)


def _default_calibrator(dataset_dir, init_center=None, init_radius=None, seed=0):
    # Imported on use: the model checks resolve the default hooks and need no
    # calibration stack (scipy.optimize and the resection).
    from spherecat.calib.calibrate import calibrate_dataset

    return calibrate_dataset(dataset_dir, init_center=init_center, init_radius=init_radius, seed=seed)


def projector(name: str | None = None) -> Projector:
    """Resolve a projector by name (see the module docstring); None means "default"."""
    name = name or "default"
    if name == "default":
        return Projector("default", _default_projector)
    function = _resolve(name, PROJECTORS, "projector")
    _check_signature(function, name, "projector", PROJECTOR_CALL, (None, None), {})
    return Projector(name, function)


def calibrator(name: str | None = None) -> Calibrator:
    """Resolve a calibrator by name (see the module docstring); None means "default"."""
    name = name or "default"
    if name == "default":
        return Calibrator("default", _default_calibrator)
    function = _resolve(name, CALIBRATORS, "calibrator")
    _check_signature(function, name, "calibrator", CALIBRATOR_CALL, (None,),
                     {"init_center": None, "init_radius": None, "seed": 0})
    return Calibrator(name, function)


def _check_signature(function, name: str, what: str, call: str, args: tuple, kwargs: dict) -> None:
    """HookError when ``function`` cannot be called as ``call``. A callable whose
    signature Python cannot read (some C functions) passes; its result is checked."""
    try:
        signature = inspect.signature(function)
    except (TypeError, ValueError):
        return
    try:
        signature.bind(*args, **kwargs)
    except TypeError as exc:
        raise HookError(f"{what} {name!r}: cannot be called as {call}: {exc} "
                        f"(its signature is {name.rpartition(':')[2]}{signature})") from None


def available(group: str) -> list[str]:
    """Names registered under an entry-point group, plus "default"."""
    return ["default"] + sorted(ep.name for ep in importlib.metadata.entry_points(group=group))


def _resolve(name: str, group: str, what: str) -> Callable:
    for ep in importlib.metadata.entry_points(group=group):
        if ep.name == name:
            return _check_callable(ep.load(), name, what)
    module_name, sep, attr = name.rpartition(":")
    if not sep or not module_name or not attr:
        raise HookError(
            f"{what} {name!r}: not a registered {what} (available: {', '.join(available(group))}) "
            "and not of the form module:function or path/to/file.py:function"
        )
    if module_name.endswith(".py"):
        module = _load_file(Path(module_name), name, what)
    else:
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:  # ImportError, or SyntaxError and any error of the module's own code
            raise HookError(f"{what} {name!r}: cannot import module {module_name!r} "
                            f"({type(exc).__name__}: {exc})") from None
    try:
        function = getattr(module, attr)
    except AttributeError:
        raise HookError(f"{what} {name!r}: module {module_name!r} has no attribute {attr!r}") from None
    return _check_callable(function, name, what)


def _load_file(path: Path, name: str, what: str):
    if not path.is_file():
        raise HookError(f"{what} {name!r}: no such file {str(path)!r}")
    module_name = f"spherecat_hook_{path.stem}_{abs(hash(str(path.resolve())))}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as exc:  # SyntaxError, or any error of the file's own code
        del sys.modules[module_name]
        raise HookError(f"{what} {name!r}: cannot load {str(path)!r}: {type(exc).__name__}: {exc}") from None
    return module


def _check_callable(obj, name: str, what: str) -> Callable:
    if not callable(obj):
        raise HookError(f"{what} {name!r}: resolves to {type(obj).__name__}, which is not callable")
    return obj
