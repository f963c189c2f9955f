"""spherecat.verify.modelcheck on projections with known flaws: each check must measure the
flaw built into a hook (a known pixel offset, points called visible or invalid, a
scaled Jacobian), and the constructed hidden / inside points must be what the
independent brute force and plain geometry say they are."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import spherecat as sc
from spherecat.verify import hooks, modelcheck
from spherecat.model.reference import project_reference

OFFSET = np.array([0.3, 0.4])  # 0.5 px


@pytest.fixture(scope="module")
def rig():
    cam = sc.Camera([[1300.0, 0, 319.5], [0, 1300.0, 239.5], [0, 0, 1]], size=(640, 480))
    return sc.Rig(cam, sc.SphericalMirror((-1.9, -8.6, 284.3), 50.0))


def shifted(rig, points):
    """spherecat's FP moved by OFFSET, returned as a tuple."""
    p = rig.project(points)
    return p.pixels + OFFSET, p.valid


def all_visible(rig, points):
    """A pixel for every point: the FP where it has one, else the image centre."""
    p = rig.project(points)
    pixels = np.where(p.valid[..., None], p.pixels, [319.5, 239.5])
    return pixels, np.ones(p.valid.shape, bool)


def test_invisible_points_are_hidden_and_inside_by_geometry_and_brute_force(rig):
    hidden, inside = modelcheck.invisible_points(rig.mirror, 40, seed=2)
    c, r = rig.mirror.center, rig.mirror.radius
    assert np.all(np.linalg.norm(inside - c, axis=1) < r)
    # the segment from the camera centre to each hidden point passes through the ball
    d = hidden / np.linalg.norm(hidden, axis=1, keepdims=True)
    closest = np.clip(np.sum(d * c, axis=1), 0.0, np.linalg.norm(hidden, axis=1))
    assert np.all(np.linalg.norm(closest[:, None] * d - c, axis=1) < r)
    assert np.all(np.linalg.norm(hidden - c, axis=1) > r)
    ref = project_reference(np.concatenate([hidden, inside]), rig.camera, rig.mirror)
    assert list(ref.status) == [sc.Status.OCCLUDED] * 40 + [sc.Status.INSIDE_MIRROR] * 40


def test_sample_visible_points_are_seen_by_the_brute_force(rig):
    pts = modelcheck.sample_visible_points(rig, 12, seed=4)
    ref = project_reference(pts, rig.camera, rig.mirror)
    assert pts.shape == (12, 3) and np.all(ref.status == sc.Status.VISIBLE)
    assert np.all(rig.camera.in_image(ref.pixels))


def test_round_trip_measures_a_known_offset_and_lost_points(rig):
    own = modelcheck.round_trip(rig, distance=250.0)
    assert own["lost"] == 0 and own["max_px"] <= 1e-10 and own["distance_mm"] == 250.0
    off = modelcheck.round_trip(rig, distance=250.0, project=shifted)
    assert off["lost"] == 0
    assert off["mean_px"] == pytest.approx(0.5, abs=1e-9) and off["max_px"] == pytest.approx(0.5, abs=1e-9)
    none = modelcheck.round_trip(rig, project=lambda rig, points: (rig.project(points).pixels,
                                                                   np.zeros(len(points), bool)))
    assert none["lost"] == none["n_hit"] == own["n_hit"] > 0 and np.isnan(none["max_px"])


def test_visibility_check_counts_points_called_visible(rig):
    own = modelcheck.visibility_check(rig, 200, seed=1)
    assert own == {"false_visible": 0, "hidden_accepted": 0, "hidden_n": 200, "inside_accepted": 0,
                   "inside_n": 200}
    flawed = modelcheck.visibility_check(rig, 200, seed=1, project=all_visible)
    assert flawed["hidden_accepted"] == 200 and flawed["inside_accepted"] == 200
    assert flawed["false_visible"] == 400


