"""Scene files: one TOML file describes a rig, a board, the views and how to render them.

A scene file is parsed with :mod:`tomllib` and validated completely before anything is
built; the views are then either the explicit ``[[views.pose]]`` entries or ``count``
poses generated from ``seed`` by :func:`spherecat.scene.posegen.generate_poses` (deterministic,
so they are regenerated on every load rather than cached).

Every problem raises :class:`SceneError` (a ValueError) whose message reads
``"<file>: <dotted.field>: <what is wrong>"``: TOML syntax errors (with the line),
missing required fields, wrong types (a bool is not a number, a float is not an
integer), wrong lengths, unknown keys (with a did-you-mean suggestion), out-of-range
values, a camera inside the mirror, explicit poses whose corners are not all visible
(the board standing between the camera and a corner's reflection included),
and views that cannot be generated.

Schema (units: mm, pixels; defaults in parentheses; the rest is required)::

    name = "paper"                   # str
    seed = 7                         # int >= 0; every random choice derives from it
    [camera]
    width, height                    # int >= 1, pixels
    fx, fy                           # > 0, pixels
    cx, cy                           # ((width - 1) / 2, (height - 1) / 2)
    skew                             # (0.0), K[0, 1]
    dist                             # ([0, 0, 0, 0, 0]) OpenCV k1 k2 p1 p2 k3
    [camera.sensor]                  # the camera model applied after rendering
    model                            # ("ccd") | "ideal": no noise, no blur, linear float
    bits                             # (8) | 16
    exposure                         # (0.8) > 0: signal_e = radiance * exposure * full_well
    full_well                        # (20000.0) > 0, electrons
    shot_noise                       # (true)
    read_noise                       # (12.0) >= 0, electrons (Gaussian std)
    gain                             # ((2**bits - 1) / full_well) > 0, DN per electron
    black_level                      # (0.0) >= 0, DN
    blur_sigma                       # (0.0) >= 0, px
    [mirror]
    center                           # [x, y, z], camera frame; |center| > radius, z > 0
    radius                           # > 0
    [board]
    cols, rows                       # int >= 2, inner corners along board x and y
    square                           # > 0
    border                           # (1.0) >= 1, white quiet zone in squares
    [views]
    count                            # (15) int >= 1; must match the explicit poses if both
    distance                         # ([150.0, 450.0]) board centre to its reflection point
    max_tilt_deg                     # (45.0) in [0, 80]
    [[views.pose]]                   # optional explicit poses: rvec, tvec (3 numbers each)
    [render]
    spp                              # (256) int >= 1
    margin_px                        # (16) int >= 0, crop margin around the board image
    variant                          # ("auto") or a Mitsuba variant name
    mirror                           # ("aluminium") | "ideal"
    board_emitter                    # (false)

Overrides (for sweeps and tests) are applied to the raw table before validation, by
dotted key: ``apply_overrides(data, {"camera.sensor.read_noise": 2.0})``, or
``load_scene(path, overrides={...})``.
"""

from __future__ import annotations

import copy
import difflib
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import spherecat as sc
from spherecat.scene.board import Board
from spherecat.scene.posegen import Pose, PoseGenerationError, board_blocks_reflection, generate_poses


class SceneError(ValueError):
    """A scene file is invalid. ``source``, ``field`` and ``problem`` make up the message."""

    def __init__(self, source: str, field: str, problem: str):
        self.source, self.field, self.problem = source, field, problem
        super().__init__(f"{source}: {field}: {problem}")


@dataclass(frozen=True)
class SensorSettings:
    """The ``[camera.sensor]`` table: the camera model applied to the linear render.

    Units: exposure is dimensionless (signal_e = radiance * exposure * full_well),
    full_well and read_noise are electrons, gain is DN per electron, black_level is
    DN, blur_sigma is pixels. ``gain=None`` means (2**bits - 1) / full_well.
    """

    model: str = "ccd"
    bits: int = 8
    exposure: float = 0.8
    full_well: float = 20000.0
    shot_noise: bool = True
    read_noise: float = 12.0
    gain: float | None = None
    black_level: float = 0.0
    blur_sigma: float = 0.0

    def __post_init__(self) -> None:
        if self.gain is None:
            object.__setattr__(self, "gain", (2.0**self.bits - 1.0) / self.full_well)


@dataclass(frozen=True)
class RenderSettings:
    """The ``[render]`` table."""

    spp: int = 256
    margin_px: int = 16
    variant: str = "auto"
    mirror: str = "aluminium"
    board_emitter: bool = False


