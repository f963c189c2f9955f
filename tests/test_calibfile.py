"""calib.json as a self-contained calibration (issue 11, item 5): what it holds, the
round trip through :func:`spherecat.load_calibration`, and its contract checks.

The data: the quick scene's true corners plus 0.1 px noise, one corner moved by 10 px
(an outlier the fit must reject and the file must list), calibrated from a perturbed
start.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import spherecat as sc
from spherecat.calib import calibrate as cal
from spherecat.calib.calibfile import SCHEMA, write_calibration
from spherecat.render.synthetic import synthetic_observations
from spherecat.scene.scenefile import load_scene

QUICK = Path(__file__).resolve().parents[1] / "scenes" / "quick.toml"
MOVED = ("view_001", 7, 10.0)  # (view, corner, px moved along x)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    scene = load_scene(QUICK)
    obs = synthetic_observations(scene.rig, scene.board, scene.poses, sigma_px=0.02, seed=3)
    view = [o[0] for o in obs].index(MOVED[0])
    obs[view][1][MOVED[1], 0] += MOVED[2]
    result = cal.calibrate(scene.rig.with_mirror(cal.perturbed_mirror(scene.mirror, 1)), scene.board, obs)
    path = write_calibration(result, tmp_path_factory.mktemp("calib") / "calib.json")
    return scene, obs, result, path


def test_round_trip_reproduces_the_stored_residuals(fitted):
    """Every stored corner: detected - stored residual equals the corner projected afresh
    with the loaded rig and pose, to 1e-9 px; the stored distances equal the fit's own
    (computed by the bundle adjustment's residual function, a separate code path)."""
    scene, obs, result, path = fitted
    c = sc.load_calibration(path)
    assert result.status == "converged"
    fit_dist = dict(result.residuals_px)
    n = 0
    for view_id, px, mask in obs:
        corners = c.corners[view_id]
        assert np.array_equal(corners.index, np.flatnonzero(mask))  # every detected corner is there
        fresh = c.rig.project(c.poses[view_id].transform(c.board.points[corners.index]))
        assert np.all(np.asarray(fresh.status) == sc.Status.VISIBLE)
        assert np.max(np.abs(corners.detected_px - corners.residual_px - fresh.pixels)) < 1e-9
        assert np.array_equal(corners.detected_px, px[corners.index])
        inl = ~corners.outlier
        np.testing.assert_allclose(np.hypot(*corners.residual_px[inl].T), fit_dist[view_id][corners.index[inl]],
                                   rtol=0, atol=1e-9)
        n += corners.index.size
    assert n == scene.board.n * len(obs)


def test_file_holds_camera_board_mirror_covariance_and_outliers(fitted):
    scene, obs, result, path = fitted
    c = sc.load_calibration(path)
    doc = json.loads(path.read_text())
    assert doc["schema"] == SCHEMA and doc["spherecat_version"] == sc.__version__ == c.version
    np.testing.assert_array_equal(c.rig.camera.K, scene.camera.K)
    np.testing.assert_array_equal(c.rig.camera.dist, scene.camera.dist)
    assert c.rig.camera.size == scene.camera.size and doc["camera"]["refined"] == []
    assert (c.board.cols, c.board.rows, c.board.square, c.board.border) == \
        (scene.board.cols, scene.board.rows, scene.board.square, scene.board.border)
    np.testing.assert_array_equal(c.rig.mirror.params, result.mirror.params)
    np.testing.assert_array_equal(c.mirror_std.center, result.std.center)
    assert c.mirror_std.radius == result.std.radius
    assert c.names == tuple(result.names) and len(c.names) == 4 + 6 * len(obs)
    np.testing.assert_array_equal(c.covariance, result.covariance)
    np.testing.assert_array_equal(np.sqrt(np.diag(c.covariance))[:4], np.r_[c.mirror_std.center, c.mirror_std.radius])
    for view_id, std in result.pose_std:
        np.testing.assert_array_equal(c.pose_std[view_id], std)
    # the moved corner is the one outlier, flagged in its view's corners too
    assert [(v, k) for v, k, _ in c.outliers] == [MOVED[:2]]
    flagged = [(v, int(k)) for v, cr in c.corners.items() for k in cr.index[cr.outlier]]
    assert flagged == [MOVED[:2]]
    assert abs(np.hypot(*c.corners[MOVED[0]].residual_px[c.corners[MOVED[0]].index == MOVED[1]][0]) - MOVED[2]) < 1.0


def _broken(path: Path, tmp_path: Path, edit) -> Path:
    doc = json.loads(path.read_text())
    edit(doc)
    out = tmp_path / "broken.json"
    out.write_text(json.dumps(doc))
    return out


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["mirror"].update(radius="50"), "mirror.radius"),
    (lambda d: d["mirror"].update(radius=True), "mirror.radius"),
    (lambda d: d["camera"].update(K=[[1, 0], [0, 1]]), "camera.K"),
    (lambda d: d["camera"].update(width=640.0), "camera.width"),
    (lambda d: d["camera"].update(dist=[0.1] * 12), "camera"),
    (lambda d: d["board"].pop("cols"), "board.cols"),
    (lambda d: d["board"].update(square=-1.0), "board"),
    (lambda d: d.pop("schema"), "schema"),
    (lambda d: d.update(mirror=None), "mirror"),
    (lambda d: d["views"].append(d["views"][0]), "views"),
    (lambda d: d["views"][1]["corners"].update(index=[0, 0]), "views[1].corners.index"),
    (lambda d: d["views"][0]["corners"]["detected_px"].pop(), "views[0].corners.detected_px"),
    (lambda d: d["covariance"]["names"].pop(), "covariance.names"),
    (lambda d: d["outliers"].append(["view_000", 3]), "outliers[1]"),
    (lambda d: d.update(success="yes"), "success"),
])
def test_malformed_file_names_the_file_and_the_field(fitted, tmp_path, edit, field):
    bad = _broken(fitted[3], tmp_path, edit)
    with pytest.raises(ValueError) as err:
        sc.load_calibration(bad)
    assert str(err.value).startswith(f"{bad}: {field}"), str(err.value)


def test_unreadable_file_names_it(tmp_path):
    bad = tmp_path / "calib.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=f"^{bad}: "):
        sc.load_calibration(tmp_path)
