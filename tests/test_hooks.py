"""Plug-in hooks: resolution by entry point, module and file; result normalisation; and
the worked example: the paper-literal projector, which the suite must catch accepting
hidden and inside-the-mirror points as visible."""

from pathlib import Path

import numpy as np
import pytest

import spherecat as sc
from spherecat.verify import hooks
from spherecat.verify.thresholds import check_limits, load_thresholds
from spherecat.verify.validate import Options, model_checks

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "paper_literal.py"

MODULE = '''
import numpy as np

def shifted(rig, points):
    """The default FP moved by one pixel in u."""
    p = rig.project(points)
    return p.pixels + np.array([1.0, 0.0]), p.valid

CALLS = []


def calibrate(dataset_dir, init_center=None, init_radius=None, seed=0):
    CALLS.append((dataset_dir, init_center, init_radius, seed))
    return {"mirror": None, "poses": [], "std": {"center": [0, 0, 0], "radius": 0.0}, "covariance": [[0.0]],
            "success": False, "status": "diverged", "message": "a stub"}

NOT_CALLABLE = 3
'''


@pytest.fixture
def rig():
    cam = sc.Camera([[1300.0, 0, 319.5], [0, 1300.0, 239.5], [0, 0, 1]], size=(640, 480))
    return sc.Rig(cam, sc.SphericalMirror((-1.9, -8.6, 284.3), 50.0))


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """A module ``myhooks`` on sys.path, and an installed distribution (a .dist-info
    folder) that registers its functions as entry points."""
    (tmp_path / "myhooks.py").write_text(MODULE)
    info = tmp_path / "myhooks_dist-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: myhooks-dist\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(
        "[spherecat.projectors]\nshift-one = myhooks:shifted\n\n"
        "[spherecat.calibrators]\nmine = myhooks:calibrate\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def _visible_points(rig, n=50, seed=0):
    rng = np.random.default_rng(seed)
    rays = rig.backproject(rng.uniform([0, 0], [639, 479], (4 * n, 2)))
    keep = np.flatnonzero(rays.valid)[:n]
    return rays.origin[keep] + 300.0 * rays.direction[keep]


def test_entry_point_module_and_file_resolve_to_the_same_function(plugin, rig):
    pts = _visible_points(rig)
    expected = rig.project(pts).pixels + [1.0, 0.0]
    for name in ("shift-one", "myhooks:shifted", f"{plugin / 'myhooks.py'}:shifted"):
        proj = hooks.projector(name)
        assert proj.name == name
        px, valid = proj(rig, pts)
        assert valid.all()
        np.testing.assert_array_equal(px, expected)
    assert "shift-one" in hooks.available(hooks.PROJECTORS)
    cal = hooks.calibrator("mine")
    out = cal("DIR", seed=5)
    import myhooks

    assert myhooks.CALLS[-1] == ("DIR", None, None, 5)
    assert isinstance(out, hooks.CalibrationOutput) and out.status == "diverged" and out.mirror is None


def test_default_hooks_are_spherecat_own(rig):
    pts = _visible_points(rig)
    px, valid = hooks.projector()(rig, pts)
    np.testing.assert_array_equal(px, rig.project(pts).pixels)
    assert hooks.projector().name == "default" and hooks.calibrator(None).name == "default"


def test_unknown_or_broken_hooks_raise_clear_errors(plugin):
    with pytest.raises(ValueError, match="not a registered projector.*available: default"):
        hooks.projector("nonesuch")
    with pytest.raises(ValueError, match="cannot import module 'no_such_module'"):
        hooks.projector("no_such_module:f")
    with pytest.raises(ValueError, match="has no attribute 'missing'"):
        hooks.projector("myhooks:missing")
    with pytest.raises(ValueError, match="not callable"):
        hooks.calibrator("myhooks:NOT_CALLABLE")
    with pytest.raises(ValueError, match="no such file"):
        hooks.projector(f"{plugin / 'absent.py'}:f")