@dataclass(frozen=True)
class ViewSettings:
    """The ``[views]`` table. ``explicit`` is True when the poses were listed in the file."""

    count: int = 15
    distance: tuple[float, float] = (150.0, 450.0)
    max_tilt_deg: float = 45.0
    explicit: bool = False


@dataclass(frozen=True)
class Scene:
    """A validated scene. ``path`` is None for scenes built from a dict; ``source``
    names the origin in messages (the file path, or the ``source`` given)."""

    name: str
    seed: int
    path: Path | None
    camera: Any
    mirror: Any
    board: Board
    rig: Any
    poses: tuple[Pose, ...]
    render: RenderSettings = field(default_factory=RenderSettings)
    sensor: SensorSettings = field(default_factory=SensorSettings)
    views: ViewSettings = field(default_factory=ViewSettings)
    source: str = "<dict>"


_KEYS: dict[str, tuple[str, ...]] = {
    "": ("name", "seed", "camera", "mirror", "board", "views", "render"),
    "camera": ("width", "height", "fx", "fy", "cx", "cy", "skew", "dist", "sensor"),
    "camera.sensor": (
        "model", "bits", "exposure", "full_well", "shot_noise", "read_noise", "gain",
        "black_level", "blur_sigma",
    ),
    "mirror": ("center", "radius"),
    "board": ("cols", "rows", "square", "border"),
    "views": ("count", "distance", "max_tilt_deg", "pose"),
    "views.pose": ("rvec", "tvec"),
    "render": ("spp", "margin_px", "variant", "mirror", "board_emitter"),
}

_REQUIRED = object()
_VARIANT = re.compile(r"(scalar|llvm|cuda)(_ad)?_(mono|rgb|spectral)(_[a-z0-9]+)*")


def _describe(value: Any) -> str:
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"
    if isinstance(value, int):
        return f"an integer ({value})"
    if isinstance(value, float):
        return f"a float ({value!r})"
    if isinstance(value, str):
        return f"a string ({value!r})"
    if isinstance(value, list):
        return f"an array of {len(value)}"
    if isinstance(value, dict):
        return "a table"
    return type(value).__name__


class _Table:
    """Reads one TOML table, with dotted paths for messages; rejects unknown keys."""

    def __init__(self, source: str, path: str, value: Any, schema: str):
        self.source, self.path = source, path
        if not isinstance(value, dict):
            raise self.error(None, f"expected a table, got {_describe(value)}")
        self.data = value
        allowed = _KEYS[schema]
        for key in value:
            if key not in allowed:
                close = difflib.get_close_matches(key, allowed, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise self.error(key, f"unknown key{hint}; allowed keys: {', '.join(allowed)}")

    def name(self, key: str | None) -> str:
        if key is None:
            return self.path or "(top level)"
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str | None, problem: str) -> SceneError:
        return SceneError(self.source, self.name(key), problem)

    def raw(self, key: str, default: Any) -> Any:
        if key not in self.data:
            if default is _REQUIRED:
                raise self.error(key, "missing required field")
            return default
        return self.data[key]

    def table(self, key: str, schema: str) -> _Table:
        return _Table(self.source, self.name(key), self.raw(key, {}), schema)

    def integer(self, key: str, default: Any = _REQUIRED, *, low: int | None = None) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {_describe(value)}")
        if low is not None and value < low:
            raise self.error(key, f"must be >= {low}, got {value}")
        return value

    def number(
        self,
        key: str,
        default: Any = _REQUIRED,
        *,
        low: float | None = None,
        strict: bool = False,
        high: float | None = None,
    ) -> float:
        value = self.raw(key, default)
        return self._number(key, value, low=low, strict=strict, high=high)

    def _number(self, key, value, *, low=None, strict=False, high=None, what="") -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"expected a number{what}, got {_describe(value)}")
        if not math.isfinite(value):
            raise self.error(key, f"must be finite{what}, got {value}")
        if low is not None and (value < low or (strict and value == low)):
            raise self.error(key, f"must be {'>' if strict else '>='} {low:g}{what}, got {value:g}")
        if high is not None and value > high:
            raise self.error(key, f"must be <= {high:g}{what}, got {value:g}")
        return float(value)

    def vector(self, key: str, length: int, default: Any = _REQUIRED) -> tuple[float, ...]:
        value = self.raw(key, default)
        if not isinstance(value, list):
            raise self.error(key, f"expected an array of {length} numbers, got {_describe(value)}")
        if len(value) != length:
            raise self.error(key, f"expected {length} numbers, got {len(value)}")
        return tuple(self._number(key, v, what=f" (entry {i})") for i, v in enumerate(value))

    def boolean(self, key: str, default: Any = _REQUIRED) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {_describe(value)}")
        return value

    def string(self, key: str, default: Any = _REQUIRED, *, choices: tuple[str, ...] = ()) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {_describe(value)}")
        if choices and value not in choices:
            close = difflib.get_close_matches(value, choices, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise self.error(key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}{hint}")
        return value


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any], source: str = "<overrides>") -> dict:
    """Return a deep copy of the raw scene table ``data`` with dotted-key overrides set.

    ``{"camera.sensor.read_noise": 2.0, "render.spp": 16}`` sets (or adds) those fields;
    missing intermediate tables are created. Values are validated later, with the rest
    of the scene, so an override with a bad key or value fails like a bad file would.
    Raises SceneError when a key is empty or passes through a field that is not a table.
    """
    result = copy.deepcopy(dict(data))
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        if not all(parts):
            raise SceneError(source, dotted, "not a dotted field name")
        table = result
        for depth, part in enumerate(parts[:-1]):
            table = table.setdefault(part, {})
            if not isinstance(table, dict):
                raise SceneError(source, dotted, f"{'.'.join(parts[: depth + 1])} is not a table")
        table[parts[-1]] = copy.deepcopy(value)
    return result


