"""Thresholds of ``spherecat validate``: reading ``validation/thresholds.toml``, merging
its limit layers, checking a run's metrics against them, and the table of the checks.

A metric is a number of the flat ``metrics`` table of metrics.json, named by a dotted
path (``calib.radius.abs_err_mm``; units in the name). A limit bounds one metric
(``min``, ``max``); layers (the file's ``[limits]``, ``[scenes.<name>.limits]``, a suite
run's ``[run.limits]``) are merged, a later layer winning and an empty table removing an
inherited limit. The file's ``[regression]`` table holds the tolerances of
:mod:`spherecat.verify.regression`, and ``[targets]`` the goals that benchmarks
(benchmarks/bench_calibration.py) report as met or not: wall-clock goals live there,
never in a limit, because a time on a shared machine is no pass/fail criterion.

This file is the one table of targets: validate, the benchmarks and the tests read it.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from spherecat.verify.regression import parse_tolerances

VALIDATION_DIR = Path(__file__).resolve().parents[2] / "validation"
DEFAULT_THRESHOLDS = VALIDATION_DIR / "thresholds.toml"


def format_value(v) -> str:
    """A metric value for tables and messages: ``-`` for None, 4 significant digits."""
    if v is None:
        return "-"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


@dataclass(frozen=True)
class Limit:
    """Bounds on one metric. A metric that is missing (or NaN) fails unless ``optional``."""

    min: float | None = None
    max: float | None = None
    optional: bool = False

    def describe(self) -> str:
        if self.min is not None and self.max is not None:
            return f"{format_value(self.min)} .. {format_value(self.max)}"
        if self.max is not None:
            return f"<= {format_value(self.max)}"
        if self.min is not None:
            return f">= {format_value(self.min)}"
        return "(none)"


@dataclass(frozen=True)
class Check:
    """One metric checked against its limit; ``status`` is "ok", "FAIL", "MISSING" or
    "skipped" (an optional metric that this run does not have)."""

    metric: str
    value: float | None
    limit: Limit
    status: str

    @property
    def failed(self) -> bool:
        return self.status in ("FAIL", "MISSING")


def parse_limits(table: dict, source: str) -> dict[str, Limit | None]:
    """Parse ``{metric: {min, max, optional}}``. An empty table ``{}`` maps to None,
    which removes an inherited limit when merged (see :func:`merge_limits`)."""
    if not isinstance(table, dict):
        raise ValueError(f"{source}: must be a table of metric = {{max = ..}} entries")
    out: dict[str, Limit | None] = {}
    for metric, entry in table.items():
        where = f"{source}: {metric!r}"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: must be a table like {{max = 0.05}}")
        unknown = set(entry) - {"min", "max", "optional"}
        if unknown:
            raise ValueError(f"{where}: unknown keys {sorted(unknown)} (expected min, max, optional)")
        for key in ("min", "max"):
            v = entry.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
                raise ValueError(f"{where}: {key} must be a finite number, got {v!r}")
        if not isinstance(entry.get("optional", False), bool):
            raise ValueError(f"{where}: optional must be true or false")
        if entry.get("min") is not None and entry.get("max") is not None and entry["min"] > entry["max"]:
            raise ValueError(f"{where}: min {entry['min']} > max {entry['max']}")
        out[metric] = Limit(entry.get("min"), entry.get("max"), entry.get("optional", False)) if entry else None
    return out


def merge_limits(*layers: dict[str, Limit | None]) -> dict[str, Limit]:
    """Merge limit tables, later layers winning; a None entry removes the metric."""
    merged: dict[str, Limit | None] = {}
    for layer in layers:
        merged.update(layer)
    return {k: v for k, v in merged.items() if v is not None}


def check_limits(metrics: dict, limits: dict[str, Limit]) -> list[Check]:
    """Check each limited metric of a run (metrics: flat {name: number})."""
    checks = []
    for metric, limit in limits.items():
        value = metrics.get(metric)
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            value = float(value) if isinstance(value, (int, float)) else None
            status = "skipped" if limit.optional and value is None else "MISSING" if value is None else "FAIL"
            checks.append(Check(metric, value, limit, status))
            continue
        bad = (limit.min is not None and value < limit.min) or (limit.max is not None and value > limit.max)
        checks.append(Check(metric, float(value), limit, "FAIL" if bad else "ok"))
    return checks


def checks_table(checks: list[Check], only_failed: bool = False) -> str:
    """A Markdown table (also plain-text readable) of threshold checks."""
    lines = ["| metric | value | limit | status |", "|---|---:|---|---|"]
    for c in checks:
        if only_failed and not c.failed:
            continue
        lines.append(f"| {c.metric} | {format_value(c.value)} | {c.limit.describe()} | {c.status} |")
    return "\n".join(lines)


@dataclass(frozen=True)
class Thresholds:
    """``validation/thresholds.toml``: default limits, per-scene limit overrides (by scene
    name), the regression tolerances, and the benchmarks' targets (reported, never
    checked by validate)."""

    path: Path | None
    limits: dict[str, Limit | None]
    scenes: dict[str, dict[str, Limit | None]]
    tolerances: dict
    targets: dict[str, Limit]

    def for_scene(self, name: str) -> dict[str, Limit]:
        return merge_limits(self.limits, self.scenes.get(name, {}))


def load_thresholds(path: str | Path | None = None) -> Thresholds:
    """Read a thresholds file (default ``validation/thresholds.toml``)::

        [limits]
        "calib.radius.abs_err_mm" = { max = 0.02 }
        [scenes.quick.limits]          # overrides for the scene named "quick"
        "detect.corner_err.mean_px" = { max = 0.15 }
        [regression]
        "calib.radius.abs_err_mm" = { better = "lower", atol = 0.005, rtol = 0.5 }
        [targets]                      # reported by benchmarks, never a gate
        "table1.speedup" = { min = 20 }
    """
    path = Path(path) if path is not None else DEFAULT_THRESHOLDS
    data = read_toml(path, "thresholds")
    unknown = set(data) - {"limits", "scenes", "regression", "targets"}
    if unknown:
        raise ValueError(f"{path}: unknown tables {sorted(unknown)} (expected limits, scenes, regression, targets)")
    scenes = {}
    for name, table in data.get("scenes", {}).items():
        if not isinstance(table, dict) or set(table) - {"limits"}:
            raise ValueError(f"{path}: scenes.{name}: expected only a [scenes.{name}.limits] table")
        scenes[name] = parse_limits(table.get("limits", {}), f"{path}: scenes.{name}.limits")
    return Thresholds(
        path=path,
        limits=parse_limits(data.get("limits", {}), f"{path}: limits"),
        scenes=scenes,
        tolerances=parse_tolerances(data.get("regression", {}), f"{path}: regression"),
        targets=merge_limits(parse_limits(data.get("targets", {}), f"{path}: targets")),
    )


def read_toml(path: Path, what: str) -> dict:
    """The TOML file ``path`` as a dict; ValueError naming the ``what`` file when it is
    missing or not valid TOML."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8-sig"))  # skips an editor's UTF-8 BOM
    except FileNotFoundError:
        raise ValueError(f"{what} file {path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{what} file {path}: invalid TOML: {exc}") from None
