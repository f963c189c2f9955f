"""Corner detection on exact synthetic mirror images, against the model's ground truth.

The images come from tests/imaging.py (area-averaged ray casting through the rig, no
Mitsuba); the truth is the forward projection of the board corners at the true pose.
Targets: the detector's limits of validation/thresholds.toml ([limits]
detect.corner_err.mean_px and max_px, read here, not copied), every board found, in the
board's order.
"""

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import imaging
from spherecat.calib import detect
from spherecat.render import truth
from spherecat.scene.board import Board
from spherecat.calib.detect import CornerFlag, DetectorSettings, detect_corners, detect_dataset, load_detections
from spherecat.calib.resection import estimate_pose
from spherecat.scene.scenefile import load_scene
from spherecat.model.poses import Pose
from spherecat.scene.posegen import generate_poses
from spherecat.verify.thresholds import load_thresholds

SCENES = Path(__file__).resolve().parents[1] / "scenes"
_LIMITS = load_thresholds().limits
MEAN_PX, MAX_PX = _LIMITS["detect.corner_err.mean_px"].max, _LIMITS["detect.corner_err.max_px"].max


@pytest.fixture(scope="module")
def paper():
    return load_scene(SCENES / "paper.toml")


@pytest.fixture(scope="module")
def paper_views(paper):
    """Three of the paper scene's generated views: exact images (float) and true corners."""
    out = []
    for pose in paper.poses[:3]:
        image = imaging.render_view(paper.rig, paper.board, pose)
        out.append((pose, image, paper.rig.project(pose.transform(paper.board.points)).pixels))
    return out


def _errors(det, true_px):
    return np.hypot(*(det.corners_px - true_px).T)


def _check_accurate(det, true_px, board):
    assert det.found, det.reason
    assert det.n_found == board.n
    assert (det.flags & (CornerFlag.DETECTED | CornerFlag.REFINED) == CornerFlag.DETECTED | CornerFlag.REFINED).all()
    err = _errors(det, true_px)
    assert err.mean() < MEAN_PX and err.max() < MAX_PX, (err.mean(), err.max())
    return err


def test_paper_views_accurate_and_canonical(paper, paper_views):
    for pose, image, true_px in paper_views:
        det = detect_corners(imaging.to_uint8(image), paper.board, paper.rig)
        err = _check_accurate(det, true_px, paper.board)
        assert det.ordering == "flip+canonical"
        # The re-refinement is what makes it accurate: SB's own corners are worse.
        assert err.mean() < 0.5 * np.hypot(*(det.initial_px - true_px).T).mean()
        assert det.pose.R[1, 1] > 0 and pose.R[1, 1] > 0
        assert det.fit_rms_px < 0.1


def test_bent_edges_do_not_pull_towards_the_mirror_centre(paper, paper_views):
    # The mirror bends the board's lines, concave towards the mirror's image centre; a
    # straight-edge corner model moves every corner that way (0.02-0.03 px mean error,
    # 0.002 px radial bias on these views with small windows).
    centre = paper.camera.project(paper.mirror.center).pixels
    err, radial = [], []
    for _, image, true_px in paper_views:
        det = detect_corners(image, paper.board, paper.rig)
        out = (true_px - centre) / np.linalg.norm(true_px - centre, axis=-1, keepdims=True)
        err.append(_errors(det, true_px))
        radial.append(np.sum((det.corners_px - true_px) * out, axis=-1))
    err, radial = np.concatenate(err), np.concatenate(radial)
    assert err.mean() < 0.012 and err.max() < 0.04, (err.mean(), err.max())
    assert abs(radial.mean()) < 0.0015, radial.mean()


def test_close_lamp_shading_keeps_the_corners(paper, paper_views):
    # A point lamp half a board's size above it and off its centre, as in the paper
    # scene's lit renders: the irradiance (inverse square times cosine) multiplies the
    # image and falls non-linearly over each board, 2-4 times from corner to corner.
    # An affine map of the lighting gradient over the board leaves 0.011-0.015 px mean
    # error here, bending each board's grid (exact images unshaded: 0.007 px).
    err = []
    for _, image, true_px in paper_views:
        v, u = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
        size = np.ptp(true_px, axis=0).max()
        lamp = true_px.mean(axis=0) + 0.3 * size * np.array([1.0, 0.5])
        height = 0.5 * size
        irradiance = height**3 / ((u - lamp[0]) ** 2 + (v - lamp[1]) ** 2 + height**2) ** 1.5
        det = detect_corners(image * irradiance, paper.board, paper.rig)
        assert det.found and det.n_found == paper.board.n, det.reason
        err.append(_errors(det, true_px))
    err = np.concatenate(err)
    assert err.mean() < 0.011 and err.max() < 0.04, (err.mean(), err.max())


