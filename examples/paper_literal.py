"""The paper's literal forward projection, registered as an alternative projector.

Barone et al. (2018), Section 3, solve for the reflection point in the plane through the
camera centre O, the point X and the mirror centre c, in a frame with origin X/2, the x
axis along OX and unit |X|/2, so that O = (-1, 0), X = (1, 0) and c = (a, b). With the
scaled radius R = r / (|X|/2) and the reflection point S = c + R (cos theta, sin theta),
t = tan(theta/2) solves their Eq. (6)::

    (bR - ab) t^4 + 2(aR + b^2 - a^2 + 1) t^3 + 6ab t^2 + 2(aR - b^2 + a^2 - 1) t - (bR + ab) = 0

and the paper keeps the root with the smallest positive lambda = (x - a) y / (a y - b x),
(x, y) = S. This file implements exactly that recipe, vectorised (the quartic's roots
are the eigenvalues of its companion matrices), and nothing more: no test that the
point is outside the mirror, or that it is not hidden behind it. The rule picks the
right root whenever a visible reflection exists, but it also returns a pixel for points
that have none, and ``spherecat validate`` catches that::

    spherecat validate --suite quick --projector examples/paper_literal.py:project

fails on ``model.visibility.false_visible`` (hidden and inside-the-mirror points that
came out visible). Run from the repository root; docs/validation.md explains hooks.
"""

from __future__ import annotations

import numpy as np


def project(rig, points):
    """Paper-literal FP: ``points`` (..., 3) mm, camera frame -> (pixels (..., 2), valid).

    ``valid`` is True wherever the recipe returns a root, which is the flaw on show.
    """
    X = np.asarray(points, dtype=float)
    shape = X.shape[:-1]
    X = X.reshape(-1, 3)
    c = np.asarray(rig.mirror.center, dtype=float)
    r = float(rig.mirror.radius)
    with np.errstate(invalid="ignore", divide="ignore"):
        length = np.linalg.norm(X, axis=1)
        scale = length / 2
        ex = X / length[:, None]
        ez = np.cross(X, c)
        ez /= np.linalg.norm(ez, axis=1)[:, None]
        ey = np.cross(ez, ex)
        local_c = c - X / 2
        a = np.einsum("ij,ij->i", local_c, ex) / scale
        b = np.einsum("ij,ij->i", local_c, ey) / scale
        R = r / scale
        coeffs = np.stack([b * R - a * b, 2 * (a * R + b * b - a * a + 1), 6 * a * b,
                           2 * (a * R - b * b + a * a - 1), -(b * R + a * b)], axis=1)
        S_local, found = _smallest_positive_lambda(coeffs, a, b, R)
        S = X / 2 + scale[:, None] * (S_local[:, :1] * ex + S_local[:, 1:] * ey)
    S[~found] = np.nan
    pixels = rig.camera.project(S).pixels
    valid = found & np.all(np.isfinite(pixels), axis=1)
    return pixels.reshape(shape + (2,)), valid.reshape(shape)


def _smallest_positive_lambda(coeffs, a, b, R):
    n = len(coeffs)
    S = np.full((n, 2), np.nan)
    found = np.zeros(n, dtype=bool)
    ok = np.all(np.isfinite(coeffs), axis=1) & (coeffs[:, 0] != 0)
    monic = coeffs[ok, 1:] / coeffs[ok, :1]
    companion = np.zeros((len(monic), 4, 4))
    companion[:, 0, :] = -monic
    companion[:, 1, 0] = companion[:, 2, 1] = companion[:, 3, 2] = 1.0
    t = np.linalg.eigvals(companion)
    real = np.abs(t.imag) <= 1e-9 * np.maximum(1.0, np.abs(t.real))
    theta = 2 * np.arctan(t.real)
    ai, bi, Ri = a[ok, None], b[ok, None], R[ok, None]
    x = ai + Ri * np.cos(theta)
    y = bi + Ri * np.sin(theta)
    lam = (x - ai) * y / (ai * y - bi * x)
    lam = np.where(real & (lam > 0), lam, np.inf)
    pick = np.argmin(lam, axis=1)
    rows = np.arange(len(pick))
    has = np.isfinite(lam[rows, pick])
    idx = np.flatnonzero(ok)
    S[idx[has], 0] = x[rows, pick][has]
    S[idx[has], 1] = y[rows, pick][has]
    found[idx[has]] = True
    return S, found