def test_projector_results_are_normalised_and_checked(rig):
    pts = _visible_points(rig, 10)

    class Result:
        def __init__(self, pixels, valid):
            self.pixels, self.valid = pixels, valid

    def as_object(rig, points):
        p = rig.project(points)
        return Result(p.pixels, np.arange(len(points)) % 2 == 0)

    px, valid = hooks.Projector("obj", as_object)(rig, pts)
    assert valid.tolist() == [True, False] * 5
    assert np.isnan(px[~valid]).all() and np.isfinite(px[valid]).all()
    with pytest.raises(ValueError, match="projector 'bad'.*expected"):
        hooks.Projector("bad", lambda rig, points: (np.zeros((3, 2)), np.ones(3, bool)))(rig, pts)
    with pytest.raises(hooks.HookError, match="projector 'none': returned NoneType"):
        hooks.Projector("none", lambda rig, points: None)(rig, pts)
    with pytest.raises(hooks.HookError, match="numeric arrays"):
        hooks.Projector("text", lambda rig, points: ("a", "b"))(rig, pts)


def test_hook_signatures_are_checked_when_resolved():
    with pytest.raises(hooks.HookError, match=r"projector 'math:sqrt': cannot be called as project\(rig, points\)"):
        hooks.projector("math:sqrt")
    with pytest.raises(hooks.HookError, match="calibrator 'builtins:print': cannot be called as calibrate"):
        hooks.calibrator("builtins:print")
    with pytest.raises(hooks.HookError, match="calibrator 'builtins:len'"):
        hooks.calibrator("builtins:len")


GOOD = {"mirror": sc.SphericalMirror((0.0, 0.0, 300.0), 50.0), "poses": [("v0", {"rvec": [0, 0, 0.1], "tvec": [0, 0, 9]})],
        "std": {"center": [0.1, 0.1, 0.2], "radius": 0.05}, "covariance": np.eye(10), "success": True,
        "status": "converged", "message": "ok"}


@pytest.mark.parametrize("change, words", [
    ({"covariance": None}, "has no covariance"),
    ({"mirror": (0, 0, 300, 50)}, "result.mirror: expected a spherecat.SphericalMirror"),
    ({"poses": [("v0", {"rvec": [0, 0], "tvec": [0, 0, 9]})]}, "result.poses['v0']: expected rvec (3,)"),
    ({"poses": [("v0", {"rvec": [0, 0, 0], "tvec": [0, 0, 9]})] * 2}, "view 'v0' given twice"),
    ({"std": {"center": [0.1, 0.1], "radius": 0.05}}, "result.std.center: expected shape (3,)"),
    ({"std": {"center": [0.1, 0.1, 0.1], "radius": "small"}}, "result.std.radius: expected a number"),
    ({"covariance": np.eye(3)}, "n >= 4"),
    ({"success": "yes"}, "result.success: expected bool"),
    ({"nfev": float("inf")}, "result.nfev: expected an integer >= 0"),
    ({"nfev": float("nan")}, "result.nfev: expected an integer >= 0"),
    ({"nfev": 2.7}, "result.nfev: expected an integer >= 0"),
    ({"n_points": -3}, "result.n_points: expected an integer >= 0"),
    ({"rig": "abc"}, "result.rig: expected a spherecat.Rig or None, got str"),
    ({"std": {"center": [0.1, 0.1, 0.2], "radius": -1.0}}, "result.std.radius: expected values >= 0"),
    ({"std": {"center": [0.1, np.nan, 0.2], "radius": 0.05}}, "result.std.center: expected values >= 0 (not NaN)"),
    ({"covariance": np.full((4, 4), np.nan)}, "result.covariance: all NaN for a successful fit"),
    ({"rms_px": -5.0}, "result.rms_px: expected values >= 0"),
])
def test_calibrator_results_are_checked_against_the_contract(change, words):
    result = {k: v for k, v in {**GOOD, **change}.items() if v is not None}
    with pytest.raises(hooks.HookError) as info:
        hooks.check_calibration(result, "mine")
    assert str(info.value).startswith("calibrator 'mine': result") and words in str(info.value)


