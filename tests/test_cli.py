"""The command line's boundary: outputs checked before any work, inputs never
overwritten, one line and exit status 2 for bad input, 130 for Ctrl-C.

Every case goes through ``spherecat.cli.main`` (or the ``spherecat`` command in a
subprocess) as a user types it. The data set is the quick scene's true corners as
detections (tests/test_calibrate.py's ``write_dataset``); nothing here renders. A
refused command must leave the folder tree exactly as it was: no file written,
replaced or created, which the tests check by comparing file contents.
"""

from __future__ import annotations

import json
import os
import shutil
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


def tree(root: Path) -> dict[str, bytes | None]:
    """Every path below ``root`` -> its bytes (None for a folder)."""
    return {str(p.relative_to(root)): None if p.is_dir() else p.read_bytes() for p in sorted(root.rglob("*"))}


def refused(capsys, argv: list[str], command: str, path) -> str:
    """Run ``spherecat argv``; it must exit 2 with one line ``spherecat COMMAND: PATH: ...``."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"spherecat {command}: {path}: "), err
    return err


def test_unwritable_outputs_are_refused_before_any_work(data, tmp_path, capsys):
    file = tmp_path / "file"
    file.write_text("not a folder")
    (tmp_path / "det").mkdir()
    shutil.copy(data / "truth.json", tmp_path / "det" / "truth.json")
    (tmp_path / "det" / "detections.json").mkdir()
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "renders").write_text("not a folder")
    before = tree(tmp_path)
    cases = [
        (["render", str(QUICK), "--out", str(file)], file, "not a folder"),
        (["render", str(QUICK), "--out", str(file / "sub")], file / "sub", "is a file"),
        (["validate", str(QUICK), "--out", str(file)], file, "not a folder"),
        (["validate", "--suite", "quick", "--out", str(file / "s")], file / "s", "is a file"),
        (["validate", str(QUICK), "--out", str(tmp_path / "run")], tmp_path / "run" / "renders", "not a folder"),
        (["sweep", str(QUICK), "--set", "render.spp=4,8", "--out", str(file)], file, "not a folder"),
        (["calibrate", str(data), "--out", str(tmp_path)], tmp_path, "is a folder"),
        (["calibrate", str(data), "--out", str(tmp_path / "nodir" / "c.json")], tmp_path / "nodir" / "c.json",
         "does not exist"),
        (["detect", str(tmp_path / "det"), "--quiet"], tmp_path / "det" / "detections.json", "is a folder"),
    ]
    for argv, path, problem in cases:
        assert problem in refused(capsys, argv, argv[0], path)
    assert tree(tmp_path) == before


def test_outputs_never_replace_inputs(data, tmp_path, capsys):
    (tmp_path / "truth_link.json").symlink_to(data / "truth.json")
    os.link(data / "detections.json", tmp_path / "det_hard.json")
    scene_dir = tmp_path / "scene_out"
    scene_dir.mkdir()
    shutil.copy(QUICK, scene_dir / "truth.json")  # a scene file where render writes truth.json
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "metrics.json").write_text('{"metrics": {}}')
    before = tree(tmp_path)
    for out in (data / "truth.json", data / "detections.json", data / "view_000.png", tmp_path / "truth_link.json",
                tmp_path / "det_hard.json"):
        assert "is an input" in refused(capsys, ["calibrate", str(data), "--out", str(out)], "calibrate", out)
    assert "is an input" in refused(capsys, ["render", str(scene_dir / "truth.json"), "--out", str(scene_dir)],
                                    "render", scene_dir / "truth.json")
    assert "is an input" in refused(capsys, ["validate", str(QUICK), "--out", str(run_dir), "--baseline",
                                             str(run_dir)], "validate", run_dir / "metrics.json")
    assert tree(tmp_path) == before


def test_empty_output_paths_are_refused(data, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    before = tree(tmp_path)
    for argv in (["render", str(QUICK), "--out", ""], ["validate", str(QUICK), "--out", ""],
                 ["validate", "--suite", "quick", "--out", ""], ["sweep", str(QUICK), "--out", ""],
                 ["calibrate", str(data), "--out", ""]):
        assert "empty path" in refused(capsys, argv, argv[0], "--out")
    assert "empty path" in refused(capsys, ["detect", ""], "detect", "DIR")
    assert tree(tmp_path) == before


def test_calibrate_writes_where_the_checks_allow(data, tmp_path, capsys):
    out = tmp_path / "c.json"
    assert main(["calibrate", str(data), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["status"] == "converged" and len(doc["views"]) == 4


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

        # A job started in the background by a non-interactive shell inherits SIGINT
        # ignored; Ctrl-C in a terminal gets Python's own handler, so the test gives it that.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        calibrate.calibrate_dataset = interrupted_fit
        sys.exit(main(["calibrate", sys.argv[1]]))
    """)
    proc = subprocess.run([sys.executable, "-c", script, str(data)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 130
    assert proc.stderr.strip().splitlines() == ["spherecat calibrate: interrupted"]
    assert not (data / "calib.json").exists()


def _without_root_override() -> list[str]:
    """The command prefix that makes folder permissions bind: root's CAP_DAC_OVERRIDE
    ignores them, so as root the command runs without it (util-linux's setpriv)."""
    return ["setpriv", "--inh-caps=-dac_override", "--bounding-set=-dac_override"] if os.geteuid() == 0 else []


def test_read_only_folders_are_refused_before_any_work(quick, tmp_path):
    """detect and calibrate raised PermissionError, and render failed only after rendering."""
    data = tmp_path / "data"
    data.mkdir()
    write_dataset(data, quick, 0.0, [True] * len(quick.poses))
    locked = tmp_path / "locked"
    locked.mkdir()
    before = tree(tmp_path)
    cases = [(["render", str(QUICK), "--out", str(locked / "r")],
              f"{locked / 'r'}: cannot be created: {locked} is not writable"),
             (["render", str(QUICK), "--out", str(locked)], f"{locked}: folder is not writable"),
             (["validate", str(QUICK), "--out", str(locked)], f"{locked}: folder is not writable"),
             (["detect", str(data), "--quiet"], f"{data}: folder is not writable"),
             (["calibrate", str(data)], f"{data / 'calib.json'}: the folder {data} is not writable")]
    script = textwrap.dedent("""
        import contextlib, io, json, sys
        from spherecat.cli import main
        answers = []
        for argv in json.loads(sys.argv[1]):
            err = io.StringIO()
            with contextlib.redirect_stderr(err):
                answers.append([main(argv), err.getvalue().strip().splitlines()])
        print(json.dumps(answers))
    """)
    for folder in (data, locked):
        folder.chmod(0o555)
    try:
        proc = subprocess.run([*_without_root_override(), sys.executable, "-c", script,
                               json.dumps([argv for argv, _ in cases])], capture_output=True, text=True, timeout=300)
    finally:
        for folder in (data, locked):
            folder.chmod(0o755)
    assert proc.returncode == 0, proc.stderr
    answers = json.loads(proc.stdout.strip().splitlines()[-1])
    assert answers == [[2, [f"spherecat {argv[0]}: {message}"]] for argv, message in cases]
    assert tree(tmp_path) == before


def test_inputs_inside_folders_the_run_writes_are_refused(tmp_path, capsys):
    """A scene in OUT/renders would be overwritten by a render (view_000.png) or deleted
    by --rerender; both are refused before any work."""
    for name, extra in (("view_000.png", []), ("my.toml", ["--rerender"])):
        out = tmp_path / name.replace(".", "_")
        (out / "renders").mkdir(parents=True)
        scene = out / "renders" / name
        shutil.copy(QUICK, scene)
        before = tree(tmp_path)
        err = refused(capsys, ["validate", str(scene), "--out", str(out), "--set", "render.spp=4", "--quiet",
                               *extra], "validate", out / "renders")
        assert "an input of this command" in err and str(scene) in err
        assert tree(tmp_path) == before


def test_calibrate_spares_the_render_records(data, tmp_path, capsys):
    record = data / "view_000.json"
    record.write_text('{"a": "render record"}')
    before = tree(tmp_path)
    assert "is an input" in refused(capsys, ["calibrate", str(data), "--out", str(record)], "calibrate", record)
    assert tree(tmp_path) == before


def test_an_output_file_ending_in_a_separator_is_refused(data, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    before = tree(tmp_path)
    assert "names a folder" in refused(capsys, ["calibrate", str(data), "--out", "newname/"], "calibrate",
                                       "newname/")
    assert tree(tmp_path) == before


def _edit_detections(data: Path, edit) -> Path:
    path = data / "detections.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("edit, field, words", [
    (lambda d: d["views"][1].update(id="view_009"), "views[1].id", "'view_009' is not a view of"),
    (lambda d: d["views"][0].update(found="yes"), "views[0].found", "expected true or false, got 'yes'"),
    (lambda d: (d.update(camera={"width": 640, "height": 480}), d["views"][0]["corners_px"].__setitem__(0, [1e300, 5])),
     "views[0].corners_px[0]", "more than 100 image sizes (640 x 480 px)"),
    (lambda d: d["views"][0]["corners_px"].__setitem__(0, [float("inf"), 5]), "views[0].corners_px[0]",
     "not a finite pixel"),
])
def test_malformed_detections_are_refused_by_file_and_field(data, tmp_path, capsys, edit, field, words):
    path = _edit_detections(data, edit)
    before = tree(tmp_path)
    assert words in refused(capsys, ["calibrate", str(data)], "calibrate", f"{path}: {field}")
    assert tree(tmp_path) == before


def test_not_found_corners_stay_allowed(data, capsys):
    _edit_detections(data, lambda d: (d.update(camera={"width": 640, "height": 480}),
                                      d["views"][0]["corners_px"].__setitem__(0, None)))
    assert main(["calibrate", str(data)]) == 0


def test_a_closed_stdout_exits_141_without_a_traceback(data):
    """``spherecat calibrate DIR | head -1``: the reader is gone before the first line."""
    proc = subprocess.Popen([sys.executable, "-m", "spherecat.cli", "calibrate", str(data)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141, err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
