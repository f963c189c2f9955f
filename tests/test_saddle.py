"""Saddle-point corner refinement against analytically known X-junctions.

The reference images are made here, independently of the refinement: each pixel is the
area average of an exact pattern (two straight edges through a known centre, or a
checkerboard mapped by a known homography), estimated with 16 x 16 samples per pixel,
which places the pattern's corners to about 3e-3 px.
"""

import numpy as np
import pytest
from scipy import ndimage

from spherecat.calib.saddle import SaddleStatus, refine_saddle

SUB = 16


def _pixel_samples(shape):
    h, w = shape
    axis = (np.arange(SUB) + 0.5) / SUB - 0.5
    v, u = np.mgrid[0:h, 0:w].astype(float)
    return u[..., None, None] + axis[None, None, None, :], v[..., None, None] + axis[None, None, :, None]


def x_junction(shape, centre, angle1, angle2, dark=0.1, light=0.9):
    """Area-averaged image of two straight edges at angles angle1, angle2 through centre."""
    u, v = _pixel_samples(shape)
    x, y = u - centre[0], v - centre[1]
    s1 = np.cos(angle1) * y - np.sin(angle1) * x
    s2 = np.cos(angle2) * y - np.sin(angle2) * x
    return np.where(s1 * s2 > 0, light, dark).mean(axis=(-1, -2))


def homography_board(shape, H, dark=0.1, light=0.9):
    """Area-averaged image of the unit checkerboard (squares of side 1) mapped by H."""
    u, v = _pixel_samples(shape)
    Hinv = np.linalg.inv(H)
    w = Hinv[2, 0] * u + Hinv[2, 1] * v + Hinv[2, 2]
    x = (Hinv[0, 0] * u + Hinv[0, 1] * v + Hinv[0, 2]) / w
    y = (Hinv[1, 0] * u + Hinv[1, 1] * v + Hinv[1, 2]) / w
    return np.where((np.floor(x) + np.floor(y)) % 2 == 0, dark, light).mean(axis=(-1, -2))


def _junctions(rng, count, size=56):
    for _ in range(count):
        centre = np.full(2, size / 2) + rng.uniform(-0.5, 0.5, 2)
        a1 = rng.uniform(0, np.pi)
        a2 = a1 + rng.uniform(0.3, 0.7) * np.pi  # 54-126 degrees: sheared junctions
        dark, light = (0.1, 0.9) if rng.random() < 0.5 else (0.9, 0.1)
        yield centre, x_junction((size, size), centre, a1, a2, dark, light)


@pytest.mark.parametrize("half_window, blur, tol_mean, tol_max", [
    (3.0, 0.0, 0.015, 0.03),
    (5.0, 0.0, 0.01, 0.02),
    (5.0, 1.0, 0.01, 0.02),
    (8.0, 1.5, 0.01, 0.02),
])
def test_straight_junctions(rng, half_window, blur, tol_mean, tol_max):
    errors = []
    for centre, image in _junctions(rng, 12):
        if blur:
            image = ndimage.gaussian_filter(image, blur)
        start = centre + rng.uniform(-1.0, 1.0, 2)
        fit = refine_saddle(image, start[None], half_window, gradient=np.zeros((1, 2)))
        assert fit.status[0] == SaddleStatus.OK
        errors.append(np.hypot(*(fit.points[0] - centre)))
    errors = np.array(errors)
    assert errors.mean() < tol_mean and errors.max() < tol_max, errors


def test_perspective_board_corners(rng):
    # A checkerboard under a strong homography: sheared, foreshortened squares of about
    # 7.5-10 px high, their neighbouring edges inside the window as on a real board.
    H = np.array([[12.0, 4.0, 14.0], [-2.5, 10.0, 22.0], [0.012, 0.02, 1.0]])
    image = homography_board((80, 80), H)
    grid = np.stack(np.meshgrid(np.arange(8), np.arange(8)), axis=-1).reshape(-1, 2).astype(float)
    hom = np.c_[grid, np.ones(len(grid))] @ H.T
    truth = hom[:, :2] / hom[:, 2:]
    truth = truth[((truth > 18) & (truth < 62)).all(axis=1)]
    assert len(truth) >= 9
    start = truth + rng.uniform(-1.0, 1.0, truth.shape)
    fit = refine_saddle(image, start, 3.5, gradient=np.zeros_like(start))
    assert fit.ok.all()
    err = np.hypot(*(fit.points - truth).T)
    assert err.mean() < 0.015 and err.max() < 0.025, err


