"""``spherecat validate``: the threshold logic on constructed metrics
(spherecat.verify.thresholds), the suite and thresholds files (spherecat.verify.suite), the command
line's errors, and, once, the quick suite end to end (the CI check of the whole chain:
render, detect, calibrate, compare, report)."""

import argparse
import json
import math
import os
import shutil
import time
from pathlib import Path

import pytest

from spherecat.verify import validate
from spherecat.verify.suite import Options, load_suite
from spherecat.verify.thresholds import Limit, check_limits, checks_table, load_thresholds, merge_limits, parse_limits

REPO = Path(__file__).resolve().parent.parent


def _status(checks):
    return {c.metric: c.status for c in checks}


def test_limits_pass_fail_missing_and_optional():
    limits = {"a": Limit(max=1.0), "b": Limit(min=2.0), "c": Limit(0.0, 1.0), "gone": Limit(max=1.0),
              "opt": Limit(max=1.0, optional=True), "nan": Limit(max=1.0), "edge": Limit(max=1.0)}
    metrics = {"a": 1.5, "b": 1.0, "c": 0.5, "nan": math.nan, "edge": 1.0}
    st = _status(check_limits(metrics, limits))
    assert st == {"a": "FAIL", "b": "FAIL", "c": "ok", "gone": "MISSING", "opt": "skipped", "nan": "FAIL",
                  "edge": "ok"}
    failed = [c.metric for c in check_limits(metrics, limits) if c.failed]
    assert failed == ["a", "b", "gone", "nan"]
    text = checks_table(check_limits(metrics, limits), only_failed=True)
    assert "| a | 1.5 | <= 1 | FAIL |" in text and "| c |" not in text
    # an optional metric that is present is checked like any other
    assert _status(check_limits({"opt": 3.0}, {"opt": Limit(max=1.0, optional=True)})) == {"opt": "FAIL"}


def test_later_layers_win_and_empty_tables_remove_limits():
    base = parse_limits({"a": {"max": 1}, "b": {"max": 1}, "c": {"min": 0}}, "base")
    scene = parse_limits({"a": {"max": 5}, "b": {}}, "scene")
    run = parse_limits({"c": {"min": 3}}, "run")
    merged = merge_limits(base, scene, run)
    assert merged == {"a": Limit(max=5), "c": Limit(min=3)}


@pytest.mark.parametrize("entry, word", [
    ({"maximum": 1}, "unknown keys"), ({"max": "x"}, "finite number"), ({"max": True}, "finite number"),
    ({"min": 2, "max": 1}, "min 2 > max 1"), ({"max": 1, "optional": 1}, "optional"),
])
def test_bad_limit_entries_name_file_and_metric(entry, word):
    with pytest.raises(ValueError, match=word) as info:
        parse_limits({"calib.x": entry}, "validation/thresholds.toml: limits")
    assert "thresholds.toml: limits: 'calib.x'" in str(info.value)


def test_thresholds_file_and_suites_parse():
    th = load_thresholds()
    # A scene's own table overrides [limits]; other scenes keep the default.
    default = th.for_scene("offaxis")["calib.radius.abs_err_mm"]
    assert th.for_scene("paper")["calib.radius.abs_err_mm"].max < default.max
    assert th.for_scene("quick")["calib.radius.abs_err_mm"].max > default.max
    for name in ("quick", "paper", "stress"):
        suite = load_suite(name)
        assert suite.name == name and suite.runs
        for run in suite.runs:
            assert run.scene.is_file()
    assert [r.name for r in load_suite("stress").runs] == ["offaxis", "far_small", "paper_noisy"]


def test_suite_file_errors(tmp_path):
    with pytest.raises(ValueError, match="no such suite.*quick"):
        load_suite("nonesuch")
    bad = {
        "typo.toml": ('name = "x"\n[[runs]]\nscene = "a.toml"\n', "unknown keys"),
        "noscene.toml": ('[[run]]\nname = "a"\n', "scene: missing"),
        "absent.toml": ('[[run]]\nscene = "absent_scene.toml"\n', "no such file"),
        "twice.toml": (f'[[run]]\nscene = "{REPO}/scenes/quick.toml"\n[[run]]\nscene = "{REPO}/scenes/quick.toml"\n',
                       "used twice"),
        "options.toml": (f'[options]\ntable1 = true\nbenchmark = "full"\n[[run]]\nscene = "{REPO}/scenes/quick.toml"\n',
                         "options.benchmark"),
        "norun.toml": ('name = "x"\n', "at least one"),
    }
    (tmp_path / "thresholds.toml").write_text("[limits]\n")
    for fname, (text, word) in bad.items():
        (tmp_path / fname).write_text(text)
        with pytest.raises(ValueError, match=word) as info:
            load_suite(str(tmp_path / fname))
        assert fname in str(info.value)


def _args(argv):
    parser = argparse.ArgumentParser()
    validate.add_arguments(parser)
    return parser.parse_args(argv)


