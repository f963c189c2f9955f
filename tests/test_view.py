"""Poses and the pose generator, checked with geometry written here, independently:
ray/ball intersections and the law of reflection for visibility, cv2.projectPoints for
pixels, cv2.Rodrigues for rotations, ray sampling of the mirror cap for occlusion."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from spherecat.scene.scenefile import load_scene
from spherecat.scene.posegen import PoseGenerationError, generate_poses

SCENES = Path(__file__).resolve().parent.parent / "scenes"


@pytest.fixture(scope="module", params=["paper", "offaxis", "far_small", "quick"])
def scene(request):
    return load_scene(SCENES / f"{request.param}.toml")


@pytest.fixture(scope="module")
def paper():
    return load_scene(SCENES / "paper.toml")


def _first_hit(directions, c, r):
    """Distance along unit rays from the origin to their first ball intersection (NaN: miss)."""
    b = directions @ c
    disc = b * b - (c @ c - r * r)
    with np.errstate(invalid="ignore"):
        return np.where(disc >= 0, b - np.sqrt(disc), np.nan)


def _cv_pixels(scene, points_cam):
    K = np.asarray(scene.camera.K, dtype=np.float64)
    dist = np.asarray(scene.camera.dist, dtype=np.float64)
    px, _ = cv2.projectPoints(points_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    return px.reshape(points_cam.shape[:-1] + (2,))


def _limb(scene):
    c, r = np.asarray(scene.mirror.center), float(scene.mirror.radius)
    return c, r, np.arcsin(r / np.linalg.norm(c))


def _angle_from_axis(v, c):
    cos = v @ c / (np.linalg.norm(v, axis=-1) * np.linalg.norm(c))
    return np.arccos(np.clip(cos, -1, 1))


def test_every_corner_is_visible_by_independent_geometry(scene):
    c, r, _ = _limb(scene)
    for pose in scene.poses:
        R, _ = cv2.Rodrigues(pose.rvec)
        pts = scene.board.points @ R.T + pose.tvec
        proj = scene.rig.project(pts)
        S = np.asarray(proj.reflection)
        assert np.all(np.isfinite(S))
        n = (S - c) / r
        assert np.allclose(np.linalg.norm(S - c, axis=-1), r, atol=1e-9)
        # The camera ray towards S meets the ball first at S (S is on the visible cap).
        dist_s = np.linalg.norm(S, axis=-1)
        assert np.allclose(_first_hit(S / dist_s[:, None], c, r), dist_s, atol=1e-7)
        assert np.all(S[:, 2] > 0)
        # Law of reflection, and the corner lies on the outer side of the tangent plane,
        # so the segment S -> X leaves the (convex) ball.
        incoming = S / dist_s[:, None]
        reflected = incoming - 2 * np.sum(incoming * n, axis=-1, keepdims=True) * n
        to_x = (pts - S) / np.linalg.norm(pts - S, axis=-1, keepdims=True)
        assert np.allclose(reflected, to_x, atol=1e-9)
        assert np.all(np.sum((pts - S) * n, axis=-1) > 0)
        assert np.allclose(np.asarray(proj.pixels), _cv_pixels(scene, S), atol=1e-6)


def test_images_stay_inside_the_image_and_the_mirror(scene):
    c, r, limb = _limb(scene)
    width, height = scene.camera.size
    for pose in scene.poses:
        R, _ = cv2.Rodrigues(pose.rvec)
        pattern = np.concatenate([scene.board.points, scene.board.checker_boundary]) @ R.T + pose.tvec
        proj = scene.rig.project(pattern)
        px = _cv_pixels(scene, np.asarray(proj.reflection))
        assert np.all((px >= 0) & (px <= np.array([width - 1, height - 1])))
        corners = np.asarray(proj.reflection)[: scene.board.n]
        assert np.all(_angle_from_axis(corners, c) / limb <= 0.8)


def test_imaged_squares_are_at_least_6_px(scene):
    board = scene.board
    for pose in scene.poses:
        R, _ = cv2.Rodrigues(pose.rvec)
        px = _cv_pixels(scene, np.asarray(scene.rig.project(board.points @ R.T + pose.tvec).reflection))
        grid = px.reshape(board.rows, board.cols, 2)
        along_x = np.linalg.norm(np.diff(grid, axis=1), axis=-1)
        along_y = np.linalg.norm(np.diff(grid, axis=0), axis=-1)
        assert min(along_x.min(), along_y.min()) >= 6.0


def test_poses_are_canonical(scene):
    for pose in scene.poses:
        R, _ = cv2.Rodrigues(pose.rvec)
        assert R[1, 1] >= 0.25


def test_board_clears_the_mirror_and_its_view(scene):
    c, r, limb = _limb(scene)
    rng = np.random.default_rng(1)
    # Camera rays that see the mirror: uniform over the cap of directions within the
    # limb angle, plus a dense ring just inside the limb.
    axis = c / np.linalg.norm(c)
    e1 = np.cross(axis, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    cos_a = rng.uniform(np.cos(limb), 1.0, 20000)
    phi = np.concatenate([rng.uniform(0, 2 * np.pi, 20000), np.linspace(0, 2 * np.pi, 2000)])
    cos_a = np.concatenate([cos_a, np.full(2000, np.cos(limb * 0.99999))])
    sin_a = np.sqrt(1 - cos_a**2)
    rays = cos_a[:, None] * axis + sin_a[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    hit = _first_hit(rays, c, r)
    assert np.all(np.isfinite(hit))
    lo, hi = scene.board.outline.min(axis=0), scene.board.outline.max(axis=0)
    for pose in scene.poses:
        R, _ = cv2.Rodrigues(pose.rvec)
        t, normal = pose.tvec, R[:, 2]
        # The ball does not touch the board rectangle.
        local_c = R.T @ (c - t)
        assert np.linalg.norm(local_c - np.clip(local_c, lo, hi)) > r
        # No camera ray to the mirror crosses the board before reaching the mirror.
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (normal @ t) / (rays @ normal)
        local = (s[:, None] * rays - t) @ R
        crosses = (s > 0) & (s < hit) & np.all((local[:, :2] >= lo[:2]) & (local[:, :2] <= hi[:2]), axis=1)
        assert not crosses.any()
        # The printed face (-z) looks at every corner's reflection point.
        pts = scene.board.points @ R.T + t
        S = np.asarray(scene.rig.project(pts).reflection)
        assert np.all((S - pts) @ -normal > 0)


def test_generation_is_deterministic_in_the_seed(paper):
    args = dict(distance=paper.views.distance, max_tilt_deg=paper.views.max_tilt_deg)
    again = generate_poses(paper.rig, paper.board, paper.views.count, paper.seed, **args)
    assert list(paper.poses) == again
    other = generate_poses(paper.rig, paper.board, paper.views.count, paper.seed + 1, **args)
    assert all(not np.allclose(a.tvec, b.tvec) for a, b in zip(other, again))


def test_poses_are_diverse(scene):
    c, r, _ = _limb(scene)
    axis = c / np.linalg.norm(c)
    e1 = np.cross(axis, [0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.cross(axis, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    count = len(scene.poses)
    azimuth, distance, tilt = [], [], []
    for pose in scene.poses:
        R, _ = cv2.Rodrigues(pose.rvec)
        centre = R @ scene.board.center + pose.tvec
        S = np.asarray(scene.rig.project(centre).reflection)
        d = S / np.linalg.norm(S)
        azimuth.append(np.arctan2(d @ e2, d @ e1))
        distance.append(np.linalg.norm(centre - S))
        tilt.append(np.degrees(np.arccos((centre - S) @ R[:, 2] / distance[-1])))
    gaps = np.diff(np.sort(np.concatenate([azimuth, [min(azimuth) + 2 * np.pi]])))
    assert np.degrees(gaps.max()) <= 2 * 360 / count
    near, far = scene.views.distance
    if count >= 10:
        assert max(distance) - min(distance) >= 0.5 * (far - near)
        assert max(tilt) - min(tilt) >= 0.5 * scene.views.max_tilt_deg
    assert near <= min(distance) and max(distance) <= far
    assert max(tilt) <= scene.views.max_tilt_deg + 1e-9


def test_impossible_request_raises_a_clear_error(paper):
    with pytest.raises(PoseGenerationError, match="view 1 of 3"):
        generate_poses(paper.rig, paper.board, 3, 0, distance=(3000.0, 4000.0))


@pytest.mark.parametrize(
    "kwargs, name",
    [(dict(count=0), "count"), (dict(distance=(0.0, 10.0)), "distance"), (dict(max_tilt_deg=90.0), "max_tilt_deg")],
)
def test_bad_generator_arguments_name_the_argument(paper, kwargs, name):
    args = dict(count=2, seed=0) | kwargs
    with pytest.raises(ValueError, match=f"^{name}:"):
        generate_poses(paper.rig, paper.board, **args)
