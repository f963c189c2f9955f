"""Board pose from corners through the mirror camera, against the scenes' true poses."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spherecat.calib.resection import estimate_pose
from spherecat.scene.scenefile import load_scene

SCENES = sorted((Path(__file__).resolve().parents[1] / "scenes").glob("*.toml"))


@pytest.fixture(scope="module")
def paper():
    return load_scene(Path(__file__).resolve().parents[1] / "scenes" / "paper.toml")


def true_pixels(scene, pose):
    return scene.rig.project(pose.transform(scene.board.points)).pixels


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_recovers_true_poses_from_exact_pixels(path):
    scene = load_scene(path)
    for pose in scene.poses:
        est = estimate_pose(scene.rig, scene.board, true_pixels(scene, pose))
        assert est.ok, est.message
        assert est.n_used == scene.board.n
        np.testing.assert_allclose(est.pose.R, pose.R, atol=1e-9)
        np.testing.assert_allclose(est.pose.tvec, pose.tvec, atol=1e-7)
        assert est.rms_px < 1e-8 and est.max_px < 1e-8


def test_noisy_pixels_give_the_noise_level(paper):
    rng = np.random.default_rng(4)
    sigma = 0.2
    rms = []
    for pose in paper.poses:
        est = estimate_pose(paper.rig, paper.board, true_pixels(paper, pose) + rng.normal(0, sigma, (paper.board.n, 2)))
        assert est.ok, est.message
        rms.append(est.rms_px)
    # E|e|^2 = 2 sigma^2 (m - 6) / m per corner for a 6-parameter fit to m = 2N residuals.
    n = 2 * paper.board.n
    expected = sigma * np.sqrt(2 * (n - 6) / n)
    assert np.sqrt(np.mean(np.square(rms))) == pytest.approx(expected, rel=0.1)


def test_mask_and_missing_corners(paper):
    pose = paper.poses[2]
    px = true_pixels(paper, pose)
    mask = np.zeros(paper.board.n, dtype=bool)
    mask[::3] = True
    px[5] = np.nan  # a corner the detector rejected
    px[~mask] += 25.0  # corrupt every masked-out corner: they must be ignored
    est = estimate_pose(paper.rig, paper.board, px, mask)
    assert est.ok, est.message
    assert est.n_used == mask.sum()
    np.testing.assert_allclose(est.pose.tvec, pose.tvec, atol=1e-7)
    assert np.isnan(est.residuals_px[~mask]).all()
    assert np.isfinite(est.residuals_px[mask]).all()


def test_too_few_corners_is_a_result_not_an_exception(paper):
    px = true_pixels(paper, paper.poses[0])
    mask = np.zeros(paper.board.n, dtype=bool)
    mask[:3] = True
    est = estimate_pose(paper.rig, paper.board, px, mask)
    assert not est.ok and est.pose is None
    assert "3 usable corners" in est.message
    assert np.isnan(est.residuals_px).all()
    est = estimate_pose(paper.rig, paper.board, np.full((paper.board.n, 2), np.nan))
    assert not est.ok and "0 usable corners" in est.message


def test_pixels_off_the_mirror(paper):
    # Far outside the image, the viewing rays miss the sphere: back-projection is invalid.
    px = np.full((paper.board.n, 2), -1e5) + np.arange(paper.board.n)[:, None]
    est = estimate_pose(paper.rig, paper.board, px)
    assert not est.ok and "back-project onto the mirror" in est.message


def test_wrong_shapes_raise_value_error_naming_the_argument(paper):
    with pytest.raises(ValueError, match="pixels"):
        estimate_pose(paper.rig, paper.board, np.zeros((paper.board.n - 1, 2)))
    with pytest.raises(ValueError, match="mask"):
        estimate_pose(paper.rig, paper.board, np.zeros((paper.board.n, 2)), np.ones(3, dtype=bool))


def test_reversed_order_fits_the_board_turned_by_180_degrees(paper):
    # The 8x6 board is symmetric under a half turn about its centre's normal: the
    # reversed corner order is the same board with P' = (W - X, H - Y, 0).
    board, pose = paper.board, paper.poses[4]
    px = true_pixels(paper, pose)[::-1]
    est = estimate_pose(paper.rig, board, px)
    assert est.ok and est.rms_px < 1e-8
    turn = Rotation.from_rotvec([0, 0, np.pi])
    expected_R = pose.R @ turn.as_matrix()
    expected_t = pose.tvec + pose.R @ (2 * board.center)
    np.testing.assert_allclose(est.pose.R, expected_R, atol=1e-9)
    np.testing.assert_allclose(est.pose.tvec, expected_t, atol=1e-7)


def test_mirrored_order_fits_the_board_seen_from_behind(paper):
    # Handedness flip (i -> cols - 1 - i): the pattern is mirror-symmetric, so it is the
    # board turned about its y axis, P' = (W - X, Y, 0), printed face away from the
    # mirror. Resection cannot tell the two apart by residuals; the face test can.
    board, pose = paper.board, paper.poses[1]
    k = np.arange(board.n).reshape(board.rows, board.cols)[:, ::-1].ravel()
    est = estimate_pose(paper.rig, board, true_pixels(paper, pose)[k])
    assert est.ok and est.rms_px < 1e-8
    flip = Rotation.from_rotvec([0, np.pi, 0]).as_matrix()
    np.testing.assert_allclose(est.pose.R, pose.R @ flip, atol=1e-9)
    np.testing.assert_allclose(est.pose.tvec, pose.tvec + pose.R @ [2 * board.center[0], 0, 0], atol=1e-7)
    reflection = paper.rig.project(pose.transform(board.points)).reflection
    toward_mirror = reflection - est.pose.transform(board.points[k])
    assert np.all(toward_mirror @ est.pose.R[:, 2] > 0)  # the fitted board's -z face looks away