def test_command_line_bad_input_exits_2_and_names_the_problem(tmp_path, capsys):
    bad_scene = tmp_path / "bad.toml"
    bad_scene.write_text('name = "bad"\nseed = 1\n[camera]\nwidth = "wide"\n')
    assert validate.run(_args([str(bad_scene), "--out", str(tmp_path / "o")])) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "camera" in err
    assert not (tmp_path / "o" / "renders").exists()
    assert validate.run(_args(["--suite", "quick", str(bad_scene)])) == 2
    assert "not both" in capsys.readouterr().err
    assert validate.run(_args(["--suite", "quick", "--projector", "nonesuch", "--out", str(tmp_path / "p")])) == 2
    assert "nonesuch" in capsys.readouterr().err
    assert validate.run(_args(["--suite", "quick", "--baseline", str(tmp_path / "none"), "--out", str(tmp_path)])) == 2
    assert "baseline" in capsys.readouterr().err


def test_default_scene_is_found_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scene = validate.default_scene()
    assert scene.is_absolute() and scene == REPO / "scenes" / "paper.toml" and scene.is_file()
    monkeypatch.setattr(validate, "DEFAULT_SCENE", tmp_path / "scenes" / "paper.toml")
    with pytest.raises(ValueError, match="pass a scene file"):
        validate.default_scene()


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """The quick suite, end to end, through the command line (exit status included)."""
    out = tmp_path_factory.mktemp("quick")
    t0 = time.perf_counter()
    rc = validate.run(_args(["--suite", "quick", "--out", str(out), "--quiet"]))
    return out, rc, time.perf_counter() - t0


def test_quick_suite_passes_end_to_end(quick_run):
    out, rc, elapsed = quick_run
    run_dir = out / "quick"
    doc = json.loads((run_dir / "metrics.json").read_text())
    failed = [c for c in doc["checks"] if c["status"] in ("FAIL", "MISSING")]
    assert rc == 0, failed
    assert doc["passed"] and json.loads((out / "suite.json").read_text())["passed"]
    assert elapsed < 120, f"the quick suite must finish within 2 minutes, took {elapsed:.0f} s"
    for name in ("report.md", "report.html", "calib.json", "figures/views.png", "figures/residuals.png",
                 "figures/rig.png", "figures/throughput.png", "renders/truth.json", "renders/detections.json"):
        assert (run_dir / name).is_file(), name
    # every guarded metric name is one the chain produces (no typos in thresholds.toml)
    th = load_thresholds()
    produced = set(doc["metrics"])
    named = set(th.limits) | set(th.tolerances) | {m for s in th.scenes.values() for m in s}
    optional = {m for m, lim in th.limits.items() if lim is not None and lim.optional}
    assert named - optional <= produced, named - optional - produced
    # the comparison is against the ground truth: the true mirror is the scene's
    assert doc["truth"]["mirror"]["radius"] == 50.0
    assert abs(doc["metrics"]["calib.radius.err_mm"]) == pytest.approx(
        abs(doc["calibration"]["mirror"]["radius"] - 50.0))


def test_regression_against_the_run_itself_and_a_better_baseline(quick_run, tmp_path, capsys):
    """The same renders compared with their own metrics pass; a baseline whose
    reprojection error was much lower makes the run fail with a regression table."""
    out, _, _ = quick_run
    run_dir = out / "quick"
    doc = json.loads((run_dir / "metrics.json").read_text())
    reproj = doc["metrics"]["calib.reproj.mean_px"]
    better = dict(doc, metrics=dict(doc["metrics"], **{"calib.reproj.mean_px": reproj / 10}))
    (tmp_path / "better.json").write_text(json.dumps(better))
    opts = Options(reference_sample=10, jacobian_sample=10, visibility_sample=100, table1=False,
                            central=False, benchmark="none")
    th = load_thresholds()
    shutil.copytree(run_dir / "renders", tmp_path / "same" / "renders")
    same = validate.validate_scene(REPO / "scenes" / "quick.toml", tmp_path / "same", options=opts,
                                   baseline=run_dir / "metrics.json", progress=False, limits={},
                                   tolerances=th.tolerances)
    assert same.passed and not any(r.failed for r in same.regression)
    shutil.copytree(run_dir / "renders", tmp_path / "again" / "renders")  # reused: same scene, same hashes
    worse = validate.validate_scene(REPO / "scenes" / "quick.toml", tmp_path / "again", options=opts,
                                    baseline=tmp_path / "better.json", progress=False, limits={},
                                    tolerances=th.tolerances)
    assert not worse.passed
    assert [r.metric for r in worse.regression if r.failed] == ["calib.reproj.mean_px"]
    md = (tmp_path / "again" / "report.md").read_text()
    assert "Regression against the baseline" in md and "worse" in md


def test_suite_catches_the_paper_literal_projector_end_to_end(quick_run, capsys):
    out, _, _ = quick_run
    rc = validate.run(_args(["--suite", "quick", "--out", str(out), "--quiet", "--projector",
                             f"{REPO / 'examples' / 'paper_literal.py'}:project"]))
    assert rc == 1
    err = capsys.readouterr().err
    assert "model.visibility.false_visible" in err and "FAIL" in err
    doc = json.loads((out / "quick" / "metrics.json").read_text())
    assert doc["projector"].endswith("paper_literal.py:project")
    assert doc["metrics"]["model.visibility.false_visible"] > 0
    assert os.path.getsize(out / "quick" / "report.html") > 10_000


