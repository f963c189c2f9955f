"""Fitting the unified (Mei-Rives) model of :mod:`spherecat.baseline.mei` to chessboard corners.

People who calibrate a catadioptric camera usually reach for a *central* model:
OpenCV's ``cv2.omnidir`` (Mei and Rives 2007; opencv-contrib). :func:`calibrate_central`
fits it to the detections that calibrate the sphere model, with retries and a SciPy
fallback, and never raises for data omnidir cannot fit: the :class:`CentralFit` says
what happened.

OpenCV omnidir: what was measured (opencv-contrib-python-headless 5.1)
---------------------------------------------------------------------
- ``cv2.omnidir.calibrate(objectPoints, imagePoints, size, K, xi, D, flags, criteria)
  -> (rms, K, xi (1, 1), D (1, 4), rvecs, tvecs, idx (1, n))``; object points as a list
  of (1, N, 3) float64, image points (1, N, 2) float64 (float32 inputs must match; mixed
  types raise). rvecs/tvecs hold only the views in ``idx``; ``rms`` is over those.
- Its initialisation (Li et al., IROS 2013) fixes ``xi = 1``, assumes the principal
  point at the image centre ``(W // 2, H // 2)``, estimates one focal length per view and
  keeps only the views whose mean reprojection error with the median focal length is
  below 100 px. When none passes it raises ``cv2.error`` ("Assertion failed:
  !objectPoints.empty() ... in function 'computeJacobian'"). On the paper scene the
  mirror's image centre is ~105 px above the image centre and omnidir kept 13 of 15
  views; with the image points shifted so that the mirror's image centre sits at the
  image centre (and ``cx, cy`` shifted back afterwards) it kept all 15. The centre is
  ``center_px`` when given, else the image centre; a run that drops views is retried
  centred on the principal point it fitted (on the paper scene ~8 px from the mirror's
  image centre: the central fit shifts it to absorb part of the parallax).
- ``CALIB_USE_GUESS`` is ignored by ``calibrate`` (the start always comes from the
  initialisation), and the ``CALIB_FIX_*`` flags freeze parameters at the
  initialisation's values (``xi = 1``, zero distortion and skew, centre ``(W//2, H//2)``).
- The optimiser is Gauss-Newton with a step ramp ``1 - 0.99**(iter + 1)``: it needs a few
  hundred iterations (``criteria``) and can diverge silently (rms 1e10 on a single view
  in a test); results with a non-finite or implausible rms count as diverged.

Retries (:func:`calibrate_central`): centre bootstrap, then tangential distortion
fixed, then the image centre, then the inner half of the views. If no omnidir attempt
succeeds the same model (skew fixed at 0) is fitted with
``scipy.optimize.least_squares`` (``solver="scipy"`` asks for it directly), started from
a focal-length scan at ``xi = 1`` with per-view poses from the stereographic rays
(:func:`spherecat.model.poses.pose_from_rays`); residuals
and the Jacobian come from ``cv2.omnidir.projectPoints``, so both solvers fit the
identical model. Every result says which solver produced it and lists the attempts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from spherecat.baseline.mei import board_to_model, project_posed
from spherecat.model.poses import pose_from_rays

#: omnidir flags by name (the order of :attr:`Attempt.flags`).
FLAG_NAMES = {
    "CALIB_FIX_SKEW": cv2.omnidir.CALIB_FIX_SKEW,
    "CALIB_FIX_K1": cv2.omnidir.CALIB_FIX_K1,
    "CALIB_FIX_K2": cv2.omnidir.CALIB_FIX_K2,
    "CALIB_FIX_P1": cv2.omnidir.CALIB_FIX_P1,
    "CALIB_FIX_P2": cv2.omnidir.CALIB_FIX_P2,
    "CALIB_FIX_XI": cv2.omnidir.CALIB_FIX_XI,
    "CALIB_FIX_GAMMA": cv2.omnidir.CALIB_FIX_GAMMA,
    "CALIB_FIX_CENTER": cv2.omnidir.CALIB_FIX_CENTER,
}
#: Default omnidir flags: the camera's pixels have no skew.
DEFAULT_FLAGS = cv2.omnidir.CALIB_FIX_SKEW
#: omnidir's stop criteria: its step ramp needs a few hundred Gauss-Newton iterations.
DEFAULT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-12)
#: A fit whose RMS reprojection distance exceeds this (px) counts as diverged.
MAX_RMS_PX = 3.0
#: A view needs this many detected corners to be used (omnidir's init solves a 6-column
#: homogeneous system per view).
MIN_CORNERS = 8
#: Fewest views a central fit may use.
MIN_VIEWS = 3
#: Most omnidir attempts before the fallback.
MAX_ATTEMPTS = 6
#: Residual given to a corner the model cannot image at trial parameters (scipy fit), px.
UNIMAGED_RESIDUAL_PX = 1.0e3

_TANGENTIAL = cv2.omnidir.CALIB_FIX_P1 | cv2.omnidir.CALIB_FIX_P2
# Columns of omnidir.projectPoints' Jacobian (om, T, fx, fy, s, cx, cy, xi, k1, k2, p1, p2)
# that the scipy fit uses: its intrinsics are (fx, fy, cx, cy, xi, k1, k2, p1, p2), skew 0.
_JAC_INTRINSIC_COLS = (6, 7, 9, 10, 11, 12, 13, 14, 15)


def flag_names(flags: int) -> tuple[str, ...]:
    """The names of the omnidir flags set in ``flags``."""
    return tuple(name for name, bit in FLAG_NAMES.items() if flags & bit)


@dataclass(frozen=True)
class Attempt:
    """One try of a solver: what it was given and how it ended.

    solver: "omnidir" or "scipy"; flags: omnidir flag names (for scipy, the parameters
    held fixed); center_px: where the initialisation assumed the mirror's image centre;
    views: indices (into the observations) of the views given; used: those the solver
    kept; status: "ok", "error" (omnidir raised), "diverged" (non-finite or RMS above the
    limit) or "too_few_views"; message: the error text or a summary; rms_px: NaN unless ok.
    """

    solver: str
    flags: tuple
    center_px: tuple
    views: tuple
    used: tuple
    status: str
    message: str
    rms_px: float

    def as_dict(self) -> dict:
        return {"solver": self.solver, "flags": list(self.flags), "center_px": [float(c) for c in self.center_px],
                "views": [int(v) for v in self.views], "used": [int(v) for v in self.used],
                "status": self.status, "message": self.message, "rms_px": _finite_or_none(self.rms_px)}


@dataclass(frozen=True, eq=False)
class CentralFit:
    """A central (unified-model) calibration.

    status: "ok" or "failed" (then the parameters are NaN and ``message`` says why);
    solver: "omnidir", "scipy" or "none"; attempts: every :class:`Attempt`, in order.
    K (3, 3) in pixels, xi, dist (k1, k2, p1, p2): the model. rvecs, tvecs (V, 3):
    per observed view, the pose of the z-negated board in the model's frame (NaN for
    views not used); used (V,) bool. residuals_px (V, N, 2): observed - predicted, NaN
    where the corner was not detected or its view not used. rms_px, mean_px, max_px:
    reprojection distances over the used corners; n_points: their number; image_size:
    (width, height).
    """

    status: str
    solver: str
    message: str
    attempts: tuple
    K: np.ndarray
    xi: float
    dist: np.ndarray
    rvecs: np.ndarray
    tvecs: np.ndarray
    used: np.ndarray
    residuals_px: np.ndarray
    rms_px: float
    mean_px: float
    max_px: float
    n_points: int
    image_size: tuple

    @property
    def success(self) -> bool:
        return self.status == "ok"

    def project(self, points_board, view: int):
        """Pixels (..., 2) of board-frame points (..., 3) on observed view ``view`` (index).

        NaN where the model gives no image, and everywhere for a view not used.
        """
        points = np.asarray(points_board, dtype=np.float64)
        if points.ndim < 1 or points.shape[-1] != 3:
            raise ValueError(f"points_board: expected shape (..., 3), got {points.shape}")
        if not 0 <= view < self.used.size:
            raise ValueError(f"view: expected an index in [0, {self.used.size}), got {view!r}")
        if not self.used[view]:
            return np.full(points.shape[:-1] + (2,), np.nan)
        return project_posed(points, self.rvecs[view], self.tvecs[view], self.K, self.xi, self.dist)

    def summary(self) -> dict:
        """JSON-ready description of the fit (parameters, status, attempts)."""
        return {
            "status": self.status, "solver": self.solver, "message": self.message,
            "K": _finite_or_none(self.K), "xi": _finite_or_none(self.xi), "dist": _finite_or_none(self.dist),
            "views_used": int(self.used.sum()), "views_total": int(self.used.size),
            "n_points": int(self.n_points), "rms_px": _finite_or_none(self.rms_px),
            "mean_px": _finite_or_none(self.mean_px), "max_px": _finite_or_none(self.max_px),
            "attempts": [a.as_dict() for a in self.attempts],
        }


@dataclass(frozen=True)
class _Solution:
    K: np.ndarray
    xi: float
    dist: np.ndarray
    rvecs: dict          # view index -> (3,)
    tvecs: dict
    rms_px: float
    solver: str


def calibrate_central(board, observations, image_size, *, center_px=None, solver="auto",
                      flags=DEFAULT_FLAGS, criteria=DEFAULT_CRITERIA, max_rms_px=MAX_RMS_PX,
                      min_views=MIN_VIEWS) -> CentralFit:
    """Fit the unified (Mei-Rives) model to chessboard detections.

    board: :class:`~spherecat.scene.board.Board`. observations: (V, board.n, 2) detected
    pixels per view, NaN for corners not found (a list of (board.n, 2) arrays works).
    image_size: (width, height). center_px: the mirror's image centre (px), where the
    initialisation centres the image; None for the image centre. solver: "auto"
    (omnidir with retries, then scipy if none succeeds), "omnidir" or "scipy". flags,
    criteria: omnidir's (see the module doc). max_rms_px: above this RMS a fit counts as
    diverged. min_views: fewest views a fit may keep.

    Never raises for data omnidir cannot fit: the result's status, message and attempts
    say what happened. Bad arguments raise ValueError naming the argument.
    """
    if solver not in ("auto", "omnidir", "scipy"):
        raise ValueError(f"solver: expected 'auto', 'omnidir' or 'scipy', got {solver!r}")
    size = _check_size(image_size)
    obs = _check_observations(board, observations)
    if center_px is None:
        center = (float(size[0] // 2), float(size[1] // 2))
    else:
        center = tuple(float(c) for c in np.asarray(center_px, dtype=np.float64).ravel())
        if len(center) != 2 or not all(math.isfinite(c) for c in center):
            raise ValueError(f"center_px: expected 2 finite numbers (u, v), got {center_px!r}")
    if isinstance(min_views, bool) or not isinstance(min_views, (int, np.integer)) or min_views < 1:
        raise ValueError(f"min_views: must be an integer >= 1, got {min_views!r}")

    found = np.isfinite(obs).all(axis=-1)
    usable = tuple(int(v) for v in np.flatnonzero(found.sum(axis=1) >= MIN_CORNERS))
    attempts = []
    best = None
    if len(usable) < min_views:
        attempts.append(Attempt(solver if solver != "auto" else "omnidir", (), center, usable, (), "too_few_views",
                                f"{len(usable)} views with >= {MIN_CORNERS} corners (need {min_views})", math.nan))
    else:
        if solver in ("auto", "omnidir"):
            best = _omnidir_with_retries(board, obs, found, usable, size, center, flags, criteria, max_rms_px,
                                         min_views, attempts)
        if best is None and solver in ("auto", "scipy"):
            best = _scipy_attempt(board, obs, found, usable, size, center, max_rms_px, attempts)
    return _result(board, obs, found, size, best, attempts)


def _check_size(image_size):
    try:
        w, h = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size: expected (width, height), got {image_size!r}") from None
    if w < 1 or h < 1 or (w, h) != tuple(image_size):
        raise ValueError(f"image_size: expected two positive integers (width, height), got {image_size!r}")
    return (w, h)


def _check_observations(board, observations):
    try:
        obs = np.array(observations, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("observations: expected (V, board.n, 2) pixels with NaN for missing corners") from None
    if obs.ndim != 3 or obs.shape[1:] != (board.n, 2):
        raise ValueError(f"observations: expected shape (V, {board.n}, 2), got {obs.shape}")
    obs[~np.isfinite(obs).all(axis=-1)] = np.nan
    return obs


def _omnidir_inputs(board, obs, found, views, center, size):
    shift = np.array([size[0] // 2, size[1] // 2], dtype=np.float64) - np.asarray(center)
    objp = [np.ascontiguousarray(board.points[found[v]].reshape(1, -1, 3)) for v in views]
    imgp = [np.ascontiguousarray((obs[v][found[v]] + shift).reshape(1, -1, 2)) for v in views]
    return objp, imgp, shift


def _run_omnidir(board, obs, found, views, size, center, flags, criteria, max_rms_px):
    """One omnidir run; returns (Attempt, _Solution or None)."""
    objp, imgp, shift = _omnidir_inputs(board, obs, found, views, center, size)
    names = flag_names(flags)
    try:
        rms, K, xi, D, rvecs, tvecs, idx = cv2.omnidir.calibrate(objp, imgp, size, None, None, None, flags,
                                                                  criteria)
    except cv2.error as exc:
        text = str(exc).strip().splitlines()
        return Attempt("omnidir", names, center, views, (), "error", text[-1] if text else repr(exc), math.nan), None
    used = tuple(views[i] for i in np.asarray(idx).ravel())
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= shift[0]
    K[1, 2] -= shift[1]
    sol = _Solution(K, float(np.ravel(xi)[0]), np.array(D, dtype=np.float64).ravel(),
                    {v: np.ravel(r).astype(np.float64) for v, r in zip(used, rvecs)},
                    {v: np.ravel(t).astype(np.float64) for v, t in zip(used, tvecs)}, float(rms), "omnidir")
    implausible = _implausible(sol, max_rms_px)
    if implausible:
        return Attempt("omnidir", names, center, views, used, "diverged", implausible, math.nan), None
    return Attempt("omnidir", names, center, views, used, "ok",
                   f"kept {len(used)} of {len(views)} views, rms {sol.rms_px:.4f} px", sol.rms_px), sol


def _implausible(sol, max_rms_px):
    """Why a solution cannot be a converged fit, or "" when it can."""
    params = np.r_[sol.K.ravel(), sol.xi, sol.dist]
    if not (np.isfinite(params).all() and math.isfinite(sol.rms_px)):
        return "non-finite parameters or rms"
    if sol.rms_px > max_rms_px:
        return f"rms {sol.rms_px:.3g} px above the limit {max_rms_px:g} px"
    if sol.xi < 0 or sol.K[0, 0] <= 0 or sol.K[1, 1] <= 0:
        return f"implausible model: xi {sol.xi:.3g}, fx {sol.K[0, 0]:.3g}, fy {sol.K[1, 1]:.3g}"
    return ""


def _omnidir_with_retries(board, obs, found, usable, size, center, flags, criteria, max_rms_px, min_views,
                          attempts):
    image_center = (float(size[0] // 2), float(size[1] // 2))
    plan = [(flags, center, usable)]
    tried = set()
    best, best_key = None, None
    while plan and len(tried) < MAX_ATTEMPTS:
        cfg = plan.pop(0)
        key = (cfg[0], tuple(round(c, 1) for c in cfg[1]), cfg[2])
        if key in tried:
            continue
        tried.add(key)
        fl, ctr, views = cfg
        attempt, sol = _run_omnidir(board, obs, found, views, size, ctr, fl, criteria, max_rms_px)
        if sol is not None and len(attempt.used) < min_views:
            attempt = Attempt(attempt.solver, attempt.flags, ctr, views, attempt.used, "too_few_views",
                              f"kept {len(attempt.used)} views (need {min_views})", math.nan)
            sol = None
        attempts.append(attempt)
        if sol is not None:
            rank = (len(attempt.used), -sol.rms_px)
            if best is None or rank > best_key:
                best, best_key = sol, rank
            if len(attempt.used) == len(usable):
                break
            # The initialisation dropped views: retry centred on the principal point found.
            fitted = (float(sol.K[0, 2]), float(sol.K[1, 2]))
            if best is sol and math.dist(fitted, ctr) > 1.0:
                plan.insert(0, (fl, fitted, views))
            continue
        if (fl & _TANGENTIAL) != _TANGENTIAL:
            plan.append((fl | _TANGENTIAL, ctr, views))
        if ctr != image_center:
            plan.append((fl, image_center, views))
        if views == usable and len(usable) >= 2 * min_views:
            plan.append((fl, ctr, _inner_views(obs, found, usable, ctr)))
    return best


def _inner_views(obs, found, views, center):
    """The half of ``views`` whose detected corners lie nearest ``center`` (median distance)."""
    dist = [np.median(np.linalg.norm(obs[v][found[v]] - center, axis=-1)) for v in views]
    order = np.argsort(dist, kind="stable")
    keep = sorted(views[i] for i in order[: max(1, len(views) // 2)])
    return tuple(keep)


def _scipy_attempt(board, obs, found, views, size, center, max_rms_px, attempts):
    fixed = ("skew",)
    try:
        sol, message = _fit_scipy(board, obs, found, views, size, center)
    except (np.linalg.LinAlgError, cv2.error, ValueError) as exc:
        attempts.append(Attempt("scipy", fixed, center, views, (), "error", str(exc), math.nan))
        return None
    if sol is None:
        attempts.append(Attempt("scipy", fixed, center, views, (), "error", message, math.nan))
        return None
    used = tuple(sorted(sol.rvecs))
    implausible = _implausible(sol, max_rms_px)
    if implausible:
        attempts.append(Attempt("scipy", fixed, center, views, used, "diverged", f"{implausible}; {message}",
                                math.nan))
        return None
    attempts.append(Attempt("scipy", fixed, center, views, used, "ok", message, sol.rms_px))
    return sol


def _stereographic_rays(pixels, gamma, center):
    # The unified model's inverse at xi = 1 without distortion: stereographic projection.
    m = (pixels - center) / gamma
    r2 = np.sum(m * m, axis=-1, keepdims=True)
    return np.concatenate([2.0 * m, 1.0 - r2], axis=-1) / (1.0 + r2)


def _pose_from_rays(points_board, rays):
    """(rvec, tvec) of the z-negated board that points along unit ``rays`` from the
    origin (the unified model's single viewpoint), or None."""
    pose = pose_from_rays(board_to_model(points_board), np.zeros_like(rays), rays)
    return None if pose is None else (pose.rvec.copy(), pose.tvec.copy())


def _scan_start(board, obs, found, views, size, center):
    """The scipy fit's start: the focal length (px), of 25 from 0.05 to 2 image widths,
    whose stereographic (xi = 1) per-view poses give the lowest median RMS. Returns
    (median rms px, gamma px, {view: (rvec, tvec)}) or None when no focal length gave poses."""
    pts = {v: board_to_model(board.points[found[v]]) for v in views}

    def per_view_rms(K, pose, v):
        pred, _ = cv2.omnidir.projectPoints(pts[v].reshape(1, -1, 3), pose[0], pose[1], K, 1.0, np.zeros((1, 4)))
        d = np.linalg.norm(pred.reshape(-1, 2) - obs[v][found[v]], axis=-1)
        return float(np.sqrt(np.mean(d ** 2))) if np.isfinite(d).all() else math.inf

    best = None
    for gamma in np.geomspace(0.05, 2.0, 25) * max(size):
        K = np.array([[gamma, 0.0, center[0]], [0.0, gamma, center[1]], [0.0, 0.0, 1.0]])
        starts, scores = {}, []
        for v in views:
            pose = _pose_from_rays(board.points[found[v]], _stereographic_rays(obs[v][found[v]], gamma, center))
            if pose is None:
                scores.append(math.inf)
                continue
            starts[v] = pose
            scores.append(per_view_rms(K, pose, v))
        score = float(np.median(scores))
        if math.isfinite(score) and (best is None or score < best[0]):
            best = (score, gamma, starts)
    return best


def _unpack(x):
    """(K (3, 3), xi, dist (4,)) from the scipy fit's parameters (fx, fy, cx, cy, xi, k1, k2, p1, p2, poses...)."""
    K = np.array([[x[0], 0.0, x[2]], [0.0, x[1], x[3]], [0.0, 0.0, 1.0]])
    return K, float(x[4]), x[5:9].copy()


def _residuals_and_jacobian(x, pts, px, rows0):
    """Residuals (m,) px, predicted - observed, and their Jacobian (m, x.size) at the scipy
    fit's parameters ``x``, from cv2.omnidir.projectPoints; pts, px: per fitted view (in
    order) the z-negated board points and their pixels; rows0: each view's first row."""
    K, xi, D = _unpack(x)
    m = int(rows0[-1])
    res = np.empty(m)
    J = np.zeros((m, x.size))
    for i, (p3, p2) in enumerate(zip(pts, px)):
        p = x[9 + 6 * i: 15 + 6 * i]
        pred, jac = cv2.omnidir.projectPoints(p3.reshape(1, -1, 3), p[:3].copy(), p[3:].copy(), K, xi,
                                              D.reshape(1, 4))
        r = (pred.reshape(-1, 2) - p2).ravel()
        bad = ~np.isfinite(r) | ~np.isfinite(jac).all(axis=1)
        r[bad] = UNIMAGED_RESIDUAL_PX
        jac[bad] = 0.0
        rows = slice(rows0[i], rows0[i + 1])
        res[rows] = r
        J[rows, :9] = jac[:, list(_JAC_INTRINSIC_COLS)]
        J[rows, 9 + 6 * i: 15 + 6 * i] = jac[:, :6]
    return res, J


def _fit_scipy(board, obs, found, views, size, center):
    """The unified model (skew 0) by least_squares; returns (_Solution or None, message)."""
    center = np.asarray(center, dtype=np.float64)
    best = _scan_start(board, obs, found, views, size, center)
    if best is None:
        return None, "no focal length in the scan gave initial poses"
    score0, gamma, starts = best
    fit_views = [v for v in views if v in starts]
    pts = [board_to_model(board.points[found[v]]) for v in fit_views]
    px = [obs[v][found[v]] for v in fit_views]
    n = len(fit_views)
    x0 = np.concatenate([[gamma, gamma, center[0], center[1], 1.0, 0.0, 0.0, 0.0, 0.0],
                         *[np.r_[starts[v][0], starts[v][1]] for v in fit_views]])
    rows0 = np.r_[0, np.cumsum(2 * np.array([int(found[v].sum()) for v in fit_views]))]

    cache = {}

    def fun(x):
        cache["x"], (cache["r"], cache["J"]) = x.copy(), _residuals_and_jacobian(x, pts, px, rows0)
        return cache["r"]

    def jac(x):
        if "x" not in cache or not np.array_equal(cache["x"], x):
            fun(x)
        return cache["J"]

    # MINPACK's Levenberg-Marquardt: a dense QR of this small problem (no bounds needed,
    # xi and the focal lengths are checked afterwards).
    sol = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12,
                        max_nfev=2000)
    K, xi, D = _unpack(sol.x)
    r = fun(sol.x).reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(r * r, axis=-1))))
    rvecs = {v: sol.x[9 + 6 * i: 12 + 6 * i].copy() for i, v in enumerate(fit_views)}
    tvecs = {v: sol.x[12 + 6 * i: 15 + 6 * i].copy() for i, v in enumerate(fit_views)}
    message = (f"least_squares status {sol.status} after {sol.nfev} evaluations; start gamma {gamma:.1f} px "
               f"(median start rms {score0:.3g} px); {n} of {len(views)} views")
    return _Solution(K, xi, D, rvecs, tvecs, rms, "scipy"), message


