"""The central (unified-model) baseline against the sphere model, on the paper scene.

Synthetic detections: the paper scene's 15 posed boards through the true rig's forward
projection plus N(0, 0.05^2) px noise. The sphere model is the one spherecat.calib.calibrate
fits to those detections (from a perturbed mirror); the truth is the rig and poses.
"""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import spherecat as sc
from spherecat.baseline import evaluate, mei
from spherecat.baseline.fit import calibrate_central
from spherecat.calib import calibrate as sphere_calibration
from spherecat.calib.detect import FORMAT, Detections, ViewDetection
from spherecat.render.synthetic import synthetic_observations
from spherecat.render.truth import Truth, view_truth, write_truth
from spherecat.report import figures
from spherecat.scene.scenefile import load_scene

SIGMA_PX = 0.05
SCENE = Path(__file__).resolve().parent.parent / "scenes" / "paper.toml"


@pytest.fixture(scope="module", autouse=True)
def _elsewhere(tmp_path_factory):
    """Every test here runs from an empty folder: nothing may depend on the working directory."""
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path_factory.mktemp("cwd"))
        yield


def _detections(board, ids, pixels):
    """The detector's record of these pixels (NaN rows: not found), as load_detections gives it."""
    views = []
    for i, px in zip(ids, pixels):
        got = np.isfinite(px).all(axis=-1)
        views.append(ViewDetection(i, f"{i}.png", bool(got.any()), "", "plain", int(got.sum()), px,
                                   np.zeros(board.n, np.uint8), px, None, math.nan, 0.0))
    return Detections(board, tuple(views), "", None, {})


def _write_detections(path, detections):
    """detections.json in the detector's format (spherecat.calib.detect.FORMAT)."""
    b = detections.board
    rows = lambda px: [[float(u), float(v)] if np.isfinite([u, v]).all() else None for u, v in px]
    path.write_text(json.dumps({
        "format": FORMAT, "board": {"cols": b.cols, "rows": b.rows, "square": b.square, "border": b.border},
        "views": [{"id": v.id, "image": v.image, "found": v.found, "reason": v.reason, "ordering": v.ordering,
                   "n_found": v.n_found, "corners_px": rows(v.corners_px), "flags": [0] * b.n,
                   "initial_px": rows(v.initial_px), "pose": None, "fit_rms_px": None, "time_s": 0.0}
                  for v in detections.views]}))


@pytest.fixture(scope="module")
def paper():
    scene = load_scene(SCENE)
    rig, board, poses = scene.rig, scene.board, list(scene.poses)
    views = tuple(view_truth(rig, board, pose, i) for i, pose in enumerate(poses))
    truth = Truth(scene.name, None, rig.camera, rig.mirror, board, views, {})
    ids = [v.id for v in views]
    observations = synthetic_observations(rig, board, poses, SIGMA_PX, seed=1, ids=ids)
    pixels = np.array([px for _, px, _ in observations])
    start = rig.with_mirror(sphere_calibration.perturbed_mirror(rig.mirror, seed=3))
    # Tolerances 1e-8 instead of calibrate's 1e-10: the same optimum (rms within 1e-5 px
    # here) in a fifteenth of the evaluations, which keeps this file fast.
    sphere = sphere_calibration.calibrate(start, board, observations, ftol=1e-8, xtol=1e-8, gtol=1e-8)
    assert sphere.success, sphere.message
    detections = _detections(board, ids, pixels)
    comparison = evaluate.evaluate(truth, detections, sphere)
    return {"scene": scene, "truth": truth, "pixels": pixels, "ids": ids, "sphere": sphere,
            "detections": detections, "comparison": comparison}


def test_omnidir_fits_every_view(paper):
    fit = paper["comparison"].central
    assert fit.status == "ok" and fit.solver == "omnidir", fit.message
    assert fit.used.all(), [a.as_dict() for a in fit.attempts]
    # omnidir's own rms is over the corners it used: the same corners as ours.
    assert fit.attempts[-1].rms_px == pytest.approx(fit.rms_px, rel=1e-9)


def test_sphere_model_reprojects_better_than_central(paper):
    m = paper["comparison"].metrics
    sphere_rms = m["sphere"]["reprojection"]["all"]["rms_px"]
    central_rms = m["central"]["reprojection"]["all"]["rms_px"]
    assert m["sphere"]["reprojection"]["all"]["n"] == m["central"]["reprojection"]["all"]["n"] == 15 * 48
    assert sphere_rms < central_rms
    assert m["sphere_ahead"] and m["rms_ratio"] > 1.0
    # Both fit the same noisy corners: neither can beat the noise by much (2D noise rms
    # is sqrt(2) sigma less what the fitted parameters absorb).
    assert 0.8 * math.sqrt(2) * SIGMA_PX < sphere_rms < 1.05 * math.sqrt(2) * SIGMA_PX