def test_blur_and_noise(paper, paper_views):
    _, image, true_px = paper_views[0]
    noisy = imaging.to_uint8(imaging.degrade(image, blur_sigma=1.0, noise_sigma=0.01, seed=5))
    _check_accurate(detect_corners(noisy, paper.board, paper.rig), true_px, paper.board)


def test_float_and_16_bit_images(paper, paper_views):
    _, image, true_px = paper_views[1]
    for img in (image, np.rint(image * 65535).astype(np.uint16)):
        _check_accurate(detect_corners(img, paper.board, paper.rig), true_px, paper.board)


def test_distorted_camera(distorted_rig):
    board = Board(8, 6, 12.0)
    pose = generate_poses(distorted_rig, board, 1, seed=11)[0]
    image = imaging.to_uint8(imaging.render_view(distorted_rig, board, pose))
    true_px = distorted_rig.project(pose.transform(board.points)).pixels
    _check_accurate(detect_corners(image, board, distorted_rig), true_px, board)


def test_odd_board_resolved_by_colour():
    # 9x6 inner corners: a 180-degree turn swaps the squares' colours.
    quick = load_scene(SCENES / "quick.toml")
    pose = quick.poses[0]
    image = imaging.to_uint8(imaging.render_view(quick.rig, quick.board, pose))
    true_px = quick.rig.project(pose.transform(quick.board.points)).pixels
    det = detect_corners(image, quick.board, quick.rig)
    _check_accurate(det, true_px, quick.board)
    assert det.ordering == "flip+colour"
    # Colour alone decides it without a rig too.
    assert detect_corners(image, quick.board).ordering == "flip+colour"


def test_unevenly_lit_board():
    # A lamp's fall-off leaves the far squares as dark as the background: SB fails on
    # the image itself and finds the board in its local-contrast version.
    quick = load_scene(SCENES / "quick.toml")
    pose = quick.poses[0]
    true_px = quick.rig.project(pose.transform(quick.board.points)).pixels
    exact = imaging.render_view(quick.rig, quick.board, pose, background=0.3)
    v, u = np.mgrid[0 : exact.shape[0], 0 : exact.shape[1]]
    lamp = np.exp(-np.hypot(u - true_px[:, 0].mean(), v - true_px[:, 1].mean()) ** 2 / (2 * 30.0**2))
    image = imaging.to_uint8(np.where(exact == 0.3, 0.3, exact * lamp))
    flipped = np.ascontiguousarray(image[:, ::-1])
    for local, flags in detect.SB_ATTEMPTS:
        if not local:
            assert not cv2.findChessboardCornersSB(flipped, (quick.board.cols, quick.board.rows), flags=flags)[0]
    det = detect_corners(image, quick.board, quick.rig)
    assert det.found and det.n_found == quick.board.n and det.ordering == "flip+colour"
    err = _errors(det, true_px)
    assert err.mean() < 2 * MEAN_PX and err.max() < MAX_PX


@pytest.mark.parametrize("name", ["identity", "turn180", "mirror_x", "mirror_y"])
def test_scrambled_orders_are_corrected(paper, paper_views, name):
    board = paper.board
    _, _, true_px = paper_views[2]
    grid = np.arange(board.n).reshape(board.rows, board.cols)
    order = {"identity": grid, "turn180": grid[::-1, ::-1], "mirror_x": grid[:, ::-1], "mirror_y": grid[::-1, :]}[name]
    scrambled = true_px[order.ravel()]
    blank = np.full((paper.camera.height, paper.camera.width), 0.5)
    usable = np.ones(board.n, dtype=bool)
    perm, ordering, reason, estimate = detect.resolve_ordering(blank, board, scrambled, usable, paper.rig)
    assert reason == "" and ordering == "flip+canonical"
    np.testing.assert_array_equal(scrambled[perm], true_px)
    assert estimate.ok and estimate.rms_px < 1e-6