def parse_override(text: str) -> tuple[str, Any]:
    """Split ``"render.spp=16"`` into ``("render.spp", 16)``; the value is TOML.

    For command lines; raises ValueError when there is no ``=`` or the value is not
    valid TOML (write strings quoted: ``render.variant="scalar_rgb"``).
    """
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"override {text!r}: expected FIELD=VALUE, e.g. render.spp=16")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"override {text!r}: the value is not valid TOML ({exc})") from None
    return key.strip(), parsed


def load_scene(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Scene:
    """Read, validate and build the scene in the TOML file ``path``.

    ``overrides`` maps dotted field names to values that replace the file's
    (see :func:`apply_overrides`). Raises SceneError naming the file and the field.
    """
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(source, "(file)", f"cannot read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        match = re.search(r"at line (\d+)", str(exc))
        where = f"line {match.group(1)}" if match else "(syntax)"
        raise SceneError(source, where, f"invalid TOML: {exc}") from None
    if overrides:
        data = apply_overrides(data, overrides, source)
    return _build(data, source, path)


def scene_from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Scene:
    """Validate and build a scene from a raw table shaped like a parsed scene file.

    ``source`` names the origin in error messages. Combine with
    :func:`apply_overrides` to vary a scene without writing files.
    """
    return _build(copy.deepcopy(dict(data)), source, None)


def _build(data: dict, source: str, path: Path | None) -> Scene:
    top = _Table(source, "", data, "")
    name = top.string("name")
    if not name.strip():
        raise top.error("name", "must not be empty")
    seed = top.integer("seed", low=0)

    cam_t = top.table("camera", "camera")
    width = cam_t.integer("width", low=1)
    height = cam_t.integer("height", low=1)
    fx = cam_t.number("fx", low=0.0, strict=True)
    fy = cam_t.number("fy", low=0.0, strict=True)
    cx = cam_t.number("cx", (width - 1) / 2)
    cy = cam_t.number("cy", (height - 1) / 2)
    skew = cam_t.number("skew", 0.0)
    dist = cam_t.vector("dist", 5, [0.0] * 5)
    sensor = _sensor(cam_t.table("sensor", "camera.sensor"))

    mir_t = top.table("mirror", "mirror")
    center = np.array(mir_t.vector("center", 3))
    radius = mir_t.number("radius", low=0.0, strict=True)
    if np.linalg.norm(center) <= radius:
        raise mir_t.error(
            "center",
            f"the camera centre is inside the mirror: |center| = {np.linalg.norm(center):.6g} mm"
            f" <= radius = {radius:g} mm",
        )
    if center[2] <= 0:
        raise mir_t.error("center", f"the mirror must be in front of the camera (z > 0), got z = {center[2]:g}")

    board_t = top.table("board", "board")
    board = Board(
        cols=board_t.integer("cols", low=2),
        rows=board_t.integer("rows", low=2),
        square=board_t.number("square", low=0.0, strict=True),
        border=board_t.number("border", 1.0, low=1.0),
    )

    views_t = top.table("views", "views")
    count = views_t.integer("count", low=1) if "count" in views_t.data else None
    distance = views_t.vector("distance", 2, [150.0, 450.0])
    if distance[0] <= 0 or distance[1] < distance[0]:
        raise views_t.error("distance", f"expected [near, far] with 0 < near <= far, got {list(distance)}")
    max_tilt = views_t.number("max_tilt_deg", 45.0, low=0.0, high=80.0)
    explicit = _explicit_poses(views_t, count)

    render = _render(top.table("render", "render"))

    try:
        camera = sc.Camera(
            np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), dist=np.array(dist), size=(width, height)
        )
    except ValueError as exc:
        raise cam_t.error(None, str(exc)) from None
    try:
        mirror = sc.SphericalMirror(center=center, radius=radius)
    except ValueError as exc:
        raise mir_t.error(None, str(exc)) from None
    rig = sc.Rig(camera, mirror)

    if explicit is not None:
        _check_visible(rig, board, explicit, views_t)
        poses = tuple(explicit)
        views = ViewSettings(len(poses), distance, max_tilt, explicit=True)
    else:
        views = ViewSettings(15 if count is None else count, distance, max_tilt, explicit=False)
        try:
            poses = tuple(generate_poses(rig, board, views.count, seed, distance=distance, max_tilt_deg=max_tilt))
        except PoseGenerationError as exc:
            raise views_t.error(
                None,
                f"{exc}; try fewer views (views.count), another distance range (views.distance)"
                " or another board size (board.square)",
            ) from None

    return Scene(
        name=name, seed=seed, path=path, camera=camera, mirror=mirror, board=board, rig=rig,
        poses=poses, render=render, sensor=sensor, views=views, source=source,
    )


def _sensor(t: _Table) -> SensorSettings:
    bits = t.integer("bits", 8)
    if bits not in (8, 16):
        raise t.error("bits", f"must be 8 or 16, got {bits}")
    full_well = t.number("full_well", 20000.0, low=0.0, strict=True)
    return SensorSettings(
        model=t.string("model", "ccd", choices=("ccd", "ideal")),
        bits=bits,
        exposure=t.number("exposure", 0.8, low=0.0, strict=True),
        full_well=full_well,
        shot_noise=t.boolean("shot_noise", True),
        read_noise=t.number("read_noise", 12.0, low=0.0),
        gain=t.number("gain", (2.0**bits - 1.0) / full_well, low=0.0, strict=True),
        black_level=t.number("black_level", 0.0, low=0.0),
        blur_sigma=t.number("blur_sigma", 0.0, low=0.0),
    )


def _render(t: _Table) -> RenderSettings:
    variant = t.string("variant", "auto")
    if variant != "auto" and not _VARIANT.fullmatch(variant):
        raise t.error("variant", f"expected \"auto\" or a Mitsuba variant such as \"llvm_ad_rgb\", got {variant!r}")
    return RenderSettings(
        spp=t.integer("spp", 256, low=1),
        margin_px=t.integer("margin_px", 16, low=0),
        variant=variant,
        mirror=t.string("mirror", "aluminium", choices=("aluminium", "ideal")),
        board_emitter=t.boolean("board_emitter", False),
    )


def _explicit_poses(views_t: _Table, count: int | None) -> list[Pose] | None:
    if "pose" not in views_t.data:
        return None
    entries = views_t.data["pose"]
    if not isinstance(entries, list) or not entries:
        raise views_t.error("pose", f"expected one or more [[views.pose]] tables, got {_describe(entries)}")
    poses = []
    for i, entry in enumerate(entries):
        t = _Table(views_t.source, f"{views_t.name('pose')}[{i}]", entry, "views.pose")
        poses.append(Pose(t.vector("rvec", 3), t.vector("tvec", 3)))
    if count is not None and count != len(poses):
        raise views_t.error(
            "count", f"is {count} but {len(poses)} [[views.pose]] entries are listed; make them match or drop count"
        )
    return poses


def _check_visible(rig: Any, board: Board, poses: list[Pose], views_t: _Table) -> None:
    """Reject an explicit pose unless every corner's reflection exists and the board
    does not stand between the camera and it (the truth's rule, see
    :func:`spherecat.scene.posegen.board_blocks_reflection`)."""
    for i, pose in enumerate(poses):
        proj = rig.project(pose.transform(board.points))
        status = np.asarray(proj.status)
        what = "are not visible"
        reasons = [f"{k} ({sc.Status(int(s)).name})" for k, s in enumerate(status) if s != sc.Status.VISIBLE]
        if not reasons:
            what = "are hidden by the board itself, which stands between the camera and their reflections"
            reasons = [str(k) for k in np.flatnonzero(board_blocks_reflection(board, pose, proj.reflection))]
        if reasons:
            more = f" and {len(reasons) - 8} more" if len(reasons) > 8 else ""
            raise SceneError(
                views_t.source,
                f"{views_t.name('pose')}[{i}]",
                f"{len(reasons)} of {board.n} corners {what}: {', '.join(reasons[:8])}{more}",
            )