FAILING_CALIBRATOR = '''
import dataclasses
from spherecat.calib.calibrate import calibrate_dataset

def calibrate(dataset_dir, init_center=None, init_radius=None, seed=0):
    """spherecat's calibration, reported as diverged, without a mirror."""
    res = calibrate_dataset(dataset_dir, init_center=init_center, init_radius=init_radius, seed=seed)
    return dataclasses.replace(res, mirror=None, poses=[], success=False, status="diverged", message="gave up")
'''


def test_a_failed_calibration_is_a_failed_check_not_a_crash(quick_run, tmp_path, capsys):
    out, _, _ = quick_run
    (tmp_path / "failing.py").write_text(FAILING_CALIBRATOR)
    shutil.copytree(out / "quick" / "renders", tmp_path / "run" / "renders")
    opts = Options(reference_sample=10, jacobian_sample=10, visibility_sample=100, table1=False,
                            benchmark="none")
    res = validate.validate_scene(REPO / "scenes" / "quick.toml", tmp_path / "run", options=opts, progress=False,
                                  calibrator=f"{tmp_path / 'failing.py'}:calibrate")
    assert not res.passed
    failed = {c.metric: c.status for c in res.checks if c.failed}
    assert failed["calib.success"] == "FAIL" and failed["calib.radius.abs_err_mm"] == "FAIL"
    doc = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert doc["calibration"]["status"] == "diverged" and doc["central"]["message"].startswith("not run")
    assert (tmp_path / "run" / "report.html").is_file()


def test_compare_measures_constructed_errors():
    """Detections offset by a known amount, a calibration off by known mirror and pose
    errors: compare() must report exactly those errors."""
    from types import SimpleNamespace

    import numpy as np
    from scipy.spatial.transform import Rotation

    import spherecat as sc
    from spherecat.verify import hooks
    from spherecat.scene.scenefile import load_scene
    from spherecat.render.truth import Truth, view_truth
    from spherecat.model.poses import Pose

    scene = load_scene(REPO / "scenes" / "quick.toml")
    views = tuple(view_truth(scene.rig, scene.board, p, i) for i, p in enumerate(scene.poses))
    truth = Truth(scene.name, None, scene.camera, scene.mirror, scene.board, views, {})
    # detections: the true corners moved by (0.03, -0.04) px (0.05 px), view 1 not found
    shift = np.array([0.03, -0.04])
    detections = {v.id: (v.corners_px + shift, True, "") for v in views}
    detections[views[1].id] = (None, False, "board not found")
    # calibration: centre off by (0, 0, 1.2) mm, radius by -0.5 mm; poses turned by 0.2 deg
    # about their own x axis and moved by (0.3, 0, 0.4) mm (0.5 mm)
    mirror = sc.SphericalMirror(scene.mirror.center + [0.0, 0.0, 1.2], scene.mirror.radius - 0.5)
    turn = Rotation.from_euler("x", 0.2, degrees=True)
    poses = [(v.id, Pose((Rotation.from_rotvec(v.rvec.copy()) * turn).as_rotvec(), v.tvec + [0.3, 0.0, 0.4]))
             for v in views]
    std = SimpleNamespace(center=np.array([0.1, 0.1, 0.6]), radius=0.25)
    calib = SimpleNamespace(mirror=mirror, poses=poses, std=std, covariance=np.diag([0.1, 0.1, 0.6, 0.25]) ** 2,
                            success=True, status="converged", message="", rms_px=0.0, time_s=0.0, nfev=1,
                            n_points=0)
    cmp = validate.compare(truth, detections, calib, hooks.projector())
    m = cmp.metrics
    assert m["detect.views_found"] == len(views) - 1 and m["detect.views_missing"] == 1
    assert m["detect.corner_err.mean_px"] == pytest.approx(0.05, abs=1e-12)
    assert m["detect.corner_err.max_px"] == pytest.approx(0.05, abs=1e-12)
    assert m["calib.radius.err_mm"] == pytest.approx(-0.5) and m["calib.radius.err_sigma"] == pytest.approx(2.0)
    assert m["calib.center.err_mm"] == pytest.approx(1.2) and m["calib.center.err_sigma_max"] == pytest.approx(2.0)
    assert m["calib.mirror.mahalanobis"] == pytest.approx(np.sqrt(2.0**2 + 2.0**2))
    assert m["pose.rot_err.max_deg"] == pytest.approx(0.2) and m["pose.rot_err.mean_deg"] == pytest.approx(0.2)
    assert m["pose.trans_err.max_mm"] == pytest.approx(0.5)
    # the re-projection through the wrong mirror and poses is off from the detections
    assert m["calib.reproj.mean_px"] > 0.05 and len(cmp.residuals) == (len(views) - 1) * scene.board.n
    assert m["model.truth_fp.max_px"] == 0.0 and m["model.truth_fp.disagree"] == 0
    assert [r["found"] for r in cmp.views] == [True, False] + [True] * (len(views) - 2)
