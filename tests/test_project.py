"""Forward projection geometry (spherecat.model.project): the closed form against

- the mpmath Fermat brute force of spherecat.model.reference (no shared code), on stress
  sets: random off-axis mirrors, near-axis, grazing at the rim, near-surface, far
  (1e6 .. 1e12 mm), and points around and behind the camera;
- the paper's Eq. (6) in the paper's own frame, solved here with np.roots;
- the reflection law and visibility conditions written out here;
- central finite differences and the scale identity for the Jacobians.
"""

import numpy as np
import pytest

import spherecat as sc
import spherecat.model.project as project
from spherecat.model.arrays import FP_CHUNK
from spherecat.model.project import Status, reflection_points
from spherecat.model.reference import project_reference

from conftest import paper_camera
from numdiff import central_difference


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perp(axis, rng, n):
    return _unit(np.cross(axis, rng.normal(size=(n, 3))))


def _random_mirror(rng):
    """A mirror within 30 degrees of the optical axis, 1.2 to 20 radii away."""
    r = rng.uniform(5.0, 200.0)
    k = r * 10.0 ** rng.uniform(np.log10(1.2), np.log10(20.0))
    tilt = np.radians(rng.uniform(0.0, 30.0))
    azim = rng.uniform(0.0, 2 * np.pi)
    axis = np.array([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), np.cos(tilt)])
    return sc.SphericalMirror(k * axis, r)


def stress_sets(mirror, rng, n):
    """Named (n, 3) point sets that stress the closed form."""
    c, r = mirror.center, mirror.radius
    k = np.linalg.norm(c)
    a = c / k
    out = {}
    # Near the mirror axis, on the camera side and behind the camera.
    lam = rng.uniform(-3.0, 0.99 * (k - r) / k, n) * k
    eps = 10.0 ** rng.uniform(-16, -3, n)
    out["near_axis"] = lam[:, None] * a + ((np.abs(lam) + 1.0) * eps)[:, None] * _perp(a, rng, n)
    # Just outside the shadow cone behind the mirror: rays that graze the rim.
    alpha = np.arcsin(r / k) + 10.0 ** rng.uniform(-12, -3, n)
    dist = rng.uniform(1.2, 10.0, n) * k
    out["grazing"] = dist[:, None] * (np.cos(alpha)[:, None] * a
                                      + np.sin(alpha)[:, None] * _perp(a, rng, n))
    # Just above the surface, on the half of the ball that faces the camera.
    nrm = _unit(rng.normal(size=(n, 3)))
    nrm[nrm @ a > 0] *= -1
    out["near_surface"] = c + (r * (1.0 + 10.0 ** rng.uniform(-12, -2, n)))[:, None] * nrm
    # Far away, in every direction.
    out["far"] = (10.0 ** rng.uniform(6, 12, n))[:, None] * _unit(rng.normal(size=(n, 3)))
    # Around the camera, in front and behind it.
    out["around_camera"] = ((10.0 ** rng.uniform(-3, 2.5, n))[:, None]
                            * _unit(rng.normal(size=(n, 3))))
    return out


@pytest.fixture(scope="module")
def stress_results():
    """Closed form and brute force on every stress set of four mirrors."""
    rng = np.random.default_rng(7)
    cam = paper_camera()
    mirrors = [sc.SphericalMirror((-1.9, -8.6, 284.3), 50.0)]
    mirrors += [_random_mirror(rng) for _ in range(3)]
    rows = []
    calls = []
    original = project._bracketed

    def counting(R, *args):
        calls.append(R.size)
        return original(R, *args)

    project._bracketed = counting
    try:
        for mirror in mirrors:
            for name, pts in stress_sets(mirror, rng, 14).items():
                rows.append((name, mirror, pts, reflection_points(pts, mirror),
                             project_reference(pts, cam, mirror)))
    finally:
        project._bracketed = original
    return cam, rows, sum(calls)


@pytest.mark.parametrize("name", ["near_axis", "grazing", "near_surface", "far",
                                  "around_camera"])
def test_stress_sets_against_brute_force(stress_results, name):
    cam, rows, _ = stress_results
    n_visible = 0
    for set_name, mirror, pts, got, ref in rows:
        if set_name != name:
            continue
        np.testing.assert_array_equal(got.status, ref.status)
        vis = got.status == Status.VISIBLE
        n_visible += vis.sum()
        has = (got.status == Status.VISIBLE) | (got.status == Status.BEHIND_CAMERA)
        assert np.abs(got.point[has] - ref.reflection[has]).max(initial=0) <= 1e-12 * mirror.radius
        err = np.linalg.norm(cam.project(got.point[vis]).pixels - ref.pixels[vis], axis=-1)
        assert err.max(initial=0) <= 1e-10
        assert np.isnan(got.point[~has]).all()
    assert n_visible > 0