def _result(board, obs, found, size, sol, attempts):
    V, N = obs.shape[:2]
    residuals = np.full((V, N, 2), np.nan)
    rvecs = np.full((V, 3), np.nan)
    tvecs = np.full((V, 3), np.nan)
    used = np.zeros(V, dtype=bool)
    if sol is None:
        message = "no central fit: " + "; ".join(f"{a.solver} {a.status}: {a.message}" for a in attempts)
        return CentralFit("failed", "none", message, tuple(attempts), np.full((3, 3), np.nan), math.nan,
                             np.full(4, np.nan), rvecs, tvecs, used, residuals, math.nan, math.nan, math.nan, 0,
                             size)
    for v in sol.rvecs:
        used[v] = True
        rvecs[v] = sol.rvecs[v]
        tvecs[v] = sol.tvecs[v]
        residuals[v] = obs[v] - project_posed(board.points, rvecs[v], tvecs[v], sol.K, sol.xi, sol.dist)
    d = np.linalg.norm(residuals, axis=-1)
    d = d[np.isfinite(d)]
    rms = float(np.sqrt(np.mean(d * d)))
    message = (f"{sol.solver}: {int(used.sum())} of {V} views, {d.size} corners, rms {rms:.4f} px "
               f"({len(attempts)} attempt(s))")
    return CentralFit("ok", sol.solver, message, tuple(attempts), sol.K, sol.xi, sol.dist, rvecs, tvecs,
                         used, residuals, rms, float(d.mean()), float(d.max()), int(d.size), size)


def _finite_or_none(value):
    if isinstance(value, np.ndarray):
        return [_finite_or_none(v) for v in value.tolist()]
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    value = float(value)
    return value if math.isfinite(value) else None