def test_reference_check_finds_offset_and_visibility_errors(rig):
    own = modelcheck.reference_check(rig, n=20, seed=6)
    assert own["n"] == 20 and own["n_visible"] == 12
    assert own["disagree"] == 0 and own["status_mismatches"] == 0 and own["max_px"] <= 1e-10
    hook = modelcheck.reference_check(rig, n=20, seed=6, project=hooks.projector())
    assert hook["max_px"] <= 1e-10 and "status_mismatches" not in hook
    off = modelcheck.reference_check(rig, n=20, seed=6, project=shifted)
    assert off["disagree"] == 0 and off["max_px"] == pytest.approx(0.5, abs=1e-9)
    flawed = modelcheck.reference_check(rig, n=20, seed=6, project=all_visible)
    assert flawed["disagree"] == 8  # the 4 hidden and 4 inside points


@pytest.mark.parametrize("which", ["paper_rig", "distorted_rig"])
def test_own_projection_matches_the_brute_force_from_1e_3_mm_to_1e12_mm(request, which):
    res = modelcheck.reference_check(request.getfixturevalue(which), n=40, seed=3, distance=(1e-3, 1e12))
    assert res["n_visible"] == 24 and res["disagree"] == 0 and res["status_mismatches"] == 0
    assert res["max_px"] <= 1e-10


def test_a_projection_object_result_is_accepted(rig):
    """A hook may return rig.project's own Projection (pixels and valid fields)."""
    res = modelcheck.round_trip(rig, project=lambda rig, points: rig.project(points))
    assert res == modelcheck.round_trip(rig)
    with pytest.raises(ValueError, match="project"):
        modelcheck.round_trip(rig, project="default")


class ScaledMirrorJacobian(sc.Rig):
    """spherecat's rig with d_mirror of the FP off by 1 %."""

    def project(self, points, jacobian=False):
        p = super().project(points, jacobian=jacobian)
        return dataclasses.replace(p, d_mirror=p.d_mirror * 1.01) if jacobian else p


def test_jacobian_check_catches_a_one_percent_error(rig):
    own = modelcheck.jacobian_check(rig, n=10, seed=2)
    assert own["max_rel_err"] <= 1e-7 and own["n"] == 13
    wrong = modelcheck.jacobian_check(ScaledMirrorJacobian(rig.camera, rig.mirror), n=10, seed=2)
    assert wrong["mirror_max_rel_err"] == pytest.approx(0.01, rel=1e-3)
    assert wrong["max_rel_err"] == wrong["mirror_max_rel_err"] and wrong["points_max_rel_err"] <= 1e-7


def test_truth_check_is_independent_of_the_projector_that_made_the_truth():
    """model.truth_fp.* used to compare a projector with truth.json's pixels, which the
    same projector made (0 by construction). Against the brute force, a projector that
    is 1 px off is caught even on a truth it made itself, and spherecat's own agrees."""
    from spherecat.render.truth import Truth, view_truth
    from spherecat.scene.scenefile import load_scene

    scene = load_scene(Path(__file__).resolve().parent.parent / "scenes" / "quick.toml")
    views = tuple(view_truth(scene.rig, scene.board, p, i) for i, p in enumerate(scene.poses))
    made_by_shifted = tuple(dataclasses.replace(v, corners_px=v.corners_px + [1.0, 0.0]) for v in views)

    def one_px_off(rig, points):
        p = rig.project(points)
        return p.pixels + np.array([1.0, 0.0]), p.valid

    wrong = modelcheck.truth_check(Truth(scene.name, None, scene.camera, scene.mirror, scene.board, made_by_shifted,
                                         {}), n=12, project=one_px_off)
    own = modelcheck.truth_check(Truth(scene.name, None, scene.camera, scene.mirror, scene.board, views, {}), n=12)
    assert wrong["n"] == own["n"] == 12 and own["n_visible"] > 0
    assert wrong["max_px"] == pytest.approx(1.0, abs=1e-9)
    assert own["max_px"] < 1e-9 and own["disagree"] == 0
