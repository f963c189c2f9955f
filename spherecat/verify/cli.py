"""``spherecat validate``: the command line of the validation chain
(:mod:`spherecat.verify.validate`) and of suites (:mod:`spherecat.verify.suite`).

Exit status: 0 when every check (and the regression comparison) passes, 1 when any
fails (a table of the failures on stderr), 2 for bad input: a scene, suite, thresholds
file, baseline or hook that cannot be used, or a hook result that breaks its contract.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from spherecat.cli import command
from spherecat.io.outputs import output_dir
from spherecat.scene.scenefile import camera_override, load_scene, parse_override
from spherecat.verify.regression import regression_table
from spherecat.verify.runfolder import INCOMING, MARKER
from spherecat.verify.suite import load_suite, plain_name, run_suite
from spherecat.verify.thresholds import checks_table, format_value, load_thresholds
from spherecat.verify.validate import REPO_ROOT, validate_scene

DEFAULT_SCENE = REPO_ROOT / "scenes" / "paper.toml"
#: The parent of the default output folders (out/<scene name>, out/suite-<name>).
DEFAULT_OUT = Path("out")


def default_scene() -> Path:
    """``scenes/paper.toml`` of the spherecat checkout (works from any folder when
    spherecat is installed editable); ValueError when it is not there."""
    if not DEFAULT_SCENE.is_file():
        raise ValueError(f"no SCENE given and the default scene {DEFAULT_SCENE} does not exist (spherecat is "
                         "not installed from a checkout?): pass a scene file, e.g. spherecat validate my_scene.toml")
    return DEFAULT_SCENE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``spherecat validate``."""
    parser.add_argument("scene", nargs="?", metavar="SCENE",
                        help="scene file (TOML); default: scenes/paper.toml of the spherecat checkout")
    parser.add_argument("--suite", metavar="NAME", help="run a suite instead: quick, paper, stress "
                        "(validation/NAME.toml) or a suite file")
    parser.add_argument("--out", metavar="DIR", help="output folder (default: out/<scene name>, or out/suite-<name> "
                        "for a suite, under the current folder); renders go to DIR/renders and are reused")
    parser.add_argument("--baseline", metavar="PATH", help="compare with a stored run: its metrics.json or folder "
                        "(for a suite: the folder of an earlier run of the suite)")
    parser.add_argument("--thresholds", metavar="FILE", help="thresholds file (default: validation/thresholds.toml)")
    parser.add_argument("--projector", metavar="HOOK", help="forward projection to check: an entry point of "
                        "spherecat.projectors, module:function or file.py:function (default: spherecat's own)")
    parser.add_argument("--calibrator", metavar="HOOK", help="calibration function: an entry point of "
                        "spherecat.calibrators, module:function or file.py:function (default: spherecat's own)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a scene field, e.g. --set render.spp=64 (repeatable; not with --suite)")
    parser.add_argument("--camera", metavar="FILE", help="camera file (spherecat's camera.json or OpenCV's "
                        "FileStorage YAML/XML/JSON) that replaces the scene's camera (not with --suite)")
    parser.add_argument("--rerender", action="store_true", help="delete DIR/renders first instead of reusing it")
    parser.add_argument("--quiet", action="store_true", help="no progress display")


#: What one validation run writes into its folder: files, and folders.
RUN_FILES = ("calib.json", "metrics.json", "report.md", "report.html", MARKER)
RUN_DIRS = ("renders", "figures", INCOMING)


def _check_outputs(out, inputs, runs=None, baseline=None) -> Path:
    """The run's folder ``out`` (or, for a suite, ``out`` and each of its ``runs``' folders),
    checked before any work by :func:`spherecat.io.outputs.output_dir`: writable, and
    sparing ``inputs`` and the ``baseline`` (a metrics.json or, for a suite, a folder of runs)."""
    if runs is None:
        spared = [*inputs, baseline, baseline and Path(baseline) / "metrics.json"]
        return output_dir(out, files=RUN_FILES, dirs=RUN_DIRS, inputs=spared)
    out = output_dir(out, files=("suite.json", "suite.md", MARKER), dirs=[*runs, INCOMING], inputs=inputs)
    for name in runs:
        _check_outputs(out / name, inputs, baseline=baseline and Path(baseline) / name)
    return out


@command("validate")
def run(args: argparse.Namespace) -> int:
    """``spherecat validate`` (see the module docstring for the exit status)."""
    results = _suite(args) if args.suite else _scene(args)
    for r in results:
        _print_result(r)
    return 0 if all(r.passed for r in results) else 1


def _suite(args) -> list:
    if args.scene or args.overrides or args.camera:
        raise ValueError("--suite: give either a suite or a SCENE (with --set or --camera), not both")
    suite = load_suite(args.suite)
    if args.thresholds:
        suite = replace(suite, thresholds=load_thresholds(args.thresholds))
    out = _check_outputs(DEFAULT_OUT / f"suite-{suite.name}" if args.out is None else args.out,
                         [suite.path, args.thresholds], [r.name for r in suite.runs], args.baseline)
    return run_suite(suite, out, projector=args.projector, calibrator=args.calibrator, baseline=args.baseline,
                     rerender=args.rerender, progress=not args.quiet)


def _scene(args) -> list:
    path = Path(args.scene) if args.scene else default_scene()
    # The camera file first, so that a --set camera.fx=... after it is refused (camera.file
    # and the fields it replaces), not silently dropped.
    overrides = {**(camera_override(path, args.camera) if args.camera else {}),
                 **dict(parse_override(o) for o in args.overrides)}
    name = plain_name(load_scene(path, overrides=overrides).name, f"{path}: name")
    th = load_thresholds(args.thresholds)
    out = _check_outputs(DEFAULT_OUT / name if args.out is None else args.out, [path, args.thresholds, args.camera],
                         baseline=args.baseline)
    return [validate_scene(path, out, overrides=overrides, limits=th.for_scene(name), tolerances=th.tolerances,
                           projector=args.projector, calibrator=args.calibrator, baseline=args.baseline,
                           rerender=args.rerender, progress=not args.quiet)]


def _print_result(r) -> None:
    m = r.doc["metrics"]
    print(f"{r.name}: {'PASS' if r.passed else 'FAIL'}  radius err {format_value(m.get('calib.radius.err_mm'))} mm, "
          f"centre err {format_value(m.get('calib.center.err_mm'))} mm, reprojection mean "
          f"{format_value(m.get('calib.reproj.mean_px'))} px, {r.doc['timings_s']['total']:.0f} s "
          f"-> {r.out_dir / 'report.html'}")
    if any(c.failed for c in r.checks):
        print(f"\n{r.name}: metrics outside their thresholds:\n{checks_table(r.checks, only_failed=True)}\n",
              file=sys.stderr)
    if r.regression and any(x.failed for x in r.regression):
        print(f"\n{r.name}: metrics worse than the baseline allows:\n"
              f"{regression_table(r.regression, only_failed=True)}\n", file=sys.stderr)
