"""Validation suites: reading ``validation/NAME.toml`` into a :class:`Suite`, the scenes
(``[[run]]``, with overrides and per-run limits), thresholds and :class:`Options` that
:func:`spherecat.verify.validate.run_suite` runs. Paths in a suite file are relative to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from spherecat.verify.thresholds import VALIDATION_DIR, Thresholds, load_thresholds, parse_limits, read_toml


@dataclass(frozen=True)
class Options:
    """What a validation run does besides the chain itself (a suite's ``[options]``).

    reference_sample: points checked against the brute-force FP; jacobian_sample: points
    whose Jacobians are checked against finite differences; visibility_sample: hidden
    and inside-the-mirror points (of each kind) that must come out invalid;
    round_trip_distance: mm along each reflected ray; table1: run the finite-difference
    calibration of Table 1; benchmark: "auto" (the committed benchmark,
    reports/benchmark/projection.json, with the per-point loop, when it exists, else
    "short"), "short" (measure FP/BP throughput for n up to benchmark_max_n points in
    this run) or "none"; central: fit the central (Mei unified) baseline on the same
    detections.
    """

    reference_sample: int = 200
    jacobian_sample: int = 100
    visibility_sample: int = 2000
    round_trip_distance: float = 400.0
    table1: bool = True
    benchmark: str = "auto"
    benchmark_max_n: int = 100_000
    central: bool = True

    def __post_init__(self):
        if self.benchmark not in ("auto", "short", "none"):
            raise ValueError(f"options.benchmark: must be 'auto', 'short' or 'none', got {self.benchmark!r}")
        for name in ("reference_sample", "jacobian_sample", "visibility_sample", "benchmark_max_n"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"options.{name}: must be an integer >= 1, got {v!r}")
        if not (isinstance(self.round_trip_distance, (int, float)) and self.round_trip_distance > 0):
            raise ValueError(f"options.round_trip_distance: must be > 0 mm, got {self.round_trip_distance!r}")


@dataclass(frozen=True)
class SuiteRun:
    """One scene of a suite: ``name`` is its output sub-folder."""

    scene: Path
    name: str
    overrides: dict = field(default_factory=dict)
    limits: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    path: Path
    thresholds: Thresholds
    options: Options
    runs: tuple[SuiteRun, ...]


def suite_path(name: str) -> Path:
    """``validation/NAME.toml``, or NAME itself when it is a path to a file."""
    p = Path(name)
    if p.suffix == ".toml" and p.is_file():
        return p
    candidate = VALIDATION_DIR / f"{name}.toml"
    if candidate.is_file() and name != "thresholds":
        return candidate
    known = sorted(q.stem for q in VALIDATION_DIR.glob("*.toml") if q.stem != "thresholds")
    raise ValueError(f"--suite {name!r}: no such suite (known: {', '.join(known) or 'none'}; or give a .toml path)")


def load_suite(name: str) -> Suite:
    """Read a suite file. Paths in it are relative to the file::

        name = "quick"
        description = "..."
        thresholds = "thresholds.toml"      # optional; default: thresholds.toml beside it
        [options]                           # see Options
        table1 = false
        [[run]]
        scene = "../scenes/quick.toml"
        name = "quick"                      # optional; default: the scene file's stem
        overrides = { "render.spp" = 16 }   # optional, dotted scene fields
        [run.limits]                        # optional, on top of thresholds.toml
        "calib.reproj.mean_px" = { max = 0.2 }
    """
    path = suite_path(name)
    data = read_toml(path, "suite")
    unknown = set(data) - {"name", "description", "thresholds", "options", "run"}
    if unknown:
        raise ValueError(f"{path}: unknown keys {sorted(unknown)}")
    base = path.parent
    thresholds = load_thresholds(base / data.get("thresholds", "thresholds.toml"))
    try:
        options = Options(**data.get("options", {}))
    except TypeError as exc:
        raise ValueError(f"{path}: options: {exc}") from None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    runs = []
    entries = data.get("run", [])
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: run: a suite needs at least one [[run]] with a scene")
    seen = set()
    for i, entry in enumerate(entries):
        where = f"{path}: run[{i}]"
        unknown = set(entry) - {"scene", "name", "overrides", "limits"}
        if unknown:
            raise ValueError(f"{where}: unknown keys {sorted(unknown)}")
        if "scene" not in entry:
            raise ValueError(f"{where}: scene: missing (a scene file relative to the suite file)")
        scene = (base / entry["scene"]).resolve()
        if not scene.is_file():
            raise ValueError(f"{where}: scene: no such file {scene}")
        run_name = entry.get("name", scene.stem)
        if run_name in seen:
            raise ValueError(f"{where}: name: {run_name!r} used twice; give each run its own name")
        seen.add(run_name)
        overrides = entry.get("overrides", {})
        if not isinstance(overrides, dict):
            raise ValueError(f"{where}: overrides: must be a table of dotted scene fields")
        limits = parse_limits(entry.get("limits", {}), f"{where}: limits")
        runs.append(SuiteRun(scene, run_name, dict(overrides), limits))
    return Suite(data.get("name", path.stem), data.get("description", ""), path, thresholds, options, tuple(runs))
