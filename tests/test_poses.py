"""The pose toolkit (spherecat.model.poses) against OpenCV's Rodrigues (rotations and
their Jacobian), 4x4 homogeneous matrices (compose, invert), central differences
(tests/numdiff.py) and exact rays (pose from rays)."""

import subprocess
import sys

import cv2
import numpy as np
import pytest

import spherecat as sc
from numdiff import central_difference
from spherecat.model import poses
from spherecat.model.poses import Pose


def _rotvecs(rng):
    """Random rotation vectors plus the hard cases: zero, tiny, the series switch, near pi."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    special = [np.zeros(3), 1e-12 * axis, 0.99e-4 * axis, 1.01e-4 * axis, 1e-2 * axis, (np.pi - 1e-6) * axis]
    return [*special, *rng.normal(size=(20, 3))]


def _homogeneous(pose):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = pose.R, pose.tvec
    return T


def test_matrix_and_rotvec_match_opencv_rodrigues():
    rng = np.random.default_rng(0)
    vecs = np.array(_rotvecs(rng))
    R = poses.matrix(vecs)
    for v, R_ours in zip(vecs, R):
        R_cv, _ = cv2.Rodrigues(v)
        np.testing.assert_allclose(R_ours, R_cv, atol=1e-14)
    np.testing.assert_allclose(poses.matrix(poses.rotvec(R)), R, atol=1e-14)
    assert poses.matrix(vecs.reshape(2, 13, 3)).shape == (2, 13, 3, 3)


def test_pose_rotation_and_transform_match_opencv():
    rng = np.random.default_rng(0)
    for _ in range(20):
        rvec, tvec = rng.normal(size=3), rng.normal(size=3) * 100
        pose = Pose(rvec, tvec)
        R_cv, _ = cv2.Rodrigues(rvec)
        assert np.allclose(pose.R, R_cv, atol=1e-14)
        pts = rng.normal(size=(4, 5, 3))
        assert np.allclose(pose.transform(pts), np.einsum("ij,...j->...i", R_cv, pts) + tvec, atol=1e-12)
        assert np.allclose(poses.transform(rvec, tvec, pts), pose.transform(pts), atol=1e-12)
        assert np.allclose(Pose.from_matrix(R_cv, tvec).R, R_cv, atol=1e-14)


def test_transform_jacobian_matches_opencv_and_finite_differences():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(7, 3)) * 50
    for rvec in _rotvecs(rng):
        tvec = rng.normal(size=3) * 100
        points, jac = poses.transform(rvec, tvec, pts, jacobian=True)
        assert jac.shape == (7, 3, 6)
        R_cv, dR = cv2.Rodrigues(rvec)  # dR (3, 9): row i is d vec(R) / d rvec_i, row-major
        np.testing.assert_allclose(points, pts @ R_cv.T + tvec, atol=1e-12)
        cv_rot = np.einsum("iab,nb->nai", dR.reshape(3, 3, 3), pts)
        np.testing.assert_allclose(jac[..., :3], cv_rot, atol=1e-9)
        np.testing.assert_array_equal(jac[..., 3:], np.broadcast_to(np.eye(3), (7, 3, 3)))
        if np.linalg.norm(rvec) < np.pi - 1e-3:  # FD steps must not cross the pi wrap
            fd = central_difference(lambda x: poses.transform(x[:3], x[3:], pts), np.r_[rvec, tvec], 1e-6)
            np.testing.assert_allclose(jac, fd, atol=1e-7)


def test_pose_transform_with_jacobian_broadcasts():
    pose = Pose([0.1, -0.2, 0.3], [1.0, 2.0, 300.0])
    pts = np.random.default_rng(2).normal(size=(2, 4, 3))
    out, jac = pose.transform(pts, jacobian=True)
    np.testing.assert_allclose(out, pose.transform(pts), atol=1e-12)
    assert jac.shape == (2, 4, 3, 6)


def test_compose_and_invert_match_homogeneous_matrices():
    rng = np.random.default_rng(3)
    for _ in range(10):
        a = Pose(rng.normal(size=3), rng.normal(size=3) * 100)
        b = Pose(rng.normal(size=3), rng.normal(size=3) * 100)
        np.testing.assert_allclose(_homogeneous(poses.compose(a, b)), _homogeneous(a) @ _homogeneous(b), atol=1e-10)
        np.testing.assert_allclose(_homogeneous(poses.invert(a)), np.linalg.inv(_homogeneous(a)), atol=1e-10)
        ident = poses.compose(a, poses.invert(a))
        np.testing.assert_allclose(ident.rvec, 0.0, atol=1e-12)
        np.testing.assert_allclose(ident.tvec, 0.0, atol=1e-10)


def test_rotation_error_is_the_angle_between_rotations():
    rng = np.random.default_rng(4)
    base = poses.matrix(rng.normal(size=(5, 3)))
    angles = np.array([0.0, 1e-7, 0.3, 2.0, np.pi - 1e-3])
    axes = rng.normal(size=(5, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    turned = np.stack([cv2.Rodrigues(ax * t)[0] for ax, t in zip(axes, angles)]) @ base
    np.testing.assert_allclose(poses.rotation_error(turned, base), angles, atol=1e-12)
    assert poses.rotation_error(base[0], base).shape == (5,)


def test_pose_from_rays_is_exact_for_a_central_camera():
    board = sc.Board(cols=8, rows=6, square=12.0)
    true = Pose([2.9, 0.1, -0.2], [-40.0, -30.0, 250.0])
    X = true.transform(board.points)
    centre = np.array([1.0, -2.0, 3.0])  # all rays from one point: no approximation is made
    est = poses.pose_from_rays(board.points, np.broadcast_to(centre, X.shape), (X - centre) /
                               np.linalg.norm(X - centre, axis=-1, keepdims=True))
    np.testing.assert_allclose(est.R, true.R, atol=1e-9)
    np.testing.assert_allclose(est.tvec, true.tvec, atol=1e-7)
    nan = np.full_like(X, np.nan)
    assert poses.pose_from_rays(board.points, nan, nan) is None


@pytest.mark.parametrize("rvec, tvec, name", [([0, 0], [0, 0, 1], "rvec"), ([0, np.nan, 0], [0, 0, 1], "rvec"),
                                               ([0, 0, 0], [0, np.nan, 1], "tvec"), ([0, 0, 0], [0, 1], "tvec")])
def test_pose_rejects_bad_vectors_naming_the_argument(rvec, tvec, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        Pose(rvec, tvec)


def test_pose_rejects_bad_shapes_naming_the_argument():
    with pytest.raises(ValueError, match="R: expected shape"):
        Pose.from_matrix(np.eye(2), [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="^points:"):
        Pose([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]).transform(np.zeros((4, 2)))


def test_public_pose_is_the_toolkit_and_the_core_model_stays_numpy_only():
    assert sc.Pose is Pose
    code = ("import sys; import spherecat.model.camera, spherecat.model.mirror, spherecat.model.project, "
            "spherecat.model.backproject, spherecat.model.rig; "
            "print(sorted(m for m in ('scipy', 'cv2', 'mitsuba') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_resection_runs_without_opencv():
    # Block cv2 entirely, then fit a pose: the pose toolkit needs only scipy's Rotation.
    code = (
        "import sys, importlib.abc\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path, target=None):\n"
        "        if name == 'cv2' or name.startswith('cv2.'):\n"
        "            raise ImportError('cv2 blocked')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import spherecat as sc\n"
        "from spherecat.calib.resection import estimate_pose\n"
        "K = [[1300.0, 0, 319.5], [0, 1300.0, 239.5], [0, 0, 1]]\n"
        "rig = sc.Rig(sc.Camera(K, None, (640, 480)), sc.SphericalMirror((-1.9, -8.6, 284.3), 50.0))\n"
        "board = sc.Board(cols=9, rows=6, square=20.0)\n"
        "rays = rig.backproject([[330.0, 200.0]])\n"
        "centre = rays.origin[0] + 150.0 * rays.direction[0]\n"
        "pose = sc.Pose([3.0, 0.2, 0.1], centre - sc.Pose([3.0, 0.2, 0.1], [0, 0, 0]).transform(board.center))\n"
        "est = estimate_pose(rig, board, rig.project(pose.transform(board.points)).pixels)\n"
        "print(est.ok, float(abs(est.pose.tvec - pose.tvec).max()) < 1e-6)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "True"]