def test_ambiguous_orientation_is_reported(paper):
    # Turn a generated pose about the board normal until R[1, 1] = 0: neither order is canonical.
    board, rig = paper.board, paper.rig
    pose = paper.poses[3]
    R = pose.R
    theta = np.arctan2(R[1, 1], R[1, 0])
    turn = np.array([[np.cos(theta), -np.sin(theta), 0.0], [np.sin(theta), np.cos(theta), 0.0], [0.0, 0.0, 1.0]])
    R2 = R @ turn
    turned = Pose.from_matrix(R2, pose.tvec + R @ board.center - R2 @ board.center)
    assert abs(turned.R[1, 1]) < 1e-9
    true_px = rig.project(turned.transform(board.points)).pixels
    assert np.isfinite(true_px).all()
    blank = np.full((paper.camera.height, paper.camera.width), 0.5)
    perm, ordering, reason, _ = detect.resolve_ordering(blank, board, true_px, np.ones(board.n, bool), rig)
    assert perm is None and reason.startswith("ambiguous orientation")


def test_without_rig_the_turn_is_left_unresolved(paper, paper_views):
    _, image, true_px = paper_views[0]
    det = detect_corners(imaging.to_uint8(image), paper.board)
    assert det.found and det.ordering == "flip+unresolved" and det.pose is None
    err = np.minimum(_errors(det, true_px), np.hypot(*(det.corners_px[::-1] - true_px).T))
    assert err.mean() < MEAN_PX


def test_grid_outliers_find_a_displaced_corner(paper, rng):
    # On the corners' residuals from a rigid pose fit (what the detector checks when it
    # has a rig) a corner 6 px off stands out, and no true corner does.
    board, rig = paper.board, paper.rig
    for pose in paper.poses[:3]:
        px = rig.project(pose.transform(board.points)).pixels + rng.normal(0.0, 0.03, (board.n, 2))
        k = int(rng.integers(board.n))
        angle = rng.uniform(0, 2 * np.pi)
        bad = px.copy()
        bad[k] += 6.0 * np.array([np.cos(angle), np.sin(angle)])
        tol = np.full((board.rows, board.cols), DetectorSettings().grid_tol_px)
        usable = np.ones((board.rows, board.cols), dtype=bool)
        for pixels, expected in ((px, []), (bad, [k])):
            est = estimate_pose(rig, board, pixels)
            model = rig.project(est.pose.transform(board.points)).pixels
            out = detect.grid_outliers((pixels - model).reshape(board.rows, board.cols, 2), usable, tol)
            assert np.flatnonzero(out).tolist() == expected


def test_grid_outliers_without_a_rig(paper, rng):
    # On the raw pixels, with the spacing-relative tolerance the detector uses without a rig.
    board = paper.board
    grid = paper.rig.project(paper.poses[2].transform(board.points)).pixels.reshape(board.rows, board.cols, 2)
    grid = grid + rng.normal(0.0, 0.03, grid.shape)
    settings = DetectorSettings()
    tol = np.maximum(settings.grid_tol * detect.local_spacing(grid), settings.grid_tol_px)
    usable = np.ones((board.rows, board.cols), dtype=bool)
    assert not detect.grid_outliers(grid, usable, tol).any()
    for r, c in [(2, 3), (5, 7), (0, 4)]:
        bad = grid.copy()
        bad[r, c] += 3.0 * tol[r, c] * np.array([0.6, -0.8])
        out = detect.grid_outliers(bad, usable, tol)
        assert out[r, c] and out.sum() == 1


def test_damaged_corner_is_rejected(paper, paper_views):
    # The pattern inside a 5 px disc around one corner is replaced by the same pattern
    # 5 px away, as where the mirror's edge cuts a corner: that corner must go, the
    # others must stay accurate.
    _, image, true_px = paper_views[0]
    k = 20
    v, u = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    disc = np.hypot(u - true_px[k, 0], v - true_px[k, 1]) < 5.0
    damaged = image.copy()
    damaged[disc] = np.roll(image, (4, 3), axis=(0, 1))[disc]
    det = detect_corners(imaging.to_uint8(damaged), paper.board, paper.rig)
    assert det.found and det.n_found == paper.board.n - 1
    assert det.flags[k] & CornerFlag.rejected() and np.isnan(det.corners_px[k]).all()
    err = np.delete(_errors(det, true_px), k)
    assert err.mean() < MEAN_PX and err.max() < MAX_PX