def test_closed_form_needs_no_fallback_on_stress_sets(stress_results):
    """Every stress point is solved by the quartic; the arc search is only a net."""
    assert stress_results[2] == 0


def test_fallback_alone_matches_brute_force(monkeypatch, rng):
    """Force the bracketed visible-arc solver for every point: it must agree too."""
    monkeypatch.setattr(project, "_closed_form", lambda R, *a: np.full(R.shape, np.nan))
    cam = paper_camera()
    mirror = _random_mirror(rng)
    pts = np.concatenate(list(stress_sets(mirror, rng, 6).values()))
    got = reflection_points(pts, mirror)
    ref = project_reference(pts, cam, mirror)
    np.testing.assert_array_equal(got.status, ref.status)
    has = np.isfinite(ref.reflection[:, 0])
    assert np.abs(got.point[has] - ref.reflection[has]).max() <= 1e-12 * mirror.radius


def _paper_eq6_reflection(X, c, r):
    """The paper's recipe in its own frame, solved with np.roots.

    Frame: origin X/2, x along OX, z along X x c, y = z x x, scaled by s = |X|/2 so that
    O = (-1, 0), X = (1, 0), c = (a, b), R = r/s; S = c + R (cos th, sin th), t = tan(th/2).
    Of the real roots, keep the one that faces O and X.
    """
    s = np.linalg.norm(X) / 2
    ex = X / (2 * s)
    ez = _unit(np.cross(X, c))
    ey = np.cross(ez, ex)
    a, b = (c - X / 2) @ ex / s, (c - X / 2) @ ey / s
    R = r / s
    coeffs = [b * R - a * b, 2 * (a * R + b * b - a * a + 1), 6 * a * b,
              2 * (a * R - b * b + a * a - 1), -(b * R + a * b)]
    found = []
    for t in np.roots(coeffs):
        if abs(t.imag) > 1e-9 * (1 + abs(t)):
            continue
        th = 2 * np.arctan(t.real)
        S2 = np.array([a + R * np.cos(th), b + R * np.sin(th)])
        S = X / 2 + s * (S2[0] * ex + S2[1] * ey)
        n = (S - c) / r
        if n @ (-S) > 0 and n @ (X - S) > 0:
            found.append(S)
    assert len(found) == 1
    return found[0]


def test_matches_papers_equation_6(rng):
    """Away from the axis and at moderate range the paper's own recipe (with the
    scaled radius) is accurate enough to check that this is the same quartic."""
    for _ in range(4):
        mirror = _random_mirror(rng)
        c, r = mirror.center, mirror.radius
        pts = rng.normal(size=(40, 3)) * 3 * np.linalg.norm(c)
        got = reflection_points(pts, mirror)
        ang = np.arccos(np.clip(_unit(pts) @ _unit(c), -1, 1))
        use = (got.status == Status.VISIBLE) & (ang > 0.05)
        assert use.sum() >= 10
        for X, S in zip(pts[use], got.point[use]):
            assert np.abs(_paper_eq6_reflection(X, c, r) - S).max() <= 1e-7 * r


def test_reflection_law_and_visibility_at_every_visible_point(rng):
    for _ in range(5):
        mirror = _random_mirror(rng)
        c, r = mirror.center, mirror.radius
        k = np.linalg.norm(c)
        pts = rng.normal(size=(4000, 3)) * k * 10.0 ** rng.uniform(-1, 1, (4000, 1))
        got = reflection_points(pts, mirror)
        vis = got.status == Status.VISIBLE
        S, X = got.point[vis], pts[vis]
        n = (S - c) / r
        assert np.abs(np.linalg.norm(S - c, axis=-1) - r).max() <= 1e-13 * k
        u_o, u_x = _unit(-S), _unit(X - S)
        # Angle of incidence = angle of reflection, in the plane of the normal.
        assert np.abs(np.cross(u_o + u_x, n)).max() <= 1e-10
        assert np.abs(np.sum(np.cross(u_o, u_x) * n, axis=-1)).max() <= 1e-10
        assert np.all(np.sum(n * -S, axis=-1) > 0) and np.all(np.sum(n * (X - S), axis=-1) > 0)
        assert np.all(S[:, 2] > 0)


def test_statuses_match_independent_predicates(rng):
    for _ in range(3):
        mirror = _random_mirror(rng)
        c, r = mirror.center, mirror.radius
        k = np.linalg.norm(c)
        pts = c + rng.normal(size=(150, 3)) * k
        got = reflection_points(pts, mirror)
        inside = np.linalg.norm(pts - c, axis=-1) <= r
        np.testing.assert_array_equal(got.status == Status.INSIDE_MIRROR, inside)
        for X, st in zip(pts[~inside], got.status[~inside]):
            margin = np.linalg.norm(np.outer(np.linspace(0, 1, 20001), X) - c, axis=-1).min() - r
            if abs(margin) < 1e-6 * k:
                continue  # too close to the shadow boundary for a sampled segment
            assert (st == Status.OCCLUDED) == (margin < 0)