def _lifted_errors(truth, fit, lift_mm, flip=True):
    """Per view, the central model's error (px) at the corners lifted ``lift_mm`` to each
    side of the board (NaN where the true rig does not image the point). flip=False
    applies the fitted pose to the points as they are, without the documented z-negation.
    """
    board = truth.board
    out = []
    for k, view in enumerate(truth.views):
        errs = []
        for side in (1.0, -1.0):
            pts = board.points + np.array([0.0, 0.0, side * lift_mm])
            proj = truth.rig.project(view.pose.transform(pts))
            seen = (np.asarray(proj.status) == sc.Status.VISIBLE) & np.asarray(proj.in_image, dtype=bool)
            true_px = np.where(seen[:, None], proj.pixels, np.nan)
            if flip:
                pred = fit.project(pts, k)
            else:
                R = Rotation.from_rotvec(fit.rvecs[k]).as_matrix()
                pred = mei.project_unified(pts @ R.T + fit.tvecs[k], fit.K, fit.xi, fit.dist)
            errs.append(np.linalg.norm(pred - true_px, axis=-1))
        out.append(np.concatenate(errs))
    return np.array(out)


def test_central_prediction_breaks_down_off_the_board_planes_and_towards_the_rim(paper):
    m = paper["comparison"].metrics
    rms = {(model, where): m[model]["heldout"][where]["all"]["rms_px"]
           for model in ("sphere", "central") for where in ("in_plane", "off_plane")}
    off_c = m["central"]["heldout"]["off_plane"]
    assert off_c["all"]["n"] == m["sphere"]["heldout"]["off_plane"]["all"]["n"] > 0
    assert off_c["centre"]["n"] > 0 and off_c["rim"]["n"] > 0
    noise = math.sqrt(2) * SIGMA_PX        # 2D noise rms of one detected corner
    # The sphere model is the true model: its predictions are wrong only by the detection
    # noise propagated through ~100 parameters fitted on 720 corners, which is below one
    # corner's noise, between the corners and 24 mm off the planes alike.
    assert rms["sphere", "in_plane"] < noise and rms["sphere", "off_plane"] < noise
    # With the boards 40-100 mm from the mirror the reflected rays' viewpoints spread
    # across the mirror too much for one centre: the central fit's corner residuals are
    # systematic, several times the noise. That error is the model's, not overfitted
    # noise, so it persists between the corners: on the calibration planes the central
    # model interpolates no better than it fits (same rms within a factor 2).
    reprojection = m["central"]["reprojection"]
    assert reprojection["all"]["rms_px"] > 3.0 * noise
    assert 0.5 * reprojection["all"]["rms_px"] < rms["central", "in_plane"] < 2.0 * reprojection["all"]["rms_px"]
    # A central model maps every point of a ray to one pixel: at other depths than the
    # boards the parallax it cannot model adds to that error, far above the sphere model's.
    assert rms["central", "off_plane"] > 2.0 * rms["central", "in_plane"]
    assert rms["central", "off_plane"] > 10.0 * rms["sphere", "off_plane"]
    # The viewpoint spread grows towards the mirror's rim (the caustic widens), and so
    # does the parallax error off the planes.
    assert off_c["rim"]["rms_px"] > off_c["centre"]["rms_px"]
    # The parallax error grows with the distance from the calibration planes.
    fit, truth = paper["comparison"].central, paper["truth"]
    medians = [np.nanmedian(_lifted_errors(truth, fit, f * truth.board.square)) for f in (0.5, 1.0, 2.0, 4.0)]
    assert all(a < b for a, b in zip(medians, medians[1:])), medians


def test_central_pose_maps_the_mirror_image_of_the_board(paper):
    """The documented handedness: the fitted pose maps the z-negated board.

    Without the negation, a corner lifted h off its board is predicted where the model
    images its mirror twin, lifted -h: the true images of the two are 2h along the board
    normal apart, tens of px per square here. With it, only the central model's own
    error remains (under a px for most points). So per view the wrong handedness is an
    order of magnitude worse, and it loses at nearly every point: only where the board
    normal is nearly along the viewing ray do the twins' true images almost coincide.
    """
    fit, truth = paper["comparison"].central, paper["truth"]
    lift = truth.board.square
    err_flip = _lifted_errors(truth, fit, lift)
    err_plain = _lifted_errors(truth, fit, lift, flip=False)
    assert np.isfinite(err_flip).sum() > 0.9 * err_flip.size
    assert (np.nanmedian(err_flip, axis=1) < 0.1 * np.nanmedian(err_plain, axis=1)).all()
    both = np.isfinite(err_flip) & np.isfinite(err_plain)
    assert np.mean(err_flip[both] < err_plain[both]) > 0.99


