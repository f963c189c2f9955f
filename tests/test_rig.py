"""Rig: the paper's Section 5 round trip, FP against the brute force through the
camera, Jacobians against finite differences, the distortion fold, shapes and errors,
and hypothesis properties over random rigs."""

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import spherecat as sc
from spherecat.verify import modelcheck

from conftest import PAPER_F


@pytest.mark.parametrize("which", ["paper_rig", "distorted_rig"])
def test_paper_section5_round_trip(request, which):
    """BP every pixel, the point 400 mm along each reflected ray, FP back."""
    rig = request.getfixturevalue(which)
    res = modelcheck.round_trip(rig, distance=400.0)
    assert res["lost"] == 0
    assert res["max_px"] <= 1e-10
    assert res["mean_px"] <= 1e-11
    assert 0.8 < res["hit_fraction"] < 0.85


def test_hit_fraction_matches_ray_sphere_test(paper_rig):
    """Pixels whose viewing ray passes within r of the centre, counted here."""
    u, v = np.meshgrid(np.arange(1280.0), np.arange(960.0))
    p = np.stack([(u - 639.5) / PAPER_F, (v - 479.5) / PAPER_F, np.ones_like(u)], -1)
    p /= np.linalg.norm(p, axis=-1, keepdims=True)
    c, r = paper_rig.mirror.center, paper_rig.mirror.radius
    hits = np.linalg.norm(np.cross(p, c), axis=-1) < r
    res = modelcheck.round_trip(paper_rig)
    assert res["n_hit"] == hits.sum() and res["n_pixels"] == hits.size


@pytest.mark.parametrize("which", ["paper_rig", "distorted_rig"])
def test_project_against_brute_force(request, which):
    rig = request.getfixturevalue(which)
    res = modelcheck.reference_check(rig, n=60, seed=3)
    assert res["status_mismatches"] == 0
    assert res["max_px"] <= 1e-10


@pytest.mark.parametrize("which", ["paper_rig", "distorted_rig"])
def test_jacobians_against_finite_differences(request, which):
    res = modelcheck.jacobian_check(request.getfixturevalue(which), n=30, seed=5)
    for key, value in res.items():
        if key != "n":
            assert value <= 1e-7, key


def test_project_fields(distorted_rig, rng):
    rig = distorted_rig
    rays = rig.backproject(rng.uniform(0, 959, size=(200, 2)))
    pts = np.concatenate([rays.origin[rays.valid] + 300 * rays.direction[rays.valid],
                          [[0.0, 0.0, 284.0], [0.0, 0.0, 1e5], [np.nan, 1.0, 1.0]]])
    proj = rig.project(pts, jacobian=True)
    assert proj.status.dtype == np.int8
    np.testing.assert_array_equal(proj.valid, proj.status == sc.Status.VISIBLE)
    assert list(proj.status[-3:]) == [sc.Status.INSIDE_MIRROR, sc.Status.OCCLUDED,
                                      sc.Status.INVALID_INPUT]
    assert np.isnan(proj.pixels[~proj.valid]).all() and np.isfinite(proj.pixels[proj.valid]).all()
    u, v = proj.pixels[:, 0], proj.pixels[:, 1]
    inside = (u >= -0.5) & (u <= 1279.5) & (v >= -0.5) & (v <= 959.5)
    np.testing.assert_array_equal(proj.in_image, proj.valid & inside)
    for j in (proj.d_points, proj.d_mirror, proj.d_intrinsics):
        assert np.isnan(j[~proj.valid]).all() and np.isfinite(j[proj.valid]).all()
    assert proj.d_points.shape == (len(pts), 2, 3)
    assert proj.d_mirror.shape == (len(pts), 2, 4)
    assert proj.d_intrinsics.shape == (len(pts), 2, 10)


def test_backproject_fields(paper_rig):
    corners = [[0.0, 0.0], [1279.0, 959.0], [639.5, 479.5], [np.nan, 3.0]]
    rays = paper_rig.backproject(corners, jacobian=True)
    assert list(rays.valid) == [False, False, True, False]
    assert np.isnan(rays.origin[~rays.valid]).all() and np.isnan(rays.direction[~rays.valid]).all()
    for name in ("d_origin_d_mirror", "d_direction_d_mirror", "d_origin_d_pixels",
                 "d_direction_d_pixels", "d_origin_d_intrinsics", "d_direction_d_intrinsics"):
        j = getattr(rays, name)
        assert np.isnan(j[~rays.valid]).all() and np.isfinite(j[rays.valid]).all(), name
    assert rays.d_origin_d_pixels.shape == (4, 3, 2)
    assert rays.d_direction_d_intrinsics.shape == (4, 3, 10)
    assert rays.d_origin_d_mirror.shape == (4, 3, 4)