def test_misplaced_corner_is_recovered(paper, paper_views, monkeypatch):
    # SB misplaces corners at the edge of strongly bent boards by 5-15 px (far_small
    # scene). Feed the detector such an SB result: the corner must come back, accurate.
    pose, image, true_px = paper_views[1]
    board = paper.board
    sb_grid = true_px.reshape(board.rows, board.cols, 2).copy()
    sb_grid += np.random.default_rng(3).normal(0.0, 0.3, sb_grid.shape)
    sb_grid[0, 0] += [7.0, -5.0]
    monkeypatch.setattr(detect, "_find_sb", lambda img, b, flip=True: sb_grid.copy())
    det = detect_corners(imaging.to_uint8(image), board, paper.rig)
    assert det.found and det.n_found == board.n
    assert det.flags[0] == CornerFlag.DETECTED | CornerFlag.REFINED | CornerFlag.PREDICTED
    err = _errors(det, true_px)
    assert err.mean() < MEAN_PX and err.max() < MAX_PX


def test_strongly_bent_board():
    # far_small: a 25 mm mirror seen at f = 7500 px bends the 8x5 board's lines hard.
    scene = load_scene(SCENES / "far_small.toml")
    pose = scene.poses[13]
    image = imaging.to_uint8(imaging.render_view(scene.rig, scene.board, pose))
    true_px = scene.rig.project(pose.transform(scene.board.points)).pixels
    det = detect_corners(image, scene.board, scene.rig)
    assert det.found and det.n_found == scene.board.n and det.ordering == "flip+colour"
    err = _errors(det, true_px)
    assert err.mean() < MEAN_PX and err.max() < MAX_PX