def test_scipy_fit_reaches_the_omnidir_optimum(paper):
    board, pixels = paper["truth"].board, paper["pixels"]
    omni = paper["comparison"].central
    ls = calibrate_central(board, pixels, (1280, 960), solver="scipy")
    assert ls.status == "ok" and ls.solver == "scipy", ls.message
    assert ls.used.all()
    # Two independent optimisers of the same model and data: same minimum.
    assert ls.rms_px == pytest.approx(omni.rms_px, rel=1e-3)
    assert ls.xi == pytest.approx(omni.xi, rel=2e-2)
    assert np.allclose(ls.K[:2, 2], omni.K[:2, 2], atol=1.0)


def test_unified_projection_follows_mei_equations():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(200, 3)) * [100.0, 80.0, 150.0]
    K = np.array([[700.0, 0.0, 630.0], [0.0, 690.0, 380.0], [0.0, 0.0, 1.0]])
    xi, (k1, k2, p1, p2) = 0.8, (-0.3, 0.1, 0.002, -0.001)
    Xs = X / np.linalg.norm(X, axis=-1, keepdims=True)
    x, y = Xs[:, 0] / (Xs[:, 2] + xi), Xs[:, 1] / (Xs[:, 2] + xi)
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = radial * x + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = radial * y + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    expected = np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1)
    imaged = Xs[:, 2] + xi > 0
    got = mei.project_unified(X, K, xi, (k1, k2, p1, p2))
    assert np.allclose(got[imaged], expected[imaged], atol=1e-9)
    assert np.isnan(got[~imaged]).all() and (~imaged).any()
    assert got.shape == (200, 2) and mei.project_unified(X.reshape(4, 50, 3), K, xi).shape == (4, 50, 2)


