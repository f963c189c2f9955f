"""SphericalMirror: construction, validation, immutability."""

import pickle

import numpy as np
import pytest

import spherecat as sc


def test_fields():
    m = sc.SphericalMirror(center=[-1.9, -8.6, 284.3], radius=50)
    assert m.center.dtype == np.float64 and m.center.shape == (3,)
    assert m.center.tolist() == [-1.9, -8.6, 284.3]
    assert m.radius == 50.0 and isinstance(m.radius, float)
    assert m.params.tolist() == [-1.9, -8.6, 284.3, 50.0]


def test_from_params_round_trip():
    m = sc.SphericalMirror.from_params((3.0, -4.0, 120.0, 25.0))
    assert m == sc.SphericalMirror((3.0, -4.0, 120.0), 25.0)
    assert hash(m) == hash(sc.SphericalMirror((3.0, -4.0, 120.0), 25.0))
    assert sc.SphericalMirror.from_params(m.params) == m
    assert m != sc.SphericalMirror((3.0, -4.0, 120.0), 25.5)


def test_immutable():
    m = sc.SphericalMirror((0.0, 0.0, 100.0), 10.0)
    with pytest.raises(AttributeError):
        m.radius = 5.0
    with pytest.raises(ValueError):
        m.center[0] = 1.0
    p = m.params
    p[3] = 99.0
    assert m.radius == 10.0


def test_pickle_and_repr():
    m = sc.SphericalMirror((1.5, -2.0, 300.0), 40.0)
    assert pickle.loads(pickle.dumps(m)) == m
    assert eval(repr(m), {"SphericalMirror": sc.SphericalMirror}) == m


@pytest.mark.parametrize("center, radius, word", [
    ((0, 0, 100), 0.0, "radius"),
    ((0, 0, 100), -5.0, "radius"),
    ((0, 0, 100), np.nan, "radius"),
    ((0, 0, 100), np.inf, "radius"),
    ((0, np.nan, 100), 5.0, "center"),
    ((0, 0, np.inf), 5.0, "center"),
    ((0, 0), 5.0, "center"),
    ((0, 0, 100, 1), 5.0, "center"),
    ((0, 0, 100), (5.0, 6.0), "radius"),
    ((0, 0, 10), 20.0, "inside"),     # camera centre inside the ball
    ((0, 3, 4), 5.0, "inside"),       # camera centre on the sphere
])
def test_rejects(center, radius, word):
    with pytest.raises(ValueError, match=word):
        sc.SphericalMirror(center, radius)


def test_from_params_rejects_shape():
    with pytest.raises(ValueError, match="params"):
        sc.SphericalMirror.from_params((0.0, 0.0, 100.0))


# ------------------------------------- overflow and coercion (issue 9 items 7 and 11)

@pytest.mark.parametrize("center, radius, word", [
    ((1e200, 1e200, 1e200), 1e201, "inside"),     # |c|^2 overflowed: was accepted
    ((1e300, 1e300, 1e300), 1.0, "within"),       # was accepted, project then failed
    ((0.0, 0.0, 1e301), 1.0, "within"),           # was accepted, ZeroDivisionError later
    ((0.0, 0.0, 1e-150), 1e-151, "within"),       # squares underflow
])
def test_rejects_lengths_beyond_float64(center, radius, word):
    with pytest.raises(ValueError, match=word):
        sc.SphericalMirror(center, radius)


def test_inside_test_is_overflow_safe():
    # The largest allowed mirror, with the camera just outside and just inside it.
    c = np.array([1.0, 2.0, 2.0]) / 3.0 * 1e100
    assert sc.SphericalMirror(c, 0.999999e100).radius == 0.999999e100
    with pytest.raises(ValueError, match="inside"):
        sc.SphericalMirror(c, 1.000001e100)


@pytest.mark.parametrize("center, radius, word", [
    ("abc", 5.0, "^center: .*text"),                  # was "could not convert string"
    ((0, 0, 100), "50", "^radius: .*text"),           # was silently 50.0
    ((0, 0, 100), True, "^radius: .*bool"),           # was silently 1.0
    ((0, 0, 100), np.True_, "^radius: .*bool"),
    ((0, 0, True), 0.5, "^center: .*bool"),           # was silently (0, 0, 1)
    ((0, 0, "100"), 5.0, "^center: .*text"),
    ((0, 0, 100 + 1j), 5.0, "^center: .*complex"),
    ((0, 0, 100), 5 + 0j, "^radius: .*complex"),
    ((0, 0, 100), np.complex128(5.0), "^radius: .*complex"),
    ((0, 0, 10**400), 5.0, "^center: .*float64"),    # was OverflowError
])
def test_names_the_wrong_value_and_does_not_coerce(center, radius, word):
    with pytest.raises(ValueError, match=word):
        sc.SphericalMirror(center, radius)