def test_distortion_fold_is_never_a_valid_pixel():
    """A wide-angle barrel lens whose radial fold lies inside the mirror's image."""
    cam = sc.Camera([[500.0, 0, 499.5], [0, 500.0, 499.5], [0, 0, 1]], (-0.6, 0, 0, 0, 0),
                    (1000, 1000))
    rig = sc.Rig(cam, sc.SphericalMirror((0.0, 0.0, 80.0), 50.0))
    rng = np.random.default_rng(11)
    pts = rng.normal(size=(3000, 3)) * 300
    proj = rig.project(pts)
    S = proj.reflection
    seen = (proj.status == sc.Status.VISIBLE) | (proj.status == sc.Status.CAMERA_FOLD)
    radius = np.linalg.norm(S[:, :2] / S[:, 2:], axis=-1)
    fold = 1.0 / np.sqrt(3 * 0.6)          # d(r (1 + k1 r^2))/dr = 0
    folded = proj.status == sc.Status.CAMERA_FOLD
    assert folded.sum() > 50 and proj.valid.sum() > 50
    away = np.abs(radius - fold) > 1e-6
    np.testing.assert_array_equal(folded[seen & away], radius[seen & away] > fold)
    assert np.isnan(proj.pixels[folded]).all() and not proj.in_image[folded].any()
    back = cam.unproject(proj.pixels[proj.valid])
    dirs, ok = back.direction, back.valid
    unit = S[proj.valid] / np.linalg.norm(S[proj.valid], axis=-1, keepdims=True)
    assert ok.all() and np.abs(dirs - unit).max() <= 1e-12


def test_immutable_and_with(paper_rig, distorted_rig):
    with pytest.raises(AttributeError):
        paper_rig.mirror = None
    m2 = sc.SphericalMirror((0.0, 0.0, 300.0), 40.0)
    r2 = paper_rig.with_mirror(m2)
    assert r2.mirror == m2 and r2.camera == paper_rig.camera
    assert paper_rig.mirror != m2
    r3 = paper_rig.with_camera(distorted_rig.camera)
    assert r3 == distorted_rig and hash(r3) == hash(distorted_rig)
    assert pickle.loads(pickle.dumps(distorted_rig)) == distorted_rig
    with pytest.raises(ValueError, match="camera"):
        sc.Rig("camera", m2)
    with pytest.raises(ValueError, match="mirror"):
        sc.Rig(paper_rig.camera, (0, 0, 300, 40))


def test_shapes_and_errors(paper_rig, rng):
    pix = rng.uniform(400, 560, size=(2, 3, 2))
    rays = paper_rig.backproject(pix, jacobian=True)
    assert rays.origin.shape == (2, 3, 3) and rays.valid.shape == (2, 3)
    assert rays.d_direction_d_pixels.shape == (2, 3, 3, 2)
    pts = rays.origin + 100 * rays.direction
    proj = paper_rig.project(pts, jacobian=True)
    assert proj.pixels.shape == (2, 3, 2) and proj.status.shape == (2, 3)
    assert proj.d_points.shape == (2, 3, 2, 3) and proj.d_intrinsics.shape == (2, 3, 2, 10)
    np.testing.assert_allclose(proj.pixels, pix, atol=1e-9, rtol=0)
    one = paper_rig.project(pts[0, 0])
    assert one.pixels.shape == (2,) and one.status.shape == ()
    assert paper_rig.project(pts.tolist()).pixels.shape == (2, 3, 2)
    for bad in ([1.0, 2.0], np.zeros((4, 2)), 5.0):
        with pytest.raises(ValueError, match="points"):
            paper_rig.project(bad)
    for bad in ([1.0, 2.0, 3.0], np.zeros((4, 3)), 5.0):
        with pytest.raises(ValueError, match="pixels"):
            paper_rig.backproject(bad)


def test_public_names():
    for name in ("Camera", "SphericalMirror", "Rig", "Rays", "Projection", "Status"):
        assert hasattr(sc, name)
    assert [s.name for s in sc.Status][:5] == ["VISIBLE", "INSIDE_MIRROR", "OCCLUDED",
                                               "BEHIND_CAMERA", "INVALID_INPUT"]
    assert [int(s) for s in sc.Status][:5] == [0, 1, 2, 3, 4]


# ---------------------------------------------------------------- properties

