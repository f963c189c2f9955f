"""Backward projection geometry (spherecat.model.backproject) against an mpmath ray/sphere
intersection written here, geometric identities, and central finite differences."""

import mpmath
import numpy as np
import pytest

import spherecat as sc
from spherecat.model.backproject import reflect_directions
from numdiff import central_difference

MIRRORS = [
    sc.SphericalMirror((-1.9, -8.6, 284.3), 50.0),      # the paper's
    sc.SphericalMirror((60.0, -35.0, 140.0), 45.0),     # off axis, close
    sc.SphericalMirror((2.0, 1.0, 2000.0), 20.0),       # small and far
]


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _directions_at(mirror, frac, rng):
    """Unit directions at angle frac * (apparent radius of the ball) from its centre."""
    c = mirror.center
    k = np.linalg.norm(c)
    axis = c / k
    perp = _unit(np.cross(axis, rng.normal(size=(len(frac), 3))))
    ang = frac * np.arcsin(mirror.radius / k)
    return np.cos(ang)[:, None] * axis + np.sin(ang)[:, None] * perp


def _mp_reflect(p, c, r):
    """Nearest ray/sphere hit and reflected direction, at 50 digits."""
    with mpmath.workdps(50):
        p = [mpmath.mpf(float(v)) for v in p]
        norm = mpmath.sqrt(sum(v * v for v in p))
        p = [v / norm for v in p]
        c = [mpmath.mpf(float(v)) for v in c]
        r = mpmath.mpf(float(r))
        b = sum(p[i] * c[i] for i in range(3))
        cc = sum(v * v for v in c) - r * r
        t = b - mpmath.sqrt(b * b - cc)
        S = [t * v for v in p]
        n = [(S[i] - c[i]) / r for i in range(3)]
        pn = sum(p[i] * n[i] for i in range(3))
        P = [p[i] - 2 * pn * n[i] for i in range(3)]
        return np.array([float(v) for v in S]), np.array([float(v) for v in P])


@pytest.mark.parametrize("mirror", MIRRORS, ids=["paper", "offaxis", "far"])
def test_against_mpmath(mirror, rng):
    frac = np.concatenate([rng.uniform(0.0, 0.99, 40), [0.0]])
    p = _directions_at(mirror, frac, rng)
    rays = reflect_directions(p, mirror)
    assert rays.valid.all()
    for i in range(len(p)):
        S, P = _mp_reflect(p[i], mirror.center, mirror.radius)
        assert np.abs(rays.origin[i] - S).max() <= 1e-13 * np.linalg.norm(mirror.center)
        assert np.abs(rays.direction[i] - P).max() <= 1e-13


@pytest.mark.parametrize("mirror", MIRRORS, ids=["paper", "offaxis", "far"])
def test_grazing_rays_are_consistent(mirror, rng):
    """Near the rim the hit point is ill-conditioned; S, n and P must still agree:
    S on the ray and on the sphere, P the mirror image of p about the normal at S."""
    frac = 1.0 - 10.0 ** rng.uniform(-12, -2, 60)
    p = _directions_at(mirror, frac, rng)
    rays = reflect_directions(p, mirror)
    assert rays.valid.all()
    S, P = rays.origin, rays.direction
    c, r = mirror.center, mirror.radius
    k = np.linalg.norm(c)
    assert np.abs(np.linalg.norm(S - c, axis=-1) - r).max() <= 1e-13 * k
    assert np.abs(np.cross(S, p)).max() <= 1e-13 * k
    n = _unit(S - c)
    # Reflection law: P - p is along n, |P| = 1, and P leaves the mirror.
    assert np.abs(np.cross(P - p, n)).max() <= 1e-14 * 10
    assert np.abs(np.linalg.norm(P, axis=-1) - 1.0).max() <= 1e-15 * 4
    assert np.all(np.sum(P * n, axis=-1) >= -1e-15)
    # The nearer of the two hits.
    assert np.all(np.linalg.norm(S, axis=-1) <= np.sum(p * c, axis=-1) + 1e-12 * k)


