"""Ground truth files (spherecat.render.truth) and atomic writes (spherecat.io.atomic).

References: corners in the camera frame from scipy's rotations, corner pixels checked
by back-projecting them (the inverse direction of the forward projection that made
them), the image bounds from the OpenCV pixel convention, and strict JSON parsing.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import stat
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import spherecat as sc
from spherecat.io import atomic, images
from spherecat.render import truth
from spherecat.model.poses import Pose
from spherecat.scene.posegen import board_blocks_reflection
from spherecat.scene.scenefile import SceneError, load_scene, scene_from_dict

SCENES = Path(__file__).resolve().parents[1] / "scenes"


@pytest.fixture(scope="module")
def scene():
    return scene_from_dict({
        "name": "truth_test", "seed": 2,
        "camera": {"width": 640, "height": 480, "fx": 1300.0, "fy": 1310.0, "cx": 321.0, "cy": 238.0,
                   "dist": [-0.02, 0.01, 0.0, 0.0, 0.0]},
        "mirror": {"center": [-1.9, -8.6, 284.3], "radius": 50.0},
        "board": {"cols": 9, "rows": 6, "square": 20.0},
        "views": {"count": 3, "distance": [100.0, 250.0], "max_tilt_deg": 35.0},
    })


def _strict(text):
    def reject(name):
        raise ValueError(f"non-standard JSON constant {name}")
    return json.loads(text, parse_constant=reject)


def test_layout_names():
    assert truth.view_id(7) == "view_007"
    assert truth.image_name(12) == "view_012.png"
    assert truth.exr_name(0) == "view_000.exr"
    assert truth.record_name(3) == "view_003.json"


def test_truth_round_trip_matches_independent_geometry(scene, tmp_path):
    views = [truth.view_truth(scene.rig, scene.board, p, i) for i, p in enumerate(scene.poses)]
    path = truth.write_truth(tmp_path, scene, views, variant="llvm_ad_rgb")
    data = _strict(path.read_text())
    assert data["scene"] == "truth_test" and data["scene_file"] is None and data["variant"] == "llvm_ad_rgb"
    assert data["board"] == {"cols": 9, "rows": 6, "square": 20.0, "border": 1.0}
    assert data["render"]["spp"] == scene.render.spp and data["sensor"]["model"] == scene.sensor.model

    loaded = truth.load_truth(tmp_path)
    np.testing.assert_array_equal(loaded.camera.K, scene.camera.K)
    np.testing.assert_array_equal(loaded.camera.dist, scene.camera.dist)
    np.testing.assert_array_equal(loaded.mirror.center, scene.mirror.center)
    assert loaded.board == scene.board
    for i, (v, pose) in enumerate(zip(loaded.views, scene.poses)):
        assert (v.id, v.image) == (f"view_{i:03d}", f"view_{i:03d}.png")
        R = Rotation.from_rotvec(np.array(pose.rvec)).as_matrix()
        i_idx, j_idx = np.meshgrid(np.arange(9), np.arange(6))
        board_pts = np.stack([i_idx.ravel() * 20.0, j_idx.ravel() * 20.0, np.zeros(54)], axis=-1)
        np.testing.assert_allclose(v.corners_cam, board_pts @ R.T + pose.tvec, atol=1e-9)
        assert v.visible.all()
        # the pixels back-project to rays through the corners
        rays = loaded.rig.backproject(v.corners_px)
        assert rays.valid.all()
        off = v.corners_cam - rays.origin
        miss = np.linalg.norm(off - np.sum(off * rays.direction, -1, keepdims=True) * rays.direction, axis=-1)
        assert miss.max() < 1e-7


def test_hidden_and_out_of_image_corners(scene, tmp_path):
    """A smaller image cuts the generated boards; a board behind the mirror is hidden.
    Corners without a reflection are null and not visible; reflected corners outside
    the image keep their pixel but are not visible."""
    K = scene.camera.K - np.array([[0.0, 0.0, 120.0], [0.0, 0.0, 90.0], [0.0, 0.0, 0.0]])
    cam = sc.Camera(K, dist=scene.camera.dist, size=(400, 300))
    small = dataclasses.replace(scene, camera=cam)
    poses = list(scene.poses) + [Pose([0.0, 0.0, 0.0], [-80.0, -50.0, 600.0])]
    views = [truth.view_truth(small.rig, small.board, p, i) for i, p in enumerate(poses)]
    truth.write_truth(tmp_path, small, views, variant="scalar_rgb")
    data = _strict((tmp_path / "truth.json").read_text())
    loaded = truth.load_truth(tmp_path / "truth.json")
    w, h = cam.size
    seen_null = seen_outside = seen_visible = False
    for raw, v in zip(data["views"], loaded.views):
        for k, px in enumerate(raw["corners_px"]):
            if px is None:
                seen_null = True
                assert not raw["visible"][k] and np.isnan(v.corners_px[k]).all()
                continue
            inside = -0.5 <= px[0] <= w - 0.5 and -0.5 <= px[1] <= h - 0.5
            seen_outside |= not inside
            seen_visible |= raw["visible"][k]
            assert raw["visible"][k] == inside
            rays = loaded.rig.backproject(np.array(px))
            off = v.corners_cam[k] - rays.origin
            assert np.linalg.norm(off - np.dot(off, rays.direction) * rays.direction) < 1e-6
    assert seen_null and seen_outside and seen_visible


def test_explicit_pose_hiding_the_mirror_is_rejected_at_load(tmp_path):
    """Issue 9 item 1: quick.toml with a pose whose board stands between the camera and
    the mirror (rvec 0, tvec [0, 0, 100]; every corner has a reflection) is rejected
    with the file and the field. Independently: the segment from each reflection point
    to the camera centre crosses the board's plane z = 100 inside its outline."""
    text = (SCENES / "quick.toml").read_text().replace("count = 4\n", "")
    text = text.replace("[render]", "[[views.pose]]\nrvec = [0.0, 0.0, 0.0]\ntvec = [0.0, 0.0, 100.0]\n\n[render]")
    path = tmp_path / "blocked.toml"
    path.write_text(text)
    with pytest.raises(SceneError, match=rf"^{re.escape(str(path))}: views\.pose\[0\]: 54 of 54 corners are hidden"
                                         r" by the board itself"):
        load_scene(path)
    # the independent check: each reflection point's segment to the camera centre meets
    # the plane z = 100 at S * 100 / S_z, inside the board's outline (board frame = camera frame - t)
    quick = load_scene(SCENES / "quick.toml")
    S = quick.rig.project(Pose([0.0, 0.0, 0.0], [0.0, 0.0, 100.0]).transform(quick.board.points)).reflection
    on_plane = S[:, :2] * (100.0 / S[:, 2:3])
    lo, hi = quick.board.outline[:, :2].min(axis=0), quick.board.outline[:, :2].max(axis=0)
    assert np.all((on_plane >= lo) & (on_plane <= hi))