@st.composite
def rigs(draw):
    """A camera with mild distortion and a mirror somewhere in its field of view."""
    f = draw(st.floats(400.0, 4000.0))
    k1 = draw(st.floats(-0.2, 0.1))
    cam = sc.Camera([[f, 0, 639.5], [0, f, 479.5], [0, 0, 1]], (k1, 0.0, 0.0, 0.0, 0.0),
                    (1280, 960))
    r = draw(st.floats(5.0, 200.0))
    k = r * draw(st.floats(1.2, 20.0))
    tilt = np.radians(draw(st.floats(0.0, 8.0)))
    azim = draw(st.floats(0.0, 2 * np.pi))
    c = k * np.array([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), np.cos(tilt)])
    return sc.Rig(cam, sc.SphericalMirror(c, r))


@settings(max_examples=40, deadline=None)
@given(rig=rigs(), seed=st.integers(0, 2**32 - 1))
def test_property_fp_inverts_bp(rig, seed):
    rng = np.random.default_rng(seed)
    pix = rng.uniform((-0.5, -0.5), (1279.5, 959.5), size=(300, 2))
    rays = rig.backproject(pix)
    dist = 10.0 ** rng.uniform(-2, 9, size=300)
    pts = rays.origin + dist[:, None] * rays.direction
    proj = rig.project(pts[rays.valid])
    assert proj.valid.all()
    assert np.abs(proj.pixels - pix[rays.valid]).max(initial=0) <= 1e-9


@settings(max_examples=30, deadline=None)
@given(rig=rigs(), seed=st.integers(0, 2**32 - 1))
def test_property_bp_of_fp_passes_through_the_point(rig, seed):
    """Every VISIBLE point lies on the reflected ray of its pixel, and the statuses
    of the rest are what the geometry says."""
    rng = np.random.default_rng(seed)
    c, r = rig.mirror.center, rig.mirror.radius
    k = np.linalg.norm(c)
    pts = c + rng.normal(size=(400, 3)) * k * 10.0 ** rng.uniform(-0.5, 1.0, (400, 1))
    proj = rig.project(pts)
    inside = np.linalg.norm(pts - c, axis=-1) <= r
    np.testing.assert_array_equal(proj.status == sc.Status.INSIDE_MIRROR, inside)
    vis = proj.valid
    rays = rig.backproject(proj.pixels[vis])
    assert rays.valid.all()
    off = pts[vis] - rays.origin
    along = np.sum(off * rays.direction, axis=-1)
    miss = np.linalg.norm(off - along[:, None] * rays.direction, axis=-1)
    assert np.all(along > 0)
    assert np.all(miss <= 1e-9 * (np.linalg.norm(off, axis=-1) + k))


def test_far_points_never_give_a_wrong_visible_pixel(distorted_rig, rng):
    # Issue 9 item 7: beyond ~1.3e154 mm the mirror vertex's pixel came back VISIBLE.
    # Far points against the mpmath brute force, through the distorted camera.
    from spherecat.model.reference import project_reference
    dirs = np.concatenate([rng.normal(size=(20, 3)), [[1.0, 1.0, 1.0], [0.5, -0.3, 1.0]]])
    dirs /= np.abs(dirs).max(axis=1, keepdims=True)
    pts = dirs * 10.0 ** rng.uniform(150, 308, (len(dirs), 1))
    pts[-2:] = dirs[-2:] * 1e308
    proj = distorted_rig.project(pts)
    ref = project_reference(pts, distorted_rig.camera, distorted_rig.mirror)
    vis = ref.status == sc.Status.VISIBLE
    assert vis[-2:].all() and vis.sum() > 5
    np.testing.assert_array_equal(proj.valid, vis)
    assert np.abs(proj.pixels[vis] - ref.pixels[vis]).max() <= 1e-9


@pytest.fixture(scope="module")
def rational_rig(paper_mirror):
    """The paper's rig through an 8-term (rational) lens, as OpenCV calibrates one."""
    K = [[PAPER_F, 0.0, 639.5], [0.0, PAPER_F, 479.5], [0.0, 0.0, 1.0]]
    dist = (-0.25, 0.07, 1e-3, -5e-4, -0.01, 0.05, 0.01, 0.002)
    return sc.Rig(sc.Camera(K, dist, (1280, 960)), paper_mirror)


def test_rational_rig_against_brute_force_and_finite_differences(rational_rig):
    # Issue 11 item 3: every Jacobian of the rig, the 13 intrinsics included.
    assert modelcheck.reference_check(rational_rig, n=40, seed=4)["max_px"] <= 1e-10
    res = modelcheck.jacobian_check(rational_rig, n=20, seed=6)
    for key, value in res.items():
        if key != "n":
            assert value <= 1e-7, key
    proj = rational_rig.project(rational_rig.backproject([[900.0, 300.0]]).origin * 2.0, jacobian=True)
    assert proj.d_intrinsics.shape == (1, 2, 13)
    assert rational_rig.backproject([[900.0, 300.0]], jacobian=True).d_origin_d_intrinsics.shape == (1, 3, 13)