def curved_junction(shape, centre, angle1, angle2, kappa1, kappa2, dark=0.1, light=0.9):
    """Area-averaged image of two parabolic edges crossing at centre.

    Edge i runs along angle_i and bends towards its normal by kappa_i s^2 / 2 at arc
    distance s from the centre (curvature kappa_i, 1/px there), as the mirror bends
    the board's lines.
    """
    u, v = _pixel_samples(shape)
    x, y = u - centre[0], v - centre[1]
    sides = []
    for angle, kappa in ((angle1, kappa1), (angle2, kappa2)):
        along = np.cos(angle) * x + np.sin(angle) * y
        across = np.cos(angle) * y - np.sin(angle) * x
        sides.append(across - 0.5 * kappa * along**2)
    return np.where(sides[0] * sides[1] > 0, light, dark).mean(axis=(-1, -2))


def _bent_junctions(rng, count, kappa_min):
    """(centre, image) of ``count`` junctions of two parabolic edges, curvatures
    kappa_min-0.005 / px of either sign, crossing at 54-117 degrees."""
    for _ in range(count):
        centre = np.full(2, 28.0) + rng.uniform(-0.5, 0.5, 2)
        a1 = rng.uniform(0, np.pi)
        a2 = a1 + rng.uniform(0.35, 0.65) * np.pi
        k1, k2 = rng.choice([-1.0, 1.0], 2) * rng.uniform(kappa_min, 0.005, 2)
        yield centre, curved_junction((56, 56), centre, a1, a2, k1, k2)


@pytest.mark.parametrize("blur", [0.0, 1.0])
def test_curved_edges(rng, blur):
    # Curvatures of the paper scene's bent edges (sagitta 0.06-0.16 px over an 8 px
    # window). Fitted, the curvature leaves the crossing of the curves, to the
    # precision of a sharp junction with the extra parameters; the straight-edge model
    # is pulled towards the concave sides by several hundredths.
    curved, straight = [], []
    for centre, image in _bent_junctions(rng, 8, 0.002):
        if blur:
            image = ndimage.gaussian_filter(image, blur)
        start = (centre + rng.uniform(-1.0, 1.0, 2))[None]
        fit = refine_saddle(image, start, 8.0, gradient=np.zeros((1, 2)), curved=True)
        old = refine_saddle(image, start, 8.0, gradient=np.zeros((1, 2)))
        assert fit.ok[0] and old.ok[0]
        curved.append(np.hypot(*(fit.points[0] - centre)))
        straight.append(np.hypot(*(old.points[0] - centre)))
    curved, straight = np.array(curved), np.array(straight)
    assert curved.mean() < 0.02 and curved.max() < 0.04, curved
    assert straight.mean() > 2.0 * curved.mean(), (straight, curved)


def test_curvature_fit_on_straight_edges(rng):
    # Fitting a curvature that is not there costs some precision, no bias.
    errors = []
    for centre, image in _junctions(rng, 12):
        start = centre + rng.uniform(-1.0, 1.0, 2)
        fit = refine_saddle(image, start[None], 5.0, gradient=np.zeros((1, 2)), curved=True)
        assert fit.status[0] == SaddleStatus.OK
        errors.append(np.hypot(*(fit.points[0] - centre)))
    assert np.mean(errors) < 0.025 and np.max(errors) < 0.05, errors


def test_illumination_gradient(rng):
    # A lamp's gradient across the window, 0.4 % per px as on the paper scene's renders:
    # held at its known value it does not move the centre; fitted per corner it costs
    # some precision, and its average over many corners (what the detector fits over a
    # board) recovers it.
    gamma = np.array([0.004, -0.003])
    fitted = []
    for centre, image in _junctions(rng, 8):
        v, u = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
        lit = image * (1.0 + gamma[0] * (u - centre[0]) + gamma[1] * (v - centre[1]))
        start = (centre + rng.uniform(-0.5, 0.5, 2))[None]
        known = refine_saddle(lit, start, 5.0, gradient=gamma[None])
        assert known.ok[0] and np.hypot(*(known.points[0] - centre)) < 0.02
        free = refine_saddle(lit, start, 5.0)
        assert free.ok[0] and np.hypot(*(free.points[0] - centre)) < 0.05
        fitted.append(free.gradient[0])
    np.testing.assert_allclose(np.mean(fitted, axis=0), gamma, atol=0.0015)


