"""Mirror calibration on synthetic detections: the true corners (the model's FP of the
scenes' posed boards) plus Gaussian noise of known sigma, against the ground truth."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

import spherecat as sc
from numdiff import central_difference
from spherecat.calib import calibrate as cal
from spherecat.calib.detect import FORMAT as DETECTIONS_FORMAT
from spherecat.scene.scenefile import load_scene
from spherecat.render.synthetic import synthetic_observations
from spherecat.render.truth import view_truth, write_truth

SCENES_DIR = Path(__file__).resolve().parents[1] / "scenes"
SCENES = sorted(SCENES_DIR.glob("*.toml"))


@pytest.fixture(scope="module")
def paper():
    return load_scene(SCENES_DIR / "paper.toml")


@pytest.fixture(scope="module")
def quick():
    return load_scene(SCENES_DIR / "quick.toml")


def start_rig(scene, seed):
    return scene.rig.with_mirror(cal.perturbed_mirror(scene.mirror, seed))


def test_perturbed_start_stays_in_its_box(paper):
    for seed in range(20):
        m = cal.perturbed_mirror(paper.mirror, seed)
        assert np.all(np.abs(m.center - paper.mirror.center) <= 10.0)
        assert abs(m.radius / paper.mirror.radius - 1) <= 0.01
    assert not np.allclose(cal.perturbed_mirror(paper.mirror, 1).center, cal.perturbed_mirror(paper.mirror, 2).center)


def test_noise_free_detections_recover_the_truth(paper):
    obs = synthetic_observations(paper.rig, paper.board, paper.poses)
    res = cal.calibrate(start_rig(paper, 3), paper.board, obs)
    assert res.status == "converged" and res.success, res.message
    assert abs(res.mirror.radius - paper.mirror.radius) < 1e-6
    np.testing.assert_allclose(res.mirror.center, paper.mirror.center, atol=1e-5)
    for (view_id, pose), true in zip(res.poses, paper.poses):
        np.testing.assert_allclose(pose.R, true.R, atol=1e-9)
        np.testing.assert_allclose(pose.tvec, true.tvec, atol=1e-5)
    assert res.max_px < 1e-6
    assert res.n_views == 15 and res.n_points == 15 * 48 and res.n_params == 94
    assert res.n_invalid == 0 and not res.skipped


def test_intrinsics_refinement_recovers_perturbed_intrinsics():
    scene = load_scene(SCENES_DIR / "offaxis.toml")  # distorted, off-axis mirror
    obs = synthetic_observations(scene.rig, scene.board, scene.poses)
    vec = scene.camera.intrinsics.copy()
    vec[:4] += [2.0, -1.5, 1.0, -0.5]
    rig0 = sc.Rig(sc.Camera.from_intrinsics(vec, scene.camera.size), cal.perturbed_mirror(scene.mirror, 1))
    res = cal.calibrate(rig0, scene.board, obs, refine_intrinsics=("fx", "fy", "cx", "cy"))
    assert res.success, res.message
    np.testing.assert_allclose(res.intrinsics, scene.camera.intrinsics, atol=1e-6)
    assert abs(res.mirror.radius - scene.mirror.radius) < 1e-6
    assert res.refined_intrinsics == ("fx", "fy", "cx", "cy")
    assert res.names[-4:] == ["fx", "fy", "cx", "cy"]
    assert np.isnan(res.intrinsics_std[4:]).all()


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_converges_from_perturbed_starts_on_every_scene(path):
    scene = load_scene(path)
    sigma = 0.05
    obs = synthetic_observations(scene.rig, scene.board, scene.poses, sigma_px=sigma, seed=11)
    optima = []
    for seed in (0, 1):
        res = cal.calibrate(start_rig(scene, seed), scene.board, obs)
        assert res.status == "converged", res.message
        err = np.r_[res.mirror.center - scene.mirror.center, res.mirror.radius - scene.mirror.radius]
        assert np.all(np.abs(err) < 4 * np.r_[res.std.center, res.std.radius])
        assert res.sigma_px == pytest.approx(sigma, rel=0.15)
        optima.append(res.mirror.params)
    # The same data from two starts: one optimum, far inside its uncertainty.
    np.testing.assert_allclose(optima[0], optima[1], atol=1e-3 * res.std.radius + 1e-6)


def test_reported_sigma_is_consistent_with_the_errors(quick):
    """Over 30 noise seeds the mirror errors follow the reported covariance, and the
    delta-method corr(r, |c|) and std(|c|) match their sample values."""
    sigma, seeds = 0.05, range(30)
    d2, z, radius, distance, corr, std_distance = [], [], [], [], [], []
    for seed in seeds:
        obs = synthetic_observations(quick.rig, quick.board, quick.poses, sigma_px=sigma, seed=1000 + seed)
        res = cal.calibrate(start_rig(quick, seed), quick.board, obs)
        assert res.success, res.message
        err = res.mirror.params - quick.mirror.params
        cov = res.covariance[:4, :4]
        d2.append(err @ np.linalg.solve(cov, err))
        z.append(err / np.sqrt(np.diag(cov)))
        radius.append(res.mirror.radius)
        distance.append(np.linalg.norm(res.mirror.center))
        corr.append(res.correlation_radius_center_distance)
        std_distance.append(res.derived["center_distance"][1])
    z = np.asarray(z)
    assert np.all(np.abs(z) < 3.5)
    assert np.mean(np.abs(z) < 3) >= 0.97
    # Mahalanobis distances of the 4 mirror errors ~ chi2(4); normalised errors ~ N(0, 1).
    assert stats.kstest(d2, "chi2", args=(4,)).pvalue > 0.01
    assert stats.kstest(z.ravel(), "norm").pvalue > 0.01
    assert 0.7 < np.sqrt(np.mean(z**2)) < 1.3
    # corr(r, |c|) is close to 1 (the scale of the rig is weakly observed): compare the
    # residual 1 - corr, and the spread of |c| against its reported std.
    sample = np.corrcoef(radius, distance)[0, 1]
    assert 0.3 < (1 - sample) / (1 - np.mean(corr)) < 3.0
    spread = np.std(distance, ddof=1) / np.mean(std_distance)
    assert stats.chi2(len(seeds) - 1).ppf(0.001) < spread**2 * (len(seeds) - 1) < stats.chi2(len(seeds) - 1).ppf(0.999)


def test_sparse_jacobian_matches_finite_differences(paper):
    board = paper.board
    obs = synthetic_observations(paper.rig, board, paper.poses[:3], sigma_px=0.2, seed=1)
    views = cal.check_observations(board, obs)
    problem = cal.CalibrationProblem(paper.rig, board, views, intrinsics=(0, 1, 2, 3, 4, 5, 6, 7, 8, 9))
    rng = np.random.default_rng(2)
    poses = [(p.rvec + rng.normal(0, 0.01, 3), p.tvec + rng.normal(0, 1.0, 3)) for p in paper.poses[:3]]
    vec = paper.camera.intrinsics + np.r_[5.0, -3.0, 1.0, 2.0, 0.5, 0.01, -0.02, 1e-4, -2e-4, 0.01]
    x = problem.pack(paper.mirror.params + [1.0, -0.5, 2.0, 0.3], poses, vec)
    res, visible, jac = problem.evaluate(x, jacobian=True)
    assert visible.all()
    assert jac.format == "csr" and jac.shape == (2 * board.n * 3, 4 + 18 + 10)
    assert jac.nnz == 2 * board.n * 3 * (10 + 10)
    # The pixels are linear in each intrinsic, so a large step there has no truncation
    # error and keeps round-off small for the tiny k2, k3 columns.
    steps = np.where(np.arange(x.size) < 22, 1e-6 * np.maximum(1.0, np.abs(x)), 1e-2)
    fd = central_difference(problem.fun, x, steps)
    dense = jac.toarray()
    scale = np.abs(fd).max(axis=0) + 1e-12
    assert np.max(np.abs(dense - fd) / scale) < 1e-6
    assert np.all(dense[:, 4:22][fd[:, 4:22] == 0] == 0)  # a view's rows ignore the other poses


# ------------------------------------------------------------------------- failures


def test_no_detections(paper):
    nan = np.full((paper.board.n, 2), np.nan)
    res = cal.calibrate(start_rig(paper, 0), paper.board, [("view_000", nan, None), ("view_001", nan, None)])
    assert res.status == "no_detections" and not res.success and res.mirror is None
    assert [i for i, _ in res.skipped] == ["view_000", "view_001"]
    res = cal.calibrate(start_rig(paper, 0), paper.board, [])
    assert res.status == "no_detections"


def test_too_few_views(paper):
    obs = synthetic_observations(paper.rig, paper.board, paper.poses[:1], sigma_px=0.1)
    res = cal.calibrate(start_rig(paper, 0), paper.board, obs)
    assert res.status == "too_few_views" and not res.success
    assert "need >= 2" in res.message


def test_diverging_start_reports_the_bound(paper):
    # 60 mm off in depth, outside the default +-25 mm centre box around the start:
    # the optimum cannot be reached.
    obs = synthetic_observations(paper.rig, paper.board, paper.poses, sigma_px=0.05, seed=2)
    far = sc.SphericalMirror(paper.mirror.center + [0.0, 0.0, 60.0], paper.mirror.radius)
    res = cal.calibrate(paper.rig.with_mirror(far), paper.board, obs)
    assert res.status == "at_bound" and not res.success
    assert "cz" in res.message


def test_a_start_that_misses_the_corners_fails_initialisation(paper):
    # A 10 mm sphere images as a small disc: the corners' rays miss it.
    small = sc.SphericalMirror(paper.mirror.center, 10.0)
    obs = synthetic_observations(paper.rig, paper.board, paper.poses[:4], sigma_px=0.05)
    res = cal.calibrate(paper.rig.with_mirror(small), paper.board, obs)
    assert res.status == "init_failed" and not res.success
    assert len(res.skipped) >= 3 and all("initial pose failed" in r for _, r in res.skipped)


def test_bad_input_raises_value_error_naming_it(paper):
    obs = synthetic_observations(paper.rig, paper.board, paper.poses[:2])
    with pytest.raises(ValueError, match=r"observations\[0\].*pixels"):
        cal.calibrate(start_rig(paper, 0), paper.board, [("v", np.zeros((3, 2)), None)])
    with pytest.raises(ValueError, match="jacobian"):
        cal.calibrate(start_rig(paper, 0), paper.board, obs, jacobian="complex-step")
    with pytest.raises(ValueError, match="bounds"):
        cal.calibrate(start_rig(paper, 0), paper.board, obs, bounds=([0, 0, 0, 1], [1, 1, 1, 2]))
    with pytest.raises(ValueError, match="refine_intrinsics"):
        cal.calibrate(start_rig(paper, 0), paper.board, obs, refine_intrinsics=("focal",))


def test_default_bounds_keep_the_camera_outside_the_mirror(paper):
    lo, hi = cal.mirror_bounds(sc.SphericalMirror([0.0, 0.0, 120.0], 50.0))
    assert hi[3] < lo[2]  # the nearest centre of the box is lo[2] from the camera
    assert lo[3] == 25.0


# ---------------------------------------------------------------------- data set, CLI


def write_dataset(directory, scene, sigma, found, seed=0):
    views = [view_truth(scene.rig, scene.board, pose, i) for i, pose in enumerate(scene.poses)]
    write_truth(directory, scene, views, variant="scalar_rgb")
    rng = np.random.default_rng(seed)
    entries = []
    for view, ok in zip(views, found):
        px = view.corners_px + rng.normal(0, sigma, view.corners_px.shape)
        px[~view.visible] = np.nan
        entries.append({
            "id": view.id, "image": view.image, "found": ok, "reason": "" if ok else "no chessboard found",
            "ordering": "identity", "n_found": int(view.visible.sum()) if ok else 0,
            "corners_px": [None if not (ok and np.isfinite(p).all()) else p.tolist() for p in px],
            "flags": [3] * scene.board.n, "initial_px": [None] * scene.board.n, "pose": None,
            "fit_rms_px": None, "time_s": 0.1,
        })
    doc = {"format": DETECTIONS_FORMAT, "source": str(directory / "truth.json"),
           "board": {"cols": scene.board.cols, "rows": scene.board.rows, "square": scene.board.square,
                     "border": scene.board.border}, "views": entries}
    (directory / "detections.json").write_text(json.dumps(doc))


def test_command_line_writes_calib_json(paper, tmp_path):
    found = [True] * len(paper.poses)
    found[3] = False
    write_dataset(tmp_path, paper, 0.05, found)
    parser = argparse.ArgumentParser()
    cal.add_arguments(parser)
    out = tmp_path / "out" / "calib.json"
    out.parent.mkdir()
    args = parser.parse_args([str(tmp_path), "--seed", "4", "--out", str(out)])
    assert cal.run(args) == 0
    doc = json.loads(out.read_text())
    assert sorted(p.name for p in out.parent.iterdir()) == ["calib.json"]  # nothing half-written left
    for key in ("mirror", "std", "views", "rms_px", "mean_px", "max_px", "n_points", "nfev", "time_s", "status"):
        assert key in doc
    assert doc["status"] == "converged"
    assert abs(doc["mirror"]["radius"] - paper.mirror.radius) < 4 * doc["std"]["radius"]
    assert [v["id"] for v in doc["views"]] == [f"view_{i:03d}" for i in range(15) if i != 3]
    assert doc["skipped"] == [{"id": "view_003", "reason": "board not found: no chessboard found"}]
    assert doc["n_points"] == 14 * 48
    start = cal.perturbed_mirror(paper.mirror, 4)
    np.testing.assert_allclose(doc["initial_mirror"]["center"], start.center)


def test_command_line_init_flags_and_failed_detection(paper, tmp_path):
    write_dataset(tmp_path, paper, 0.05, [False] * len(paper.poses))
    parser = argparse.ArgumentParser()
    cal.add_arguments(parser)
    args = parser.parse_args([str(tmp_path), "--init-center", "-2", "-8", "280", "--init-radius", "51"])
    assert cal.run(args) == 1
    doc = json.loads((tmp_path / "calib.json").read_text())
    assert doc["status"] == "no_detections" and doc["mirror"] is None
    assert doc["initial_mirror"] == {"center": [-2.0, -8.0, 280.0], "radius": 51.0}
    assert len(doc["skipped"]) == 15


def test_unreadable_dataset_exits_2(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    cal.add_arguments(parser)
    assert cal.run(parser.parse_args([str(tmp_path)])) == 2
    # A folder without truth.json may be a folder of photos: what it lacks first is detect's output.
    assert "detections.json: cannot read" in capsys.readouterr().err


# --------------------------------------------------------------------------- outliers

#: The issue's set-up: quick.toml with 6 views 40-120 mm from the mirror, where one bad
#: corner moved the radius by up to 13 sigma. Noise: the 0.063 px per coordinate that the
#: clean fit of its renders measured (sigma_px, spherecat's detector at 16 spp).
OUTLIER_SCENE = {"views.count": 6, "views.distance": [40.0, 120.0]}
DETECTOR_SIGMA_PX = 0.063


@pytest.fixture(scope="module")
def close_boards():
    scene = load_scene(SCENES_DIR / "quick.toml", overrides=OUTLIER_SCENE)
    obs = synthetic_observations(scene.rig, scene.board, scene.poses, sigma_px=DETECTOR_SIGMA_PX, seed=21)
    clean = cal.calibrate(start_rig(scene, 0), scene.board, obs)
    assert clean.success and not clean.outliers, clean.message
    return scene, obs, clean


@pytest.mark.parametrize("shift_px", [2.0, 5.0, 10.0, 50.0])
def test_one_bad_corner_is_rejected_and_leaves_the_mirror_within_one_sigma(close_boards, shift_px):
    scene, obs, clean = close_boards
    rng = np.random.default_rng(int(shift_px))
    std = np.r_[clean.std.center, clean.std.radius]
    for v in range(len(obs)):
        k = int(rng.integers(scene.board.n)) if v else 0  # view 0: a corner of the board's edge
        turn = rng.uniform(0, 2 * np.pi)
        bad = [(i, px.copy(), m) for i, px, m in obs]
        bad[v][1][k] += shift_px * np.array([np.cos(turn), np.sin(turn)])
        res = cal.calibrate(start_rig(scene, 0), scene.board, bad)
        assert res.success, res.message
        assert np.all(np.abs(res.mirror.params - clean.mirror.params) < std), (v, k)
        assert [(i, c) for i, c, _ in res.outliers] == [(obs[v][0], k)]
        assert res.outliers[0][2] == pytest.approx(shift_px, abs=0.5)
        assert res.n_points == clean.n_points - 1 and np.isnan(dict(res.residuals_px)[obs[v][0]][k])


def test_outliers_are_listed_in_calib_json(close_boards, tmp_path):
    scene, obs, _ = close_boards
    bad = [(i, px.copy(), m) for i, px, m in obs]
    bad[2][1][7, 0] += 10.0
    res = cal.calibrate(start_rig(scene, 0), scene.board, bad)
    doc = json.loads(cal.write_calibration(res, tmp_path / "calib.json").read_text())
    assert [row[:2] for row in doc["outliers"]] == [[obs[2][0], 7]]
    assert doc["outliers"][0][2] == pytest.approx(10.0, abs=0.5)
    assert doc["outlier_threshold_px"] == pytest.approx(cal.OUTLIER_K * doc["noise_sigma_px"])
    # The noise estimate is the detector's, not inflated by the bad corner.
    assert doc["noise_sigma_px"] == pytest.approx(DETECTOR_SIGMA_PX, rel=0.15)
    assert "1 corner rejected as outlier (reprojection > " in doc["message"]