def test_constructed_statuses():
    m = sc.SphericalMirror((0.0, 0.0, 300.0), 50.0)
    vertex = (0.0, 0.0, 250.0)
    pts = {
        "front": ((40.0, -30.0, 150.0), Status.VISIBLE),
        "camera_centre": ((0.0, 0.0, 0.0), Status.VISIBLE),
        "axis_front": ((0.0, 0.0, 120.0), Status.VISIBLE),
        "axis_behind_camera": ((0.0, 0.0, -500.0), Status.VISIBLE),
        "centre": ((0.0, 0.0, 300.0), Status.INSIDE_MIRROR),
        "inside": ((10.0, 20.0, 290.0), Status.INSIDE_MIRROR),
        "surface": ((0.0, 30.0, 340.0), Status.INSIDE_MIRROR),
        "axis_behind_mirror": ((0.0, 0.0, 400.0), Status.OCCLUDED),
        "shadow": ((5.0, -8.0, 1e4), Status.OCCLUDED),
        "nan": ((np.nan, 0.0, 100.0), Status.INVALID_INPUT),
        "inf": ((0.0, -np.inf, 100.0), Status.INVALID_INPUT),
    }
    got = reflection_points(np.array([p for p, _ in pts.values()]), m)
    for (name, (_, want)), st in zip(pts.items(), got.status):
        assert st == want, name
    names = list(pts)
    for name in ("camera_centre", "axis_front", "axis_behind_camera"):
        assert np.array_equal(got.point[names.index(name)], vertex), name
    assert got.status.dtype == np.int8


def test_behind_camera():
    """A mirror beside the camera: its visible cap reaches behind the image plane."""
    m = sc.SphericalMirror((200.0, 0.0, 30.0), 100.0)
    pts = np.array([[0.0, 0.0, -400.0], [-100.0, 50.0, -300.0], [0.0, 0.0, 400.0]])
    got = reflection_points(pts, m)
    ref = project_reference(pts, paper_camera(), m)
    np.testing.assert_array_equal(got.status, ref.status)
    assert list(got.status) == [Status.BEHIND_CAMERA, Status.BEHIND_CAMERA, Status.VISIBLE]
    assert np.all(got.point[:2, 2] <= 0)
    assert np.abs(got.point - ref.reflection).max() <= 1e-12 * m.radius


def test_chunks_and_shapes(paper_mirror, rng):
    n = 2 * FP_CHUNK + 123
    pts = rng.normal(size=(n, 3)) * 300
    full = reflection_points(pts, paper_mirror)
    idx = rng.choice(n, 25, replace=False)
    ref = project_reference(pts[idx], paper_camera(), paper_mirror)
    np.testing.assert_array_equal(full.status[idx], ref.status)
    has = np.isfinite(ref.reflection[:, 0])
    assert np.abs(full.point[idx][has] - ref.reflection[has]).max() <= 1e-12 * 50
    shaped = reflection_points(pts[:24].reshape(2, 3, 4, 3), paper_mirror, jacobian=True)
    assert shaped.point.shape == (2, 3, 4, 3) and shaped.status.shape == (2, 3, 4)
    assert shaped.d_points.shape == (2, 3, 4, 3, 3) and shaped.d_mirror.shape == (2, 3, 4, 3, 4)
    assert reflection_points([10.0, 0.0, 100.0], paper_mirror).point.shape == (3,)
    for bad in ([1.0, 2.0], np.zeros((3, 4)), 1.0):
        with pytest.raises(ValueError, match="points"):
            reflection_points(bad, paper_mirror)


def _jacobian_points(mirror, rng):
    c, r = mirror.center, mirror.radius
    a = c / np.linalg.norm(c)
    pts = rng.normal(size=(60, 3)) * np.linalg.norm(c)
    pts = pts[reflection_points(pts, mirror).status == Status.VISIBLE][:20]
    # On the axis exactly (collinear up to rounding), near it, and far away.
    extra = [0.5 * (np.linalg.norm(c) - r) * a, -200 * a, -200 * a + 1e-9 * np.cross(a, [1, 0, 0]),
             (0.0, 0.0, 0.0)]
    return np.concatenate([pts, extra])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_jacobians_against_finite_differences(seed):
    rng = np.random.default_rng(seed)
    mirror = sc.SphericalMirror((-1.9, -8.6, 284.3), 50.0) if seed == 0 else _random_mirror(rng)
    pts = _jacobian_points(mirror, rng)
    got = reflection_points(pts, mirror, jacobian=True)
    assert np.all(got.status == Status.VISIBLE)
    assert np.all(np.isfinite(got.d_points)) and np.all(np.isfinite(got.d_mirror))
    for i, X in enumerate(pts):
        h = 1e-5 * max(np.linalg.norm(X), np.linalg.norm(mirror.center))
        num = central_difference(lambda x: reflection_points(x, mirror).point, X, h)
        assert np.abs(num - got.d_points[i]).max() <= 1e-6 * np.abs(num).max()
        num = central_difference(lambda p: reflection_points(X, sc.SphericalMirror.from_params(p)).point,
                  mirror.params, 1e-6 * np.linalg.norm(mirror.center))
        assert np.abs(num - got.d_mirror[i]).max() <= 1e-6 * np.abs(num).max()