def test_image_problems_give_reasons(paper):
    board, rig = paper.board, paper.rig
    w, h = paper.camera.size
    cases = [
        ("no contrast", np.full((h, w), 128, dtype=np.uint8), rig),
        ("no chessboard found", np.random.default_rng(1).integers(0, 256, (240, 320)).astype(np.uint8), None),
        ("the camera's is", np.zeros((h // 2, w // 2), dtype=np.uint8), rig),
        ("non-finite", np.full((h, w), np.nan), rig),
    ]
    for words, image, with_rig in cases:
        det = detect_corners(image, board, with_rig)
        assert not det.found and words in det.reason and det.n_found == 0
        assert np.isnan(det.corners_px).all() and det.corners_px.shape == (board.n, 2)
    with pytest.raises(ValueError, match="image"):
        detect_corners(np.zeros((h, w, 2)), board, rig)


def test_dataset_failures_and_round_trip(paper, paper_views, tmp_path, capfd):
    board, rig = paper.board, paper.rig
    pose, image, true_px = paper_views[0]
    views = [truth.view_truth(rig, board, paper.poses[i], i) for i in range(5)]
    truth.write_truth(tmp_path, paper, views, variant="tests/imaging.py")
    good = imaging.to_uint8(image)
    cv2.imwrite(str(tmp_path / views[0].image), good)
    cv2.imwrite(str(tmp_path / views[1].image), np.full_like(good, 200))
    (tmp_path / views[2].image).write_bytes(b"not a png at all")
    cv2.imwrite(str(tmp_path / views[4].image), good[:480, :640])  # views[3]'s image is missing

    capfd.readouterr()
    result = detect_dataset(tmp_path, progress=False)
    assert [v.found for v in result.views] == [True, False, False, False, False]
    reasons = [v.reason for v in result.views]
    assert "no contrast" in reasons[1] and "cannot read" in reasons[2]
    assert "missing" in reasons[3] and "camera's is" in reasons[4]
    # The unreadable and the missing image are reasons, not OpenCV warnings on stderr.
    err = capfd.readouterr().err
    assert "findDecoder" not in err and "WARN" not in err and "libpng" not in err, err
    np.testing.assert_array_less(_errors(result.views[0], true_px), MAX_PX)

    data = json.loads((tmp_path / detect.DETECTIONS_FILE).read_text())
    assert data["views"][1]["corners_px"] == [None] * board.n
    assert data["flag_bits"]["REJECTED_GRID"] == int(CornerFlag.REJECTED_GRID)
    back = load_detections(tmp_path)
    assert back.board == board and len(back.views) == 5
    for a, b in zip(result.views, back.views):
        assert (a.id, a.image, a.found, a.reason, a.ordering, a.n_found) == (b.id, b.image, b.found, b.reason, b.ordering, b.n_found)
        np.testing.assert_array_equal(a.corners_px, b.corners_px)
        np.testing.assert_array_equal(a.initial_px, b.initial_px)
        np.testing.assert_array_equal(a.flags, b.flags)
        assert a.pose == b.pose and np.isclose(a.time_s, b.time_s)
    assert not list(tmp_path.glob(".*.tmp"))


def test_folder_of_images_with_a_scene(paper, paper_views, tmp_path):
    _, image, true_px = paper_views[1]
    cv2.imwrite(str(tmp_path / "IMG_0001.png"), imaging.to_uint8(image))
    (tmp_path / "notes.txt").write_text("not an image")
    result = detect_dataset(tmp_path, scene=SCENES / "paper.toml", progress=False)
    assert [v.id for v in result.views] == ["IMG_0001"] and result.views[0].found
    assert _errors(result.views[0], true_px).max() < MAX_PX


def test_command_line(paper, paper_views, tmp_path, capfd):
    parser = argparse.ArgumentParser()
    detect.add_arguments(parser)
    assert detect.run(parser.parse_args([str(tmp_path), "--quiet"])) == 2
    assert "truth.json" in capfd.readouterr().err
    args = parser.parse_args([str(tmp_path), "--scene", str(SCENES / "paper.toml"), "--quiet"])
    # No board found at all: exit 1, every view's reason, and no OpenCV warnings.
    png = cv2.imencode(".png", imaging.to_uint8(paper_views[2][1]))[1].tobytes()
    (tmp_path / "a.png").write_bytes(png[:1000])
    assert detect.run(args) == 1
    out, err = capfd.readouterr()
    assert "0/1 boards found" in out and "a: not found: cannot read the image file" in out
    assert "no board found" in err and "WARN" not in err and "libpng" not in err, err
    (tmp_path / "a.png").write_bytes(png)
    assert detect.run(args) == 0
    assert "1/1 boards found" in capfd.readouterr().out
    path = tmp_path / detect.DETECTIONS_FILE
    good = path.read_bytes()
    assert load_detections(path).views[0].found
    # A run that finds fewer boards keeps the better file, and says so.
    (tmp_path / "a.png").write_bytes(png[:1000])
    assert detect.run(args) == 1
    err = capfd.readouterr().err
    assert f"{path}: kept, it has 1/1 boards found and this run 0/1" in err, err
    assert path.read_bytes() == good


def test_folder_ids_must_be_unique(paper_views, tmp_path):
    # a.png and a.tif would both be view "a": rejected, naming both files.
    image = imaging.to_uint8(paper_views[0][1])
    cv2.imwrite(str(tmp_path / "a.png"), image)
    cv2.imwrite(str(tmp_path / "a.tif"), image)
    with pytest.raises(ValueError, match=r"a\.png and a\.tif both give view id 'a'"):
        detect_dataset(tmp_path, scene=SCENES / "paper.toml", progress=False)


@pytest.fixture
def detections_file(tmp_path):
    """A detections.json of two views written by the detector (no board in either)."""
    for name in ("v1.png", "v2.png"):
        cv2.imwrite(str(tmp_path / name), np.full((960, 1280), 128, dtype=np.uint8))
    detect_dataset(tmp_path, scene=SCENES / "paper.toml", progress=False)
    path = tmp_path / detect.DETECTIONS_FILE
    return path, json.loads(path.read_text())


@pytest.mark.parametrize("change, message", [
    (lambda d: d["board"].update(cols=-9), "board.cols: must be an integer >= 2, got -9"),
    (lambda d: d["views"][1].update(id=d["views"][0]["id"]),
     "views: view id 'v1' is listed more than once (views[0], views[1])"),
    (lambda d: d["views"][0].pop("flags"), "views[0]: missing field 'flags'"),
    (lambda d: d["views"][1].update(flags=[1.5] * 48), "views[1].flags: expected 48 integers in 0..255"),
    (lambda d: d.update(views={}), "views: expected a list of views, got {}"),
])
def test_malformed_detections_name_the_file_and_field(detections_file, change, message):
    path, doc = detections_file
    assert len(load_detections(path).views) == 2
    change(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError) as info:
        load_detections(path)
    assert str(info.value) == f"{path}: {message}"


def test_top_level_list_is_a_clear_error(tmp_path):
    path = tmp_path / detect.DETECTIONS_FILE
    path.write_text("[]")
    with pytest.raises(ValueError) as info:
        load_detections(path)
    assert str(info.value) == f"{path}: expected a JSON object (a {detect.FORMAT} file), got a JSON list"
