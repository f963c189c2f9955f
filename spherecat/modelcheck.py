"""Self-checks of the projection model, returning plain numbers for reports.

- :func:`round_trip`: the paper's Section 5 test. Back-project every pixel of the
  image, take the point ``distance`` mm along each reflected ray, forward-project it
  and compare with the pixel.
- :func:`reference_check`: the closed-form FP against the independent mpmath
  brute force of :mod:`spherecat.reference`, on points seen in the image.
- :func:`jacobian_check`: the analytic Jacobians of FP and BP against central finite
  differences (with a Richardson step).

All distances in mm, errors in pixels (Euclidean norm per point) or, for Jacobians,
relative to the largest entry of the finite-difference Jacobian of each point.
"""

from __future__ import annotations

import numpy as np

from .camera import Camera
from .mirror import SphericalMirror
from .reference import project_reference
from .rig import Rig


def round_trip(rig: Rig, distance: float = 400.0) -> dict:
    """BP every pixel centre, FP the point ``distance`` mm along its reflected ray.

    Returns dict(mean_px, max_px, n_pixels, n_hit, hit_fraction, lost, distance_mm):
    ``n_pixels`` pixels in the image, ``n_hit`` of them whose ray hits the mirror
    (``hit_fraction`` = n_hit / n_pixels), ``lost`` the number of hits whose point
    did not project back (0 expected); the errors are over the others.
    """
    w, h = rig.camera.size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=-1)
    rays = rig.backproject(pix)
    hit = rays.valid
    points = rays.origin[hit] + distance * rays.direction[hit]
    proj = rig.project(points)
    err = np.linalg.norm(proj.pixels - pix[hit], axis=-1)
    ok = proj.valid
    return {
        "mean_px": float(err[ok].mean()) if ok.any() else float("nan"),
        "max_px": float(err[ok].max()) if ok.any() else float("nan"),
        "n_pixels": int(len(pix)),
        "n_hit": int(hit.sum()),
        "hit_fraction": float(hit.mean()),
        "lost": int((~ok).sum()),
        "distance_mm": float(distance),
    }


def sample_visible_points(rig: Rig, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points (n, 3) seen in the image: random pixels on the mirror, each point
    at a log-uniform distance from 1e-3 mm to 1e12 mm along the reflected ray."""
    rng = np.random.default_rng(seed)
    w, h = rig.camera.size
    out = []
    while sum(len(p) for p in out) < n:
        pix = rng.uniform((-0.5, -0.5), (w - 0.5, h - 0.5), size=(4 * n, 2))
        rays = rig.backproject(pix)
        dist = 10.0 ** rng.uniform(-3.0, 12.0, size=rays.valid.shape)
        pts = rays.origin + dist[:, None] * rays.direction
        out.append(pts[rays.valid])
    return np.concatenate(out)[:n]


def reference_check(rig: Rig, n: int = 150, seed: int = 0) -> dict:
    """Closed-form FP against the mpmath brute force on ``n`` points seen in the image.

    Returns dict(mean_px, max_px, n, status_mismatches).
    """
    pts = sample_visible_points(rig, n, seed)
    proj = rig.project(pts)
    ref = project_reference(pts, rig.camera, rig.mirror)
    both = proj.valid & (ref.status == 0)
    err = np.linalg.norm(proj.pixels[both] - ref.pixels[both], axis=-1)
    return {
        "mean_px": float(err.mean()) if err.size else float("nan"),
        "max_px": float(err.max()) if err.size else float("nan"),
        "n": int(n),
        "status_mismatches": int(np.sum(proj.status != ref.status)),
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
    """Analytic Jacobians against central differences at ``n`` random points/pixels.

    Points are seen in the image at 10 mm to 10 m along the rays; the list includes
    points on the mirror axis. Returns the largest relative error of each block:
    fp_d_points, fp_d_mirror, fp_d_intrinsics, bp_d_pixels, bp_d_mirror,
    bp_d_intrinsics, and their maximum ``max_rel_err``.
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
        "fp_d_points": _rel(proj.d_points, num_pts),
        "fp_d_mirror": _rel(proj.d_mirror, num_mir),
        "fp_d_intrinsics": _rel(proj.d_intrinsics, num_int),
        "bp_d_pixels": _rel(np.concatenate([bp.d_origin_d_pixels, bp.d_direction_d_pixels], -2),
                            bnum_pix),
        "bp_d_mirror": _rel(np.concatenate([bp.d_origin_d_mirror, bp.d_direction_d_mirror], -2),
                            bnum_mir),
        "bp_d_intrinsics": _rel(np.concatenate([bp.d_origin_d_intrinsics,
                                                bp.d_direction_d_intrinsics], -2), bnum_int),
        "n": int(len(pts)),
    }
    out["max_rel_err"] = max(v for k, v in out.items() if k != "n")
    return out