@pytest.mark.parametrize("name", ["quick", "paper", "offaxis", "far_small"])
def test_generated_poses_meet_the_truths_rule(name):
    """The generator's cone test keeps the whole board out of the camera's view of the
    mirror, so no generated corner is hidden by its board: the truth's rule never
    removes a corner of a generated view."""
    scene = load_scene(SCENES / f"{name}.toml")
    for pose in scene.poses:
        S = scene.rig.project(pose.transform(scene.board.points)).reflection
        assert not board_blocks_reflection(scene.board, pose, S).any()


def test_load_truth_errors_name_file_and_field(tmp_path):
    with pytest.raises(ValueError, match="missing.json"):
        truth.load_truth(tmp_path / "missing.json")
    bad = tmp_path / "truth.json"
    bad.write_text('{"scene": "x", "camera": {"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "dist": [0, 0, 0, 0, 0],'
                   ' "width": 4, "height": 3}, "mirror": {"center": [0, 0, 100], "radius": 5}}')
    with pytest.raises(ValueError, match=r"truth\.json.*board"):
        truth.load_truth(tmp_path)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="truth.json"):
        truth.load_truth(bad)


def test_atomic_writers(tmp_path):
    grey = np.arange(12, dtype=np.uint16).reshape(3, 4) * 5000
    images.write_png(tmp_path / "g.png", grey)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "g.png"), cv2.IMREAD_UNCHANGED), grey)
    rgb = np.random.default_rng(0).random((5, 6, 3)).astype(np.float32)
    images.write_exr(tmp_path / "c.exr", rgb)
    np.testing.assert_array_equal(images.read_exr(tmp_path / "c.exr"), rgb)
    images.write_exr(tmp_path / "y.exr", rgb[:, :, 0])
    np.testing.assert_array_equal(images.read_exr(tmp_path / "y.exr"), rgb[:, :, 0])
    atomic.write_json(tmp_path / "n.json", {"a": np.array([1.5, np.nan, np.inf]), "b": np.int32(4),
                                            "c": np.array([True, False])})
    assert _strict((tmp_path / "n.json").read_text()) == {"a": [1.5, None, None], "b": 4, "c": [True, False]}
    mode = stat.S_IMODE(os.stat(tmp_path / "n.json").st_mode)
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask
    with pytest.raises(ValueError, match="uint8 or uint16"):
        images.write_png(tmp_path / "f.png", np.zeros((2, 2), np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.exr", "g.png", "n.json", "y.exr"]