def lamp_lit_junction(shape, centre, angle1, angle2, lamp, height, dark=0.1, light=0.9):
    """Area-averaged image of an X-junction under a point lamp ``height`` px above ``lamp``.

    The irradiance (inverse square times the cosine of incidence) multiplies the
    pattern at every sample, before the pixel's area average, as in a ray tracer.
    """
    u, v = _pixel_samples(shape)
    x, y = u - centre[0], v - centre[1]
    s1 = np.cos(angle1) * y - np.sin(angle1) * x
    s2 = np.cos(angle2) * y - np.sin(angle2) * x
    irradiance = height / ((u - lamp[0]) ** 2 + (v - lamp[1]) ** 2 + height**2) ** 1.5
    return (np.where(s1 * s2 > 0, light, dark) * irradiance).mean(axis=(-1, -2))


@pytest.mark.parametrize("half_window", [5.0, 8.0])
def test_close_lamp_does_not_pull_the_centre(rng, half_window):
    # A lamp 60 px above a point 40 px from the junction: the irradiance falls by
    # 2-3 % per px across the window, and non-linearly. Smoothing a shaded pattern
    # shifts it towards the dark side by the kernel's variance times the relative
    # gradient (here about 0.04 px); the refinement must undo that.
    size = 56
    errors = []
    for _ in range(10):
        centre = np.full(2, size / 2) + rng.uniform(-0.5, 0.5, 2)
        a1 = rng.uniform(0, np.pi)
        a2 = a1 + rng.uniform(0.3, 0.7) * np.pi
        heading = rng.uniform(0, 2 * np.pi)
        lamp = centre + 40.0 * np.array([np.cos(heading), np.sin(heading)])
        image = lamp_lit_junction((size, size), centre, a1, a2, lamp, 60.0)
        fit = refine_saddle(image, (centre + rng.uniform(-0.5, 0.5, 2))[None], half_window, curved=True)
        assert fit.ok[0]
        errors.append(np.hypot(*(fit.points[0] - centre)))
    assert np.mean(errors) < 0.02 and np.max(errors) < 0.04


def test_noise_keeps_the_centre(rng):
    centre, image = next(_junctions(rng, 1))
    noisy = image + rng.normal(0.0, 0.02, image.shape)
    fit = refine_saddle(noisy, centre[None] + 0.5, 5.0, gradient=np.zeros((1, 2)))
    assert fit.ok[0] and np.hypot(*(fit.points[0] - centre)) < 0.05


def test_monotone_tone_curve_keeps_the_centre(rng):
    # Point symmetry survives any monotone tone curve applied pixel by pixel.
    centre, image = next(_junctions(rng, 1))
    fit = refine_saddle(image ** 2.2, centre[None] - 0.7, 5.0, gradient=np.zeros((1, 2)))
    assert fit.ok[0] and np.hypot(*(fit.points[0] - centre)) < 0.02


def test_not_a_corner():
    size = 40
    v, u = np.mgrid[0:size, 0:size].astype(float)
    flat = np.full((size, size), 0.5)
    edge = np.where(u + 0.3 * v > 25.2, 0.9, 0.1)
    blob = np.exp(-((u - 20.3) ** 2 + (v - 19.6) ** 2) / 18.0)
    for image in (flat, edge, blob):
        fit = refine_saddle(image, np.array([[20.2, 19.7]]), 5.0)
        assert fit.status[0] != SaddleStatus.OK
        assert np.isnan(fit.points[0]).all()