def test_poses_of_views_the_truth_lacks_are_refused():
    with pytest.raises(hooks.HookError, match=r"result.poses: 'v0' is not a view of the data set's truth.json"):
        hooks.check_calibration(GOOD, "mine", view_ids={"v1", "v2"})
    assert set(hooks.check_calibration(GOOD, "mine", view_ids={"v0", "v1"}).poses) == {"v0"}


def test_a_failed_fit_may_leave_its_spread_unknown():
    failed = {**GOOD, "mirror": None, "success": False, "std": {"center": [np.nan] * 3, "radius": np.nan},
              "covariance": np.zeros((0, 0))}
    assert np.isnan(hooks.check_calibration(failed, "mine").std_radius)


def test_errors_inside_plug_ins_become_one_line_hook_errors(tmp_path, rig, monkeypatch):
    (tmp_path / "bad.py").write_text("def f(:\n")
    (tmp_path / "badmodule_hooks.py").write_text("def f(:\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(hooks.HookError, match=r"cannot import module 'badmodule_hooks' \(SyntaxError"):
        hooks.projector("badmodule_hooks:f")
    (tmp_path / "pj.py").write_text('def boom(rig, points):\n    raise RuntimeError("boom")\n\n'
                                    'def cal(dataset_dir, init_center=None, init_radius=None, seed=0):\n'
                                    '    return 1 / 0\n')
    with pytest.raises(hooks.HookError, match=r"projector '.*bad.py:f': cannot load .*SyntaxError"):
        hooks.projector(f"{tmp_path / 'bad.py'}:f")
    boom = hooks.projector(f"{tmp_path / 'pj.py'}:boom")
    with pytest.raises(hooks.HookError, match=r"^projector '.*pj.py:boom' raised RuntimeError: boom$"):
        boom(rig, np.zeros((1, 3)))
    with pytest.raises(hooks.HookError, match=r"calibrator '.*pj.py:cal' raised ZeroDivisionError"):
        hooks.calibrator(f"{tmp_path / 'pj.py'}:cal")(tmp_path)


def test_a_documented_result_as_attributes_or_mapping_gives_one_output():
    from types import SimpleNamespace

    a = hooks.check_calibration(GOOD, "m")
    b = hooks.check_calibration(SimpleNamespace(**{**GOOD, "std": SimpleNamespace(**GOOD["std"])}), "a")
    assert a.covariance.shape == (4, 4) and a.n_views == 1 and b.n_views == 1
    np.testing.assert_array_equal(a.poses["v0"].tvec, b.poses["v0"].tvec)
    assert a.std_radius == b.std_radius == 0.05 and np.isnan(a.rms_px)


def test_paper_literal_agrees_on_visible_points(rig):
    literal = hooks.projector(f"{EXAMPLE}:project")
    pts = _visible_points(rig, 200, seed=3)
    px, valid = literal(rig, pts)
    assert valid.all()
    np.testing.assert_allclose(px, rig.project(pts).pixels, atol=1e-8)


def test_suite_catches_the_paper_literal_projector(rig):
    """The paper's "smallest positive lambda" rule returns a pixel for points hidden
    behind the mirror and inside it; the model checks count them, and the threshold
    on model.visibility.false_visible fails, while spherecat's own projector passes."""
    opts = Options(reference_sample=20, jacobian_sample=10, visibility_sample=300)
    limits = load_thresholds().for_scene("quick")
    literal = model_checks(rig, hooks.projector(f"{EXAMPLE}:project"), opts, seed=1)
    own = model_checks(rig, hooks.projector(), opts, seed=1)
    assert literal["visibility"]["hidden_accepted"] == 300
    assert literal["visibility"]["inside_accepted"] == 300
    assert own["visibility"]["false_visible"] == 0
    assert literal["reference"]["disagree"] > 0 and own["reference"]["disagree"] == 0

    def failed(mc):
        flat = {f"model.{g}.{k}": v for g, d in mc.items() for k, v in d.items()}
        model_limits = {k: v for k, v in limits.items() if k.startswith("model.") and "truth_fp" not in k}
        return {c.metric for c in check_limits(flat, model_limits) if c.failed}

    assert failed(literal) == {"model.visibility.false_visible", "model.reference.disagree"}
    assert failed(own) == set()
