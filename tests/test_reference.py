"""The brute-force reference (spherecat.model.reference) against constructed ground truth:
pick a reflection point S on the mirror, reflect the camera's ray there by hand, put X
on the reflected ray; the reference must find S again. No spherecat projection code
is used to build the cases."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import spherecat as sc
from spherecat.model.reference import project_reference

from conftest import paper_camera


def _constructed(c, r, normals, lengths):
    """Points X seen at S = c + r n (n facing the camera) along the reflected ray."""
    S = c + r * normals
    p = S / np.linalg.norm(S, axis=-1, keepdims=True)
    P = p - 2 * np.sum(p * normals, axis=-1, keepdims=True) * normals
    return S, S + lengths[:, None] * P


def _facing_normals(c, r, rng, n):
    """Random unit normals whose surface point faces the camera centre."""
    out = []
    while len(out) < n:
        nrm = rng.normal(size=3)
        nrm /= np.linalg.norm(nrm)
        if nrm @ (-(c + r * nrm)) > 1e-3 * r:
            out.append(nrm)
    return np.array(out)


@pytest.mark.parametrize("center, radius", [((-1.9, -8.6, 284.3), 50.0),
                                            ((150.0, -60.0, 200.0), 90.0),
                                            ((3.0, 2.0, 3000.0), 15.0)])
def test_finds_constructed_reflection_points(center, radius, rng):
    c = np.asarray(center)
    normals = _facing_normals(c, radius, rng, 24)
    lengths = radius * 10.0 ** rng.uniform(-9, 10, 24)
    S, X = _constructed(c, radius, normals, lengths)
    ref = project_reference(X, paper_camera(), sc.SphericalMirror(c, radius))
    front = S[:, 2] > 0
    assert np.all(ref.status[front] == sc.Status.VISIBLE)
    assert np.all(ref.status[~front] == sc.Status.BEHIND_CAMERA)
    assert np.abs(ref.reflection - S).max() <= 1e-12 * np.linalg.norm(c)
    assert np.all(ref.law_residual <= 1e-30)


def test_statuses():
    m = sc.SphericalMirror((0.0, 0.0, 300.0), 50.0)
    pts = np.array([[0.0, 0.0, 300.0],        # centre
                    [0.0, 30.0, 340.0],       # on the surface
                    [0.0, 0.0, 351.0],        # right behind the mirror
                    [20.0, -10.0, 5e6],       # far in the shadow
                    [np.inf, 0.0, 1.0],
                    [0.0, 0.0, 0.0],          # the camera centre sees itself at the vertex
                    [0.0, 0.0, -100.0]])
    ref = project_reference(pts, paper_camera(), m)
    assert list(ref.status) == [sc.Status.INSIDE_MIRROR, sc.Status.INSIDE_MIRROR,
                                sc.Status.OCCLUDED, sc.Status.OCCLUDED,
                                sc.Status.INVALID_INPUT, sc.Status.VISIBLE, sc.Status.VISIBLE]
    np.testing.assert_allclose(ref.reflection[5:], [[0, 0, 250.0]] * 2, atol=1e-12, rtol=0)
    assert np.isnan(ref.pixels[:5]).all() and np.isnan(ref.reflection[:5]).all()
    np.testing.assert_allclose(ref.pixels[5], [639.5, 479.5], atol=1e-9, rtol=0)


def test_rejects_bad_shape(paper_mirror):
    with pytest.raises(ValueError, match="points"):
        project_reference(np.zeros((3, 2)), paper_camera(), paper_mirror)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k_over_r=st.floats(1.1, 30.0),
       tilt=st.floats(0.0, 1.2))
def test_property_constructed(seed, k_over_r, tilt):
    rng = np.random.default_rng(seed)
    r = 40.0
    c = r * k_over_r * np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    normals = _facing_normals(c, r, rng, 4)
    S, X = _constructed(c, r, normals, r * 10.0 ** rng.uniform(-6, 8, 4))
    ref = project_reference(X, paper_camera(), sc.SphericalMirror(c, r))
    assert np.abs(ref.reflection - S).max() <= 1e-12 * np.linalg.norm(c)
