"""Self-checks of a forward projection (FP) on a rig, returning dicts of plain numbers.

The projection under test is ``project``: None for spherecat's own (``rig.project``), or
any callable with the projector signature of :mod:`spherecat.verify.hooks`,
``project(rig, points (..., 3)) -> (pixels (..., 2), valid (...))`` or an object with
``.pixels`` and ``.valid`` (a :class:`spherecat.verify.hooks.Projector` included). The rig's
own back-projection (BP) generates the test points.

- :func:`round_trip`: the paper's Section 5 test. BP every pixel centre of the image,
  take the point ``distance`` mm along each reflected ray, FP it, compare with the pixel.
- :func:`reference_check`: the FP against the independent mpmath brute force of
  :mod:`spherecat.model.reference` on visible, hidden and inside-the-mirror points.
- :func:`visibility_check`: points hidden behind the ball or inside it, which have no
  visible reflection by geometry, must come out invalid.
- :func:`truth_check`: the FP on a rendered set's true board corners against the
  mpmath brute force (not against truth.json's pixels, which spherecat's own FP made).
- :func:`jacobian_check`: the analytic Jacobians of ``rig.project`` and
  ``rig.backproject`` against central finite differences (with a Richardson step).

Units: mm, camera frame; errors in pixels (Euclidean norm per point) or, for Jacobians,
relative to the largest entry of each point's finite-difference Jacobian.
"""

from __future__ import annotations

import numpy as np

from spherecat.model.camera import Camera
from spherecat.verify.hooks import Projector, projector
from spherecat.model.mirror import SphericalMirror
from spherecat.model.project import Status
from spherecat.model.reference import project_reference
from spherecat.model.rig import Rig


def _as_projector(project) -> Projector:
    """``project`` as a hooks.Projector (returns (pixels, valid), NaN where invalid)."""
    if project is None:
        return projector()
    if isinstance(project, Projector):
        return project
    if not callable(project):
        raise ValueError(f"project: must be None or a callable (rig, points), got {type(project).__name__}")
    return Projector(getattr(project, "__name__", "custom"), project)


def round_trip(rig: Rig, distance: float = 400.0, project=None) -> dict:
    """BP every pixel centre, FP the point ``distance`` mm along its reflected ray.

    Returns dict(distance_mm, n_pixels, n_hit, hit_fraction, lost, mean_px, max_px):
    ``n_pixels`` pixels in the image, ``n_hit`` of them whose ray hits the mirror
    (``hit_fraction`` = n_hit / n_pixels), ``lost`` the number of hits whose point the
    projection called invalid (0 expected); the errors are over the others.
    """
    project = _as_projector(project)
    w, h = rig.camera.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=-1)
    rays = rig.backproject(pix)
    hit = np.asarray(rays.valid, dtype=bool)
    points = rays.origin[hit] + distance * rays.direction[hit]
    back, valid = project(rig, points)
    err = np.linalg.norm(back - pix[hit], axis=-1)
    ok = valid & np.isfinite(err)
    return {
        "distance_mm": float(distance),
        "n_pixels": int(len(pix)),
        "n_hit": int(hit.sum()),
        "hit_fraction": float(hit.mean()),
        "lost": int((~ok).sum()),
        "mean_px": float(err[ok].mean()) if ok.any() else float("nan"),
        "max_px": float(err[ok].max()) if ok.any() else float("nan"),
    }


def sample_visible_points(rig: Rig, n: int, seed=0, distance=(1e-3, 1e12)) -> np.ndarray:
    """``n`` points (n, 3) seen in the image: random pixels on the mirror, each point
    at a log-uniform distance in ``distance`` (lo, hi) mm along the reflected ray.
    ``seed``: an int or a numpy Generator."""
    rng = np.random.default_rng(seed)
    lo, hi = np.log10(distance[0]), np.log10(distance[1])
    w, h = rig.camera.size
    out = []
    while sum(len(p) for p in out) < n:
        pix = rng.uniform((-0.5, -0.5), (w - 0.5, h - 0.5), size=(4 * n, 2))
        rays = rig.backproject(pix)
        dist = 10.0 ** rng.uniform(lo, hi, size=rays.valid.shape)
        pts = rays.origin + dist[:, None] * rays.direction
        out.append(pts[rays.valid])
    return np.concatenate(out)[:n]