def test_statuses_and_shapes(rng):
    centre, image = next(_junctions(rng, 1))
    fit = refine_saddle(image, np.array([[2.0, 2.0], [np.nan, 5.0], centre]), 5.0)
    assert fit.status.tolist() == [SaddleStatus.OUTSIDE_IMAGE, SaddleStatus.INVALID_INPUT, SaddleStatus.OK]
    assert np.isnan(fit.points[:2]).all() and np.isnan(fit.shift[:2]).all() and np.isnan(fit.std[:2]).all()
    assert not fit.curved.any()
    # A start 1.5 px off with a 0.5 px allowance cannot reach the corner.
    far = refine_saddle(image, centre[None] + [1.5, 0.0], 5.0, max_shift=0.5)
    assert far.status[0] == SaddleStatus.LEFT_WINDOW
    with pytest.raises(ValueError, match="image"):
        refine_saddle(image[None], centre[None], 5.0)
    with pytest.raises(ValueError, match="points"):
        refine_saddle(image, centre, 5.0)
    with pytest.raises(ValueError, match="half_window"):
        refine_saddle(image, centre[None], [5.0, 4.0])
    with pytest.raises(ValueError, match="gradient"):
        refine_saddle(image, centre[None], 5.0, gradient=np.zeros(2))
    for level in (0.0, 1.0, np.nan):
        with pytest.raises(ValueError, match="curvature_level"):
            refine_saddle(image, centre[None], 5.0, curved=True, curvature_level=level)


def _noisy_straight_junctions(rng, count, noise=0.05):
    for centre, image in _junctions(rng, count):
        yield centre, ndimage.gaussian_filter(image, 1.0) + rng.normal(0.0, noise, image.shape)


@pytest.mark.parametrize("level", [0.05, 0.37])
def test_curvature_test_keeps_the_term_at_its_level_on_straight_noisy_edges(rng, level):
    # Straight edges: 'no curvature' is true, so the F-test keeps the term at about
    # its level (binomial, 60 junctions: 3 sigma either side, at least 0).
    kept = [refine_saddle(image, (centre + 0.5)[None], 5.0, gradient=np.zeros((1, 2)), curved=True,
                          curvature_level=level).curved[0]
            for centre, image in _noisy_straight_junctions(rng, 60)]
    spread = 3.0 * np.sqrt(60 * level * (1 - level))
    assert max(0.0, 60 * level - spread) <= np.sum(kept) <= 60 * level + spread, np.sum(kept)


def test_curvature_test_keeps_the_term_on_bent_edges(rng):
    # Bent edges without noise, at the paper scene's curvatures: the term is kept, and
    # the corners are as accurate as with the term always fitted (test_curved_edges).
    kept, errors = [], []
    for centre, image in _bent_junctions(rng, 10, 0.003):
        fit = refine_saddle(image, (centre + rng.uniform(-1.0, 1.0, 2))[None], 8.0, gradient=np.zeros((1, 2)),
                            curved=True, curvature_level=0.37)
        assert fit.ok[0]
        kept.append(fit.curved[0])
        errors.append(np.hypot(*(fit.points[0] - centre)))
    assert np.sum(kept) >= 9 and np.mean(errors) < 0.02 and np.max(errors) < 0.04, (kept, errors)


def test_standard_error_matches_the_scatter(rng):
    # White noise on blurred straight junctions: |error| / std has an rms of sqrt(2)
    # for an isotropic 2-D Gaussian error (std is the least certain direction's, so
    # at most that); measured 1.43 here.
    z = []
    for centre, image in _noisy_straight_junctions(rng, 60):
        fit = refine_saddle(image, (centre + 0.5)[None], 5.0, curved=True, curvature_level=0.37)
        assert fit.ok[0] and fit.std[0] > 0
        z.append(np.hypot(*(fit.points[0] - centre)) / fit.std[0])
    assert 1.0 < np.sqrt(np.mean(np.square(z))) < 1.8, z


def test_curvature_dropped_where_it_costs_more_than_it_can_remove(rng):
    # Heavy noise: where the F-test keeps the term by chance (at its level), the
    # variance it adds to the centre exceeds the square of the largest bias it could
    # remove (0.1 px, the detector's sagitta cap) at nearly all of them, so it goes
    # (measured: 12 of 30 kept by the test alone, 1 with the bound).
    by_test, with_bound = [], []
    for centre, image in _noisy_straight_junctions(rng, 30, noise=0.15):
        start = (centre + 0.5)[None]
        for kept, bound in ((by_test, None), (with_bound, 0.1)):
            fit = refine_saddle(image, start, 5.0, gradient=np.zeros((1, 2)), curved=True, curvature_level=0.37,
                                curvature_max_bias=bound)
            kept.append(fit.curved[0])
    assert np.sum(by_test) >= 5 and np.sum(with_bound) <= 2, (np.sum(by_test), np.sum(with_bound))
