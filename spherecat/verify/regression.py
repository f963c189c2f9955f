"""Regression testing: compare a validation run's metrics with a stored baseline run.

A run's ``metrics.json`` holds a flat table ``"metrics": {name: number}`` (see
``docs/validation.md``). The ``[regression]`` table of ``validation/thresholds.toml``
says, for each metric that is guarded, which direction is better and how much worse
than the baseline it may get::

    [regression]
    "calib.radius.abs_err_mm" = { better = "lower", atol = 0.005, rtol = 0.5 }

A metric fails when it is worse than the baseline by more than ``atol + rtol * |baseline|``.
A guarded metric that the baseline has and the new run lacks fails too (a check that
silently stopped running is a regression); one that only the new run has is reported as
new, not failed.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from spherecat.verify.runfolder import check_complete

BETTER = ("lower", "higher")


@dataclass(frozen=True)
class Tolerance:
    """How much worse than its baseline value one metric may get."""

    better: str = "lower"
    atol: float = 0.0
    rtol: float = 0.0

    def __post_init__(self):
        if self.better not in BETTER:
            raise ValueError(f"better: must be one of {BETTER}, got {self.better!r}")
        for name in ("atol", "rtol"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class RegressionCheck:
    """One guarded metric, compared with its baseline value.

    ``change`` is new - baseline, signed so that positive is worse; ``allowed`` is the
    worsening the tolerance permits. ``status`` is "ok", "worse", "missing" (in the
    baseline, not in the new run), "new" (only in the new run) or "absent" (in neither).
    """

    metric: str
    baseline: float | None
    value: float | None
    change: float | None
    allowed: float | None
    status: str

    @property
    def failed(self) -> bool:
        return self.status in ("worse", "missing")


def parse_tolerances(table: dict, source: str = "[regression]") -> dict[str, Tolerance]:
    """Parse a ``[regression]`` table into ``{metric: Tolerance}``.

    Raises ValueError naming ``source`` and the metric when an entry is malformed.
    """
    if not isinstance(table, dict):
        raise ValueError(f"{source}: must be a table of metric = {{better, atol, rtol}}")
    out = {}
    for metric, entry in table.items():
        if not isinstance(entry, dict):
            raise ValueError(f"{source}: {metric!r}: must be a table like {{better = \"lower\", atol = 0.01}}")
        unknown = set(entry) - {"better", "atol", "rtol"}
        if unknown:
            raise ValueError(f"{source}: {metric!r}: unknown keys {sorted(unknown)}")
        try:
            out[metric] = Tolerance(**entry)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{source}: {metric!r}: {exc}") from None
    return out


def load_baseline(path: str | Path) -> dict[str, float]:
    """Read the flat ``metrics`` table of a stored run's ``metrics.json``.

    ``path`` may name the file or the folder that holds it; a folder that a run
    did not finish writing (its INCOMPLETE marker) is refused.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "metrics.json"
    check_complete(path.parent, "baseline")
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"baseline: {path}: no such file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"baseline: {path}: not valid JSON ({exc})") from None
    metrics = doc.get("metrics") if isinstance(doc, dict) else None
    if not isinstance(metrics, dict):
        raise ValueError(f"baseline: {path}: no 'metrics' table; is this a spherecat metrics.json?")
    return {k: v for k, v in metrics.items() if _is_number(v)}


def check_regression(metrics: dict, baseline: dict, tolerances: dict[str, Tolerance]) -> list[RegressionCheck]:
    """Compare every guarded metric of a run with the baseline, in the tolerances' order."""
    rows = []
    for metric, tol in tolerances.items():
        new = metrics.get(metric)
        old = baseline.get(metric)
        new = float(new) if _is_number(new) else None
        old = float(old) if _is_number(old) else None
        if old is None and new is None:
            rows.append(RegressionCheck(metric, None, None, None, None, "absent"))
            continue
        if new is None:
            rows.append(RegressionCheck(metric, old, None, None, None, "missing"))
            continue
        if old is None:
            rows.append(RegressionCheck(metric, None, new, None, None, "new"))
            continue
        change = new - old if tol.better == "lower" else old - new
        allowed = tol.atol + tol.rtol * abs(old)
        worse = not math.isfinite(new) or change > allowed
        rows.append(RegressionCheck(metric, old, new, change, allowed, "worse" if worse else "ok"))
    return rows


def regression_table(rows: list[RegressionCheck], only_failed: bool = False) -> str:
    """A Markdown table of comparisons (also readable as plain text)."""
    lines = [
        "| metric | baseline | this run | worse by | allowed | status |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        if only_failed and not r.failed:
            continue
        lines.append(
            f"| {r.metric} | {_fmt(r.baseline)} | {_fmt(r.value)} | {_fmt(r.change)} "
            f"| {_fmt(r.allowed)} | {r.status.upper() if r.failed else r.status} |"
        )
    return "\n".join(lines)


def _is_number(v) -> bool:
    return isinstance(v, (int, float))


def _fmt(v) -> str:
    if v is None:
        return "-"
    return f"{v:.4g}"