def invisible_points(mirror: SphericalMirror, n: int, seed=0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points (n, 3) hidden behind the ball and ``n`` inside it, by construction.

    Hidden: the line from the camera centre through a random point inside the ball meets
    the ball; a point on it beyond the far intersection is hidden (the segment from the
    camera to it crosses the ball, so no reflection of it can be seen). ``seed``: an int
    or a numpy Generator.
    """
    rng = np.random.default_rng(seed)
    c, r = np.asarray(mirror.center, float), float(mirror.radius)

    def in_ball(scale):
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return c + scale * r * rng.uniform(0, 1, (n, 1)) ** (1 / 3) * d

    p = in_ball(0.98)
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    pc = p @ c
    far = pc + np.sqrt(pc**2 - (c @ c - r * r))
    hidden = p * (far + rng.uniform(1e-3 * r, 20 * r, n))[:, None]
    inside = in_ball(0.999)
    return hidden, inside


def reference_check(rig: Rig, n: int = 150, seed: int = 0, project=None, distance=(5.0, 5e4)) -> dict:
    """The FP against the mpmath brute force on about ``n`` points: 3/5 of them seen in
    the image (:func:`sample_visible_points`, at ``distance`` (lo, hi) mm along the
    rays: by default 5 mm to 50 m, the range a projector must get right; spherecat's
    own is exact from 1e-3 mm to 1e12 mm), 1/5 hidden and 1/5 inside the ball.

    Returns dict(n, n_visible, disagree, mean_px, max_px): ``n_visible`` points the
    brute force sees, ``disagree`` points on whose visibility the two differ, the pixel
    errors where both see the point. When checking ``rig.project`` itself
    (``project=None``) also ``status_mismatches``: points whose :class:`spherecat.Status`
    differs from the brute force's (a hook reports only valid / invalid).
    """
    rng = np.random.default_rng(seed)
    n_odd = max(1, n // 5)
    hidden, inside = invisible_points(rig.mirror, n_odd, rng)
    points = np.concatenate([sample_visible_points(rig, max(1, n - 2 * n_odd), rng, distance), hidden, inside])
    ref = project_reference(points, rig.camera, rig.mirror)
    ref_visible = (np.asarray(ref.status) == 0) & np.all(np.isfinite(ref.pixels), axis=-1)
    pixels, valid = _as_projector(project)(rig, points)
    both = valid & ref_visible
    err = np.linalg.norm(pixels[both] - ref.pixels[both], axis=-1)
    out = {
        "n": int(len(points)),
        "n_visible": int(ref_visible.sum()),
        "disagree": int((valid != ref_visible).sum()),
        "mean_px": float(err.mean()) if err.size else float("nan"),
        "max_px": float(err.max()) if err.size else float("nan"),
    }
    if project is None:
        out["status_mismatches"] = int(np.sum(rig.project(points).status != ref.status))
    return out


def visibility_check(rig: Rig, n: int = 2000, seed: int = 0, project=None) -> dict:
    """``n`` points hidden behind the ball and ``n`` inside it (:func:`invisible_points`)
    through the FP, which must call every one invalid.

    Returns dict(false_visible, hidden_accepted, hidden_n, inside_accepted, inside_n):
    ``*_accepted`` the points of each kind called visible, ``false_visible`` their sum.
    """
    project = _as_projector(project)
    hidden, inside = invisible_points(rig.mirror, n, seed)
    _, v_hidden = project(rig, hidden)
    _, v_inside = project(rig, inside)
    return {
        "false_visible": int(v_hidden.sum() + v_inside.sum()),
        "hidden_accepted": int(v_hidden.sum()), "hidden_n": int(len(hidden)),
        "inside_accepted": int(v_inside.sum()), "inside_n": int(len(inside)),
    }


def truth_check(truth, n: int = 60, seed: int = 0, project=None) -> dict:
    """The FP on a seeded sample of ``n`` true board corners of ``truth`` (a
    :class:`spherecat.render.truth.Truth`, all views pooled) against the independent
    mpmath brute force of :mod:`spherecat.model.reference`, through the rig as
    rendered. A sample, because the brute force costs 20-60 ms a point on this
    machine (720 corners of the paper scene: 44 s). A corner counts as seen where the
    projection is valid and inside the image.

    Returns dict(n, n_visible, disagree, mean_px, max_px): ``n`` corners checked,
    ``n_visible`` of them the brute force sees in the image, ``disagree`` corners on
    whose visibility the two differ, the pixel errors where both see the corner. (The
    truth's ``visible`` also applies rules the FP knows nothing of, such as the board
    blocking the camera's view of the mirror, and its pixels come from spherecat's
    own FP, so neither is the reference here.)
    """
    rig = truth.rig
    points = np.concatenate([v.corners_cam for v in truth.views])
    points = points[np.sort(np.random.default_rng(seed).permutation(len(points))[:n])]
    ref = project_reference(points, rig.camera, rig.mirror)
    ref_seen = (np.asarray(ref.status) == Status.VISIBLE) & rig.camera.in_image(ref.pixels)
    pixels, valid = _as_projector(project)(rig, points)
    seen = valid & rig.camera.in_image(pixels)
    both = seen & ref_seen
    err = np.linalg.norm(pixels[both] - ref.pixels[both], axis=-1)
    return {
        "n": int(len(points)), "n_visible": int(ref_seen.sum()), "disagree": int((seen != ref_seen).sum()),
        "mean_px": float(err.mean()) if err.size else float("nan"),
        "max_px": float(err.max()) if err.size else float("nan"),
    }


def _central(fun, x0, steps):
    """Central differences of ``fun`` w.r.t. the last axis of ``x0`` (..., k), with one
    Richardson step (error O(h^4)), so that strongly curved places such as the rim of
    the mirror's image do not need tiny steps.

    ``steps`` (..., k) broadcasts against ``x0``; ``fun`` maps (..., k) to (..., out)
    (rows are independent). Returns (..., out, k).
    """
    steps = np.broadcast_to(steps, x0.shape)
    cols = []
    for j in range(x0.shape[-1]):
        h = steps[..., j] if np.ndim(steps[..., j]) == 0 else steps[..., j][..., None]
        diffs = []
        for scale in (1.0, 0.5):
            e = np.zeros_like(x0)
            e[..., j] = scale * steps[..., j]
            diffs.append((fun(x0 + e) - fun(x0 - e)) / (2.0 * scale * h))
        cols.append((4.0 * diffs[1] - diffs[0]) / 3.0)
    return np.stack(cols, axis=-1)


def _rel(analytic, numeric):
    """Largest error of each point's Jacobian relative to its largest FD entry."""
    flat_a = analytic.reshape(analytic.shape[0], -1)
    flat_n = numeric.reshape(numeric.shape[0], -1)
    scale = np.abs(flat_n).max(axis=1)
    return float(np.max(np.abs(flat_a - flat_n).max(axis=1) / scale))


def jacobian_check(rig: Rig, n: int = 40, seed: int = 0) -> dict:
    """Analytic Jacobians of ``rig.project`` and ``rig.backproject`` against central
    differences at ``n`` random points/pixels (a projector hook has no Jacobians).

    Points are seen in the image at 10 mm to 10 m along the rays; the list includes
    points on the mirror axis. Returns the largest relative error of each block:
    points_max_rel_err, mirror_max_rel_err, intrinsics_max_rel_err (FP d_points,
    d_mirror, d_intrinsics), bp_pixels_max_rel_err, bp_mirror_max_rel_err,
    bp_intrinsics_max_rel_err (BP origin and direction w.r.t. pixels, mirror,
    intrinsics), their maximum ``max_rel_err``, and ``n`` the number of FP points.
    """
    rng = np.random.default_rng(seed)
    cam, mir = rig.camera, rig.mirror
    w, h = cam.size
    pix = np.empty((0, 2))
    while len(pix) < n:
        cand = rng.uniform((0.0, 0.0), (w - 1.0, h - 1.0), size=(4 * n, 2))
        pix = np.concatenate([pix, cand[rig.backproject(cand).valid]])
    pix = pix[:n]
    rays = rig.backproject(pix)
    dist = 10.0 ** rng.uniform(1.0, 4.0, size=n)
    axis = mir.center / np.linalg.norm(mir.center)
    on_axis = axis * np.array([[0.0], [0.5 * (np.linalg.norm(mir.center) - mir.radius)], [-100.0]])
    pts = np.concatenate([rays.origin + dist[:, None] * rays.direction, on_axis])

    k_steps = 1e-4 * np.maximum(np.abs(cam.intrinsics), 1.0)
    m_steps = np.full(4, 1e-5 * np.linalg.norm(mir.center))

    def fp_mirror(p, x):
        return rig.with_mirror(SphericalMirror.from_params(p)).project(x).pixels

    def fp_intr(k, x):
        return rig.with_camera(Camera.from_intrinsics(k, cam.size)).project(x).pixels

    def bp_cat(r):
        return np.concatenate([r.origin, r.direction], axis=-1)

    def bp_mirror(p):
        return bp_cat(rig.with_mirror(SphericalMirror.from_params(p)).backproject(pix))

    def bp_intr(k):
        return bp_cat(rig.with_camera(Camera.from_intrinsics(k, cam.size)).backproject(pix))

    proj = rig.project(pts, jacobian=True)
    x_steps = 1e-4 * np.maximum(np.linalg.norm(pts, axis=-1), 1.0)[:, None]
    num_pts = _central(lambda x: rig.project(x).pixels, pts, x_steps)
    num_mir = _central(lambda p: fp_mirror(p, pts), mir.params, m_steps)
    num_int = _central(lambda k: fp_intr(k, pts), cam.intrinsics, k_steps)
    bp = rig.backproject(pix, jacobian=True)
    bnum_pix = _central(lambda u: bp_cat(rig.backproject(u)), pix, 1e-2)
    bnum_mir = _central(bp_mirror, mir.params, m_steps)
    bnum_int = _central(bp_intr, cam.intrinsics, k_steps)

    out = {
        "points_max_rel_err": _rel(proj.d_points, num_pts),
        "mirror_max_rel_err": _rel(proj.d_mirror, num_mir),
        "intrinsics_max_rel_err": _rel(proj.d_intrinsics, num_int),
        "bp_pixels_max_rel_err": _rel(np.concatenate([bp.d_origin_d_pixels, bp.d_direction_d_pixels], -2),
                                      bnum_pix),
        "bp_mirror_max_rel_err": _rel(np.concatenate([bp.d_origin_d_mirror, bp.d_direction_d_mirror], -2),
                                      bnum_mir),
        "bp_intrinsics_max_rel_err": _rel(np.concatenate([bp.d_origin_d_intrinsics,
                                                          bp.d_direction_d_intrinsics], -2), bnum_int),
    }
    out["max_rel_err"] = max(out.values())
    out["n"] = int(len(pts))
    return out