def test_misses_are_invalid_nan(paper_mirror, rng):
    m = paper_mirror
    outside = _directions_at(m, rng.uniform(1.0 + 1e-9, 3.0, 20), rng)
    backwards = -_directions_at(m, rng.uniform(0.0, 0.9, 5), rng)
    p = np.concatenate([outside, backwards, [[np.nan, 0.0, 1.0], [0.0, np.inf, 1.0]]])
    rays = reflect_directions(p, m)
    assert not rays.valid.any()
    assert np.isnan(rays.origin).all() and np.isnan(rays.direction).all()


def test_direction_length_does_not_matter(paper_mirror, rng):
    p = _directions_at(paper_mirror, rng.uniform(0, 0.95, 30), rng)
    a = reflect_directions(p, paper_mirror)
    b = reflect_directions(p * rng.uniform(1e-3, 1e3, (30, 1)), paper_mirror)
    assert np.allclose(a.origin, b.origin, rtol=0, atol=1e-12)
    assert np.allclose(a.direction, b.direction, rtol=0, atol=1e-14)


def test_shapes_and_errors(paper_mirror, rng):
    p = _directions_at(paper_mirror, rng.uniform(0, 0.9, 24), rng).reshape(2, 3, 4, 3)
    rays = reflect_directions(p, paper_mirror, jacobian=True)
    assert rays.origin.shape == (2, 3, 4, 3) and rays.valid.shape == (2, 3, 4)
    assert rays.d_origin_d_direction.shape == (2, 3, 4, 3, 3)
    assert rays.d_direction_d_mirror.shape == (2, 3, 4, 3, 4)
    single = reflect_directions(p[1, 2, 3], paper_mirror)
    assert single.origin.shape == (3,) and single.valid.shape == ()
    for bad in ([1.0, 2.0], np.zeros((4, 2)), 3.0, "abc"):
        with pytest.raises(ValueError, match="directions"):
            reflect_directions(bad, paper_mirror)


@pytest.mark.parametrize("mirror", MIRRORS, ids=["paper", "offaxis", "far"])
def test_jacobians_against_finite_differences(mirror, rng):
    # Not unit length on purpose: the normalisation is part of the derivative.
    p = _directions_at(mirror, np.concatenate([[0.0], rng.uniform(0, 0.95, 12)]), rng) * 1.7
    rays = reflect_directions(p, mirror, jacobian=True)

    def cat(d, m=mirror):
        r = reflect_directions(d, m)
        return np.concatenate([r.origin, r.direction])

    def cat_m(params, d):
        return cat(d, sc.SphericalMirror.from_params(params))

    for i in range(len(p)):
        num = central_difference(cat, p[i], 1e-7)
        ana = np.concatenate([rays.d_origin_d_direction[i], rays.d_direction_d_direction[i]])
        assert np.abs(num - ana).max() <= 1e-6 * np.abs(num).max()
        num = central_difference(lambda q: cat_m(q, p[i]), mirror.params, 1e-5)
        ana = np.concatenate([rays.d_origin_d_mirror[i], rays.d_direction_d_mirror[i]])
        assert np.abs(num - ana).max() <= 1e-6 * np.abs(num).max()


def test_jacobians_nan_where_invalid(paper_mirror):
    rays = reflect_directions([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]], paper_mirror, jacobian=True)
    assert not rays.valid.any()
    for j in (rays.d_origin_d_direction, rays.d_direction_d_direction,
              rays.d_origin_d_mirror, rays.d_direction_d_mirror):
        assert np.isnan(j).all()


@pytest.mark.parametrize("scale", [1e-300, 1e-160, 1e160, 1e300])
def test_directions_of_any_representable_length(scale, rng):
    # Directions whose squared length over- or underflows float64 are still directions.
    mirror = MIRRORS[0]
    p = _directions_at(mirror, rng.uniform(0.0, 0.99, 8), rng) * scale
    rays = reflect_directions(p, mirror, jacobian=True)
    assert rays.valid.all()
    for i in range(len(p)):
        S, P = _mp_reflect(p[i] / scale, mirror.center, mirror.radius)
        assert np.abs(rays.origin[i] - S).max() <= 1e-13 * np.linalg.norm(mirror.center)
        assert np.abs(rays.direction[i] - P).max() <= 1e-13
    assert np.all(np.isfinite(rays.d_origin_d_mirror)) and np.all(np.isfinite(rays.d_direction_d_direction))