def test_unified_projection_masks_points_that_omnidir_images_wrongly():
    """cv2.omnidir.projectPoints returns a finite pixel for a point with no image
    (z + xi |X| <= 0); that pixel is the image of another direction (Mei's inverse map
    takes it elsewhere), so project_unified answers NaN there."""
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    xi = 0.8
    rng = np.random.default_rng(7)
    d = rng.normal(size=(100, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    hidden = d[d[:, 2] + xi < 0] * 100.0
    assert len(hidden) > 0
    pix, _ = cv2.omnidir.projectPoints(hidden.reshape(1, -1, 3), np.zeros(3), np.zeros(3), K, xi, np.zeros((1, 4)))
    pix = pix.reshape(-1, 2)
    assert np.isfinite(pix).all()
    m = (pix - K[:2, 2]) / K[0, 0]
    r2 = np.sum(m * m, axis=-1)
    eta = (xi + np.sqrt(1.0 + (1.0 - xi * xi) * r2)) / (1.0 + r2)
    back = np.concatenate([eta[:, None] * m, (eta - xi)[:, None]], axis=-1)
    cos = np.sum(back * hidden / np.linalg.norm(hidden, axis=-1, keepdims=True), axis=-1)
    assert (cos < 0.99).all()                 # another direction, at least 8 degrees away
    assert np.isnan(mei.project_unified(hidden, K, xi)).all()


def test_omnidir_assertion_is_caught_and_reported(paper):
    board = paper["truth"].board
    rng = np.random.default_rng(0)
    # Corners scattered at random: no view passes omnidir's initialisation.
    noise = rng.uniform([0.0, 0.0], [1280.0, 960.0], (6, board.n, 2))
    fit = calibrate_central(board, noise, (1280, 960), solver="omnidir")
    assert fit.status == "failed" and fit.solver == "none" and not fit.success
    assert fit.attempts and all(a.status == "error" for a in fit.attempts)
    assert "Assertion failed" in fit.attempts[0].message
    assert len({(a.flags, a.views) for a in fit.attempts}) == len(fit.attempts) > 1
    assert np.isnan(fit.K).all() and not fit.used.any() and np.isnan(fit.residuals_px).all()
    assert "omnidir error" in fit.message
    # "auto" goes on to the scipy fit, which cannot explain noise either.
    auto = calibrate_central(board, noise, (1280, 960))
    assert auto.status == "failed" and auto.attempts[-1].solver == "scipy"
    assert json.dumps(auto.summary(), allow_nan=False)


def test_too_few_views_is_a_status(paper):
    board, pixels = paper["truth"].board, paper["pixels"]
    sparse = pixels[:4].copy()
    sparse[:, 5:] = np.nan          # 5 corners per view: below MIN_CORNERS
    fit = calibrate_central(board, sparse, (1280, 960))
    assert fit.status == "failed" and fit.attempts[0].status == "too_few_views"


def test_bad_arguments_raise_naming_them(paper):
    board, pixels = paper["truth"].board, paper["pixels"]
    with pytest.raises(ValueError, match="observations"):
        calibrate_central(board, pixels[:, :10], (1280, 960))
    with pytest.raises(ValueError, match="image_size"):
        calibrate_central(board, pixels, (1280.5, 960))
    with pytest.raises(ValueError, match="solver"):
        calibrate_central(board, pixels, (1280, 960), solver="mrcal")
    with pytest.raises(ValueError, match="center_px"):
        calibrate_central(board, pixels, (1280, 960), center_px=(1.0, float("nan")))


def test_metrics_are_json_ready_and_flatten(paper):
    m = paper["comparison"].metrics
    text = json.dumps(m, allow_nan=False)
    assert json.loads(text)["central"]["solver"] == "omnidir"
    flat = evaluate.flatten_metrics(m)
    assert flat["central.sphere_ahead"] == 1.0
    assert flat["central.central.heldout.off_plane.rim.rms_px"] == m["central"]["heldout"]["off_plane"]["rim"]["rms_px"]
    assert all(isinstance(v, float) for v in flat.values())


def test_run_baseline_reads_the_files_through_the_shared_loaders(paper, tmp_path):
    scene, truth, sphere = paper["scene"], paper["truth"], paper["sphere"]
    write_truth(tmp_path, scene, list(truth.views), variant="scalar_rgb")
    _write_detections(tmp_path / "detections.json", paper["detections"])
    calib = {"mirror": {"center": sphere.mirror.center.tolist(), "radius": sphere.mirror.radius},
             "views": [{"id": i, "rvec": p.rvec.tolist(), "tvec": p.tvec.tolist()} for i, p in sphere.poses]}
    (tmp_path / "calib.json").write_text(json.dumps(calib))
    from_files = evaluate.run_baseline(tmp_path)
    # The same corners, truth and calibration through the files: the same numbers.
    assert json.dumps(from_files.metrics, sort_keys=True) == json.dumps(paper["comparison"].metrics, sort_keys=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calib.json", "detections.json", "truth.json"]


def test_refined_intrinsics_in_calib_json_are_used(paper, tmp_path):
    """calib.json keeps refined intrinsics as {"names", "values", ...}: the sphere model
    is scored with that camera (the true one gives the same numbers as none; cx moved
    by 3 px moves the sphere model's corners by about that much)."""
    truth, sphere, fitted = paper["truth"], paper["sphere"], paper["comparison"].central
    cam = truth.camera
    values = [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], cam.K[0, 1], *cam.dist]
    calib = {"mirror": {"center": sphere.mirror.center.tolist(), "radius": sphere.mirror.radius},
             "views": [{"id": i, "rvec": p.rvec.tolist(), "tvec": p.tvec.tolist()} for i, p in sphere.poses]}
    rms = {}
    for name, shift in (("true", 0.0), ("moved", 3.0)):
        vec = list(values)
        vec[2] += shift
        calib["intrinsics"] = {"names": ["fx", "fy", "cx", "cy", "skew", "k1", "k2", "p1", "p2", "k3"],
                               "values": vec, "refined": ["cx"]}
        (tmp_path / "calib.json").write_text(json.dumps(calib))
        m = evaluate.evaluate(truth, paper["detections"], tmp_path / "calib.json", central=fitted).metrics
        rms[name] = m["sphere"]["reprojection"]["all"]["rms_px"]
    assert rms["true"] == paper["comparison"].metrics["sphere"]["reprojection"]["all"]["rms_px"]
    assert 2.5 < rms["moved"] < 3.5


def test_bad_input_files_are_named(paper, tmp_path):
    truth, sphere = paper["truth"], paper["sphere"]
    (tmp_path / "detections.json").write_text(json.dumps({"format": FORMAT, "views": []}))
    with pytest.raises(ValueError, match=r"detections\.json: board: "):
        evaluate.evaluate(truth, tmp_path / "detections.json", sphere)
    (tmp_path / "calib.json").write_text(json.dumps({"views": []}))
    with pytest.raises(ValueError, match=r"calib\.json: missing field 'mirror'"):
        evaluate.evaluate(truth, paper["detections"], tmp_path / "calib.json")


def test_figure_shows_both_models(paper):
    png = figures.central_baseline(paper["comparison"])
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert len(png) > 10_000 and image is not None and image.shape[0] > 400 and image.shape[1] > 600
    assert image.std() > 10                 # not a blank canvas
