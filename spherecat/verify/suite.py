"""Validation suites: ``validation/NAME.toml`` read into a :class:`Suite` (the scenes,
``[[run]]`` with overrides and per-run limits, the thresholds and the
:class:`spherecat.verify.validate.Options`), and :func:`run_suite`, which validates each
run into ``OUT/<run name>/`` and writes ``OUT/suite.md`` and ``suite.json``. Paths in a
suite file are relative to it; run and suite names are plain names (:func:`plain_name`),
so that every folder derived from them lies inside the output folder.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

from spherecat.io.atomic import write_bytes, write_json
from spherecat.verify.runfolder import RunFolder, check_complete
from spherecat.verify.thresholds import (VALIDATION_DIR, Thresholds, load_thresholds, merge_limits, parse_limits,
                                         read_toml)
from spherecat.verify.validate import Options, RunResult, display_path, validate_scene

#: A plain name: letters, digits, '_', '-', '.', starting with a letter or digit (so
#: never '..', a separator or an absolute path), at most 64 characters.
PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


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
        [options]                           # see spherecat.verify.validate.Options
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
        run_name = plain_name(entry.get("name", scene.stem), f"{where}: name")
        if run_name in seen:
            raise ValueError(f"{where}: name: {run_name!r} used twice; give each run its own name")
        seen.add(run_name)
        overrides = entry.get("overrides", {})
        if not isinstance(overrides, dict):
            raise ValueError(f"{where}: overrides: must be a table of dotted scene fields")
        limits = parse_limits(entry.get("limits", {}), f"{where}: limits")
        runs.append(SuiteRun(scene, run_name, dict(overrides), limits))
    name = plain_name(data.get("name", path.stem), f"{path}: name")
    return Suite(name, data.get("description", ""), path, thresholds, options, tuple(runs))


def plain_name(name, where: str) -> str:
    """``name`` when it is a :data:`PLAIN_NAME`; ValueError naming ``where`` otherwise."""
    if not isinstance(name, str) or not PLAIN_NAME.fullmatch(name):
        raise ValueError(f"{where}: {name!r} is not a plain name (letters, digits, '_', '-', '.', starting with a "
                         "letter or digit, at most 64 characters; no path separators)")
    return name


def run_suite(suite: Suite, out_dir, *, projector=None, calibrator=None, baseline=None, rerender=False,
              progress=True) -> list[RunResult]:
    """Run every scene of a suite into ``out_dir/<run name>/`` and write
    ``out_dir/suite.md`` and ``suite.json`` (switched in with the folder's INCOMPLETE
    marker, :mod:`spherecat.verify.runfolder`). ``baseline``: a folder holding an
    earlier run of the same suite (``<run name>/metrics.json`` each)."""
    out_dir = Path(out_dir)
    base = Path(baseline) if baseline is not None else None
    if base is not None and not base.is_dir():
        raise ValueError(f"--baseline {base}: for a suite, give the folder of an earlier run of it")
    if base is not None:
        check_complete(base, "--baseline")
    results = []
    with RunFolder(out_dir) as incoming:
        for k, run in enumerate(suite.runs):
            if progress:
                print(f"== suite {suite.name}: run {k + 1}/{len(suite.runs)}: {run.name} ({run.scene})",
                      file=sys.stderr)
            result = validate_scene(
                run.scene, out_dir / run.name, overrides=run.overrides, limits=_run_limits(suite, run),
                tolerances=suite.thresholds.tolerances, options=suite.options, projector=projector,
                calibrator=calibrator, baseline=None if base is None else base / run.name / "metrics.json",
                suite=suite.name, rerender=rerender, progress=progress, prefix=f"{run.name} ")
            results.append(replace(result, name=run.name))
        _write_suite_report(suite, results, incoming)
    return results


def _run_limits(suite: Suite, run: SuiteRun) -> dict:
    scene = read_toml(run.scene, "scene")
    return merge_limits(suite.thresholds.limits, suite.thresholds.scenes.get(str(scene.get("name", run.scene.stem)),
                                                                             {}), run.limits)


def _write_suite_report(suite: Suite, results: list[RunResult], folder: Path) -> None:
    passed = all(r.passed for r in results)
    rows = [{"run": r.name, "passed": r.passed, "failed": [c.metric for c in r.checks if c.failed]
             + [x.metric for x in r.regression or [] if x.failed], "time_s": r.doc["timings_s"]["total"],
             "report": str(Path(r.name) / "report.html")} for r in results]
    write_json(folder / "suite.json", {"suite": suite.name, "file": display_path(suite.path), "passed": passed,
                                       "runs": rows})
    lines = [f"# spherecat suite {suite.name}: {'PASS' if passed else 'FAIL'}", "", suite.description, "",
             "| run | result | failed metrics | time (s) | report |", "|---|---|---|---:|---|"]
    lines += [f"| {r['run']} | {'pass' if r['passed'] else 'FAIL'} | {', '.join(r['failed']) or '-'} "
              f"| {r['time_s']:.1f} | [{r['report']}]({r['report']}) |" for r in rows]
    write_bytes(folder / "suite.md", ("\n".join(lines) + "\n").encode("utf-8"))