def test_jacobians_obey_scale_invariance(rng):
    """Scaling X, c and r by s scales S by s: dS/dX X + dS/dc c + dS/dr r = S."""
    for _ in range(3):
        mirror = _random_mirror(rng)
        pts = np.concatenate([rng.normal(size=(200, 3)) * 500,
                              np.outer([0.3, -2.0], mirror.center)])
        got = reflection_points(pts, mirror, jacobian=True)
        ok = got.status == Status.VISIBLE
        euler = (np.einsum("nij,nj->ni", got.d_points[ok], pts[ok])
                 + got.d_mirror[ok][:, :, :3] @ mirror.center
                 + got.d_mirror[ok][:, :, 3] * mirror.radius)
        assert np.abs(euler - got.point[ok]).max() <= 1e-11 * np.linalg.norm(mirror.center)


def test_jacobians_nan_without_reflection(paper_mirror):
    got = reflection_points([[0.0, 0.0, 284.0], [0.0, 0.0, 1e4], [np.nan, 0, 1]],
                            paper_mirror, jacobian=True)
    assert np.isnan(got.d_points).all() and np.isnan(got.d_mirror).all()


# ------------------------------------------------- overflow: far points (issue 9 item 7)

def _far_points(rng, n):
    """Points from 1e14 mm to float64's limit, in random directions and on the axes."""
    dirs = np.concatenate([_unit(rng.normal(size=(n, 3))), np.eye(3), -np.eye(3),
                           [[1.0, 1.0, 1.0], [-1.0, -0.5, 1.0]]])
    size = 10.0 ** rng.uniform(14, 308, len(dirs))
    size[-2:] = 1e308          # (1e308, 1e308, 1e308) and another beyond |X|^2's range
    size[0] = 1.3e154          # where |X|^2 first overflows
    return dirs * size[:, None]


def test_far_points_beyond_float64_squares_match_brute_force(paper_mirror, rng):
    # Before: beyond ~1.3e154 mm |X|^2 overflowed and the mirror vertex came back
    # VISIBLE; (1e308, 1e308, 1e308) came back BEHIND_CAMERA.
    pts = _far_points(rng, 30)
    got = reflection_points(pts, paper_mirror, jacobian=True)
    ref = project_reference(pts, paper_camera(), paper_mirror)
    np.testing.assert_array_equal(got.status, ref.status)
    assert got.status[-2] == Status.VISIBLE and (got.status == Status.VISIBLE).sum() > 5
    has = np.isfinite(ref.reflection[:, 0])
    assert np.abs(got.point[has] - ref.reflection[has]).max() <= 1e-12 * paper_mirror.radius
    assert np.all(np.isfinite(got.d_points[has])) and np.all(np.isfinite(got.d_mirror[has]))


def test_far_point_jacobians_match_finite_differences(paper_mirror, rng):
    # dS/dX of a point the solver moves along its ray: central differences with steps
    # relative to |X|, so that they are representable at 1e300 mm.
    pts = _far_points(rng, 6)
    got = reflection_points(pts, paper_mirror, jacobian=True)
    for i in np.flatnonzero(got.status == Status.VISIBLE):
        p = pts[i]
        num = central_difference(lambda x: reflection_points(x, paper_mirror).point, p,
                                 np.full(3, 1e-4 * np.abs(p).max()))
        scale = np.abs(num).max()
        assert np.allclose(got.d_points[i], num, rtol=1e-5, atol=1e-5 * scale)


@pytest.mark.parametrize("bad", [[10**400, 0, 0], [[1.0, 2.0, 3.0], [0, 0, -10**309]]])
def test_unrepresentable_points_raise_value_error(paper_mirror, bad):
    # Before: OverflowError from numpy's conversion.
    with pytest.raises(ValueError, match="^points: .*float64"):
        reflection_points(bad, paper_mirror)


@pytest.mark.parametrize("bad", ["abc", [1.0, 2.0, 1j], [True, False, True]])
def test_points_are_not_coerced(paper_mirror, bad):
    with pytest.raises(ValueError, match="^points: "):
        reflection_points(bad, paper_mirror)
