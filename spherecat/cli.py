"""The ``spherecat`` command line.

Each sub-command lives in the module named after its job. A module takes part by
defining ``add_arguments(parser)`` and ``run(args) -> int``. Only the module of the
command being run is imported, so that ``spherecat detect`` never pays for Mitsuba.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help), in the order of the pipeline.
COMMANDS: dict[str, tuple[str, str]] = {
    "render": ("spherecat.render.render", "render a scene's views with Mitsuba: PNG, EXR, truth.json, contact sheet"),
    "detect": ("spherecat.calib.detect", "find the chessboard corners of every view: DIR/detections.json"),
    "calibrate": ("spherecat.calib.calibrate", "calibrate the mirror and the board poses from DIR/detections.json"),
    "validate": ("spherecat.verify.cli", "run the whole chain on a scene, report, and check the thresholds"),
    "sweep": ("spherecat.verify.sweep", "run the chain over parameter values on a Dask cluster"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(
        prog="spherecat",
        description="Render-and-verify testbed for a pinhole camera looking at a spherical mirror.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    chosen = argv[0] if argv and argv[0] in COMMANDS else None
    for name, (module_name, help_text) in COMMANDS.items():
        cmd = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            module = importlib.import_module(module_name)
            module.add_arguments(cmd)
            cmd.set_defaults(_run=module.run)
    args = parser.parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
