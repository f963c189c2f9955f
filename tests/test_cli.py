"""The command line's boundary: one line and exit status 2 for bad input, 130 for Ctrl-C.

Every case goes through ``spherecat.cli.main`` (or the ``spherecat`` command in a
subprocess) as a user types it. The data set is the quick scene's true corners as
detections (tests/test_calibrate.py's ``write_dataset``); nothing here renders.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from spherecat.cli import main
from spherecat.scene.scenefile import load_scene
from test_calibrate import write_dataset

REPO = Path(__file__).resolve().parents[1]
QUICK = REPO / "scenes" / "quick.toml"


@pytest.fixture(scope="module")
def quick():
    return load_scene(QUICK)


@pytest.fixture
def data(quick, tmp_path):
    """A detected data set of the quick scene: truth.json, detections.json and one image."""
    folder = tmp_path / "data"
    folder.mkdir()
    write_dataset(folder, quick, 0.0, [True] * len(quick.poses))
    (folder / "view_000.png").write_bytes(b"an input image")
    return folder


def test_bad_seed_names_the_option(data, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["calibrate", str(data), "--seed", "-1"])
    assert exit_.value.code == 2
    assert "argument --seed: expected an integer >= 0, got -1" in capsys.readouterr().err


def test_loader_errors_are_one_line_and_exit_2(data, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\nseed = 1\n[camera]\nwidth = "wide"\n')
    (data / "detections.json").write_text("[]")
    no_truth = tmp_path / "no_truth"
    no_truth.mkdir()
    for argv, named in ((["render", str(bad), "--out", str(tmp_path / "r")], bad),
                        (["validate", str(bad), "--out", str(tmp_path / "v")], bad),
                        (["sweep", str(bad), "--set", "render.spp=4,8", "--out", str(tmp_path / "s")], bad),
                        (["detect", str(no_truth)], no_truth),
                        (["calibrate", str(data)], data / "detections.json")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith(f"spherecat {argv[0]}: ") and str(named) in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml", "data", "no_truth"]


def test_ctrl_c_prints_one_line_and_exits_130(data):
    """A real SIGINT, sent by the process to itself in the middle of ``spherecat calibrate``."""
    script = textwrap.dedent("""
        import os, signal, sys, time
        from spherecat.calib import calibrate
        from spherecat.cli import main

        def interrupted_fit(*args, **kwargs):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(10)

        calibrate.calibrate_dataset = interrupted_fit
        sys.exit(main(["calibrate", sys.argv[1]]))
    """)
    proc = subprocess.run([sys.executable, "-c", script, str(data)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 130
    assert proc.stderr.strip().splitlines() == ["spherecat calibrate: interrupted"]
    assert not (data / "calib.json").exists()