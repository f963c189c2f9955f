"""Central omnidirectional baseline: the Mei-Rives unified model, fitted on the same corners.

People who calibrate a catadioptric camera usually reach for a *central* model: OpenCV's
``cv2.omnidir`` (Mei and Rives 2007, the unified sphere model; opencv-contrib). The
sphere-and-pinhole camera of spherecat is not central: the reflected rays do not meet in
one point. This module fits the central model to the detections that calibrate the
sphere model, and measures side by side where the central approximation breaks down.

The unified model
-----------------
A point X (mm) in the model's own frame goes to the unit sphere, ``Xs = X/|X|``; the
sphere is then seen by a pinhole at ``(0, 0, -xi)``: ``m = (Xs_x, Xs_y) / (Xs_z + xi)``;
distortion ``(k1, k2, p1, p2)`` (OpenCV's radial-tangential terms) and
``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` give the pixel. A point with
``Xs_z + xi <= 0`` has no image (NaN here). Pixels follow OpenCV (centres at integers).
:func:`project_unified` evaluates exactly ``cv2.omnidir.projectPoints``.

Frames and handedness
---------------------
The model's frame is the mirror's effective viewpoint, not the camera's: its +z axis
looks back from the mirror towards the camera side (the image centre sees the ray that
the mirror's vertex sends straight back). A convex mirror's image is handedness-flipped,
so the model's frame relates to the camera frame by a reflection ``M = diag(1, 1, -1)``
(plus a shift along the axis that a central model can only approximate). For a planar
board no mirroring of the input is needed: ``M R P = (M R D) P`` for every point with
``P_z = 0``, with ``D = diag(1, 1, -1)`` and ``M R D`` a proper rotation. So the board
corners go to omnidir as they are, and the fitted pose maps the board *with its z axis
negated* into the model frame. :meth:`CentralResult.project` applies that negation, so
it takes true board-frame points, off the board plane too (paper scene, corners lifted
one square, 12 mm, to either side of their boards: median error 0.76 px with the
negation, 48 px without it).
Negating the board's y instead would fit equally well, with ``M R N``.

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
a focal-length scan at ``xi = 1`` with per-view poses from ``cv2.solvePnP``; residuals
and the Jacobian come from ``cv2.omnidir.projectPoints``, so both solvers fit the
identical model. Every result says which solver produced it and lists the attempts.

Comparison (:func:`evaluate`, :func:`compare`)
----------------------------------------------
Both models are scored on the same corners by the same code, residual = observed -
predicted pixel. Regions of the mirror image: a pixel's *radial fraction* is the angle
between its viewing ray and the direction to the (true) mirror centre over the limb
angle ``asin(r/|c|)`` (0 at the mirror's image centre, 1 on its silhouette, the
definition of :mod:`spherecat.scene.posegen`); ``< RIM_FRACTION`` is "centre", the rest "rim".

Held-out points: the camera frame cannot be shared (the central model's frame is its
own), but the board frame is: each model predicts held-out board-frame points with its
own fitted pose of that board, and the true pixels come from the true rig and the true
pose (noise-free). Two sets per view: ``in_plane``, the square centres and edge
mid-points between the corners (interpolation on the calibration planes), and
``off_plane``, the corner grid lifted ``OFF_PLANE_SQUARES`` squares along the board
normal to both sides (3D points at other depths: there a central model must fail, since
it maps every point of a ray through its single viewpoint to one pixel). Points the true
rig does not see, or that fall outside the image, are left out.

On the paper scene (boards 40-100 mm from the mirror, 15 views, detections = true
pixels + 0.02 px noise) the central model misfits the corners themselves: RMS 0.68 px
(0.49 centre, 0.97 rim) against the sphere model's 0.028 px, the noise level. That
misfit is systematic, so it persists between the corners (in-plane held-out RMS
0.59 px, sphere 0.007 px); off the planes (24 mm) the parallax adds to it: 3.3 px RMS,
up to 48 px at the rim (sphere 0.016 px). The central model's figures are model error:
at 0.05 px noise they are the same to 0.01 px. With the boards far from the mirror (150-450 mm, 45 degrees tilt)
the viewpoint spread is small: central RMS 0.044 px, in-plane 0.030 px, off-plane
0.29 px.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

import spherecat as sc
from spherecat.report import figures
from spherecat.io.atomic import write_bytes
from spherecat.render.truth import Truth, load_truth
from spherecat.scene.posegen import Pose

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
#: Radial fraction (of the limb angle) that splits "centre" from "rim".
RIM_FRACTION = 0.5
#: Off-plane held-out points: the corner grid lifted this many squares to each side.
OFF_PLANE_SQUARES = 2.0
#: Residual given to a corner the model cannot image at trial parameters (scipy fit), px.
UNIMAGED_RESIDUAL_PX = 1.0e3

_TANGENTIAL = cv2.omnidir.CALIB_FIX_P1 | cv2.omnidir.CALIB_FIX_P2
# Columns of omnidir.projectPoints' Jacobian (om, T, fx, fy, s, cx, cy, xi, k1, k2, p1, p2)
# that the scipy fit uses: its intrinsics are (fx, fy, cx, cy, xi, k1, k2, p1, p2), skew 0.
_JAC_INTRINSIC_COLS = (6, 7, 9, 10, 11, 12, 13, 14, 15)


def flag_names(flags: int) -> tuple[str, ...]:
    """The names of the omnidir flags set in ``flags``."""
    return tuple(name for name, bit in FLAG_NAMES.items() if flags & bit)


# --------------------------------------------------------------------------- the model


def project_unified(points, K, xi, dist=None):
    """Pixels (..., 2) of points (..., 3) given in the unified model's frame (mm).

    K (3, 3), xi (float), dist (k1, k2, p1, p2) or None. Values are
    ``cv2.omnidir.projectPoints``'; NaN where the point has no image
    (``z + xi |X| <= 0``) or is not finite.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim < 1 or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape (..., 3), got {points.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
    D = np.zeros(4) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    if D.shape != (4,):
        raise ValueError(f"dist: expected 4 numbers (k1, k2, p1, p2), got shape {D.shape}")
    flat = points.reshape(-1, 3)
    norm = np.linalg.norm(flat, axis=-1)
    ok = np.isfinite(flat).all(axis=-1) & (flat[:, 2] + float(xi) * norm > 0)
    out = np.full(flat.shape[:-1] + (2,), np.nan)
    if ok.any():
        pix, _ = cv2.omnidir.projectPoints(flat[ok].reshape(1, -1, 3), np.zeros(3), np.zeros(3), K,
                                           float(xi), D.reshape(1, 4))
        out[ok] = pix.reshape(-1, 2)
    return out.reshape(points.shape[:-1] + (2,))


def _board_to_model(points_board):
    # The fitted pose maps the board with its z axis negated (see the module doc).
    return np.asarray(points_board, dtype=np.float64) * np.array([1.0, 1.0, -1.0])


def _project_posed(points_board, rvec, tvec, K, xi, dist):
    R = Rotation.from_rotvec(rvec).as_matrix()
    return project_unified(_board_to_model(points_board) @ R.T + tvec, K, xi, dist)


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
class CentralResult:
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
        return _project_posed(points, self.rvecs[view], self.tvecs[view], self.K, self.xi, self.dist)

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


# --------------------------------------------------------------------------- fitting


def calibrate_central(board, observations, image_size, *, center_px=None, solver="auto",
                      flags=DEFAULT_FLAGS, criteria=DEFAULT_CRITERIA, max_rms_px=MAX_RMS_PX,
                      min_views=MIN_VIEWS) -> CentralResult:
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
    """Pose of the z-negated board that points along unit ``rays``, by cv2.solvePnP."""
    mean = rays.mean(axis=0)
    if np.linalg.norm(mean) < 1e-6:
        return None
    rot, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [mean / np.linalg.norm(mean)])
    local = rot.apply(rays)
    if np.any(local[:, 2] < 0.05):
        return None
    normalized = local[:, :2] / local[:, 2:]
    ok, rvec, tvec = cv2.solvePnP(_board_to_model(points_board), normalized.reshape(-1, 1, 2), np.eye(3), None,
                                  flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    R = rot.inv().as_matrix() @ Rotation.from_rotvec(np.ravel(rvec)).as_matrix()
    return Rotation.from_matrix(R).as_rotvec(), rot.inv().apply(np.ravel(tvec))


def _fit_scipy(board, obs, found, views, size, center):
    """The unified model (skew 0) by least_squares; returns (_Solution or None, message)."""
    center = np.asarray(center, dtype=np.float64)
    pts = {v: _board_to_model(board.points[found[v]]) for v in views}
    px = {v: obs[v][found[v]] for v in views}

    def per_view_rms(K, xi, D, rvec, tvec, v):
        pred, _ = cv2.omnidir.projectPoints(pts[v].reshape(1, -1, 3), rvec, tvec, K, xi, D.reshape(1, 4))
        d = np.linalg.norm(pred.reshape(-1, 2) - px[v], axis=-1)
        return float(np.sqrt(np.mean(d ** 2))) if np.isfinite(d).all() else math.inf

    best = None
    for gamma in np.geomspace(0.05, 2.0, 25) * max(size):
        K = np.array([[gamma, 0.0, center[0]], [0.0, gamma, center[1]], [0.0, 0.0, 1.0]])
        starts, scores = {}, []
        for v in views:
            pose = _pose_from_rays(board.points[found[v]], _stereographic_rays(px[v], gamma, center))
            if pose is None:
                scores.append(math.inf)
                continue
            starts[v] = pose
            scores.append(per_view_rms(K, 1.0, np.zeros(4), pose[0], pose[1], v))
        score = float(np.median(scores))
        if math.isfinite(score) and (best is None or score < best[0]):
            best = (score, gamma, starts)
    if best is None:
        return None, "no focal length in the scan gave initial poses"
    score0, gamma, starts = best
    fit_views = [v for v in views if v in starts]
    n = len(fit_views)
    x0 = np.concatenate([[gamma, gamma, center[0], center[1], 1.0, 0.0, 0.0, 0.0, 0.0],
                         *[np.r_[starts[v][0], starts[v][1]] for v in fit_views]])
    counts = [int(found[v].sum()) for v in fit_views]
    rows0 = np.r_[0, np.cumsum(2 * np.array(counts))]
    m = int(rows0[-1])

    def unpack(x):
        K = np.array([[x[0], 0.0, x[2]], [0.0, x[1], x[3]], [0.0, 0.0, 1.0]])
        return K, float(x[4]), x[5:9].copy()

    def evaluate(x):
        K, xi, D = unpack(x)
        res = np.empty(m)
        J = np.zeros((m, x0.size))
        for i, v in enumerate(fit_views):
            p = x[9 + 6 * i: 15 + 6 * i]
            pred, jac = cv2.omnidir.projectPoints(pts[v].reshape(1, -1, 3), p[:3].copy(), p[3:].copy(), K, xi,
                                                  D.reshape(1, 4))
            r = (pred.reshape(-1, 2) - px[v]).ravel()
            bad = ~np.isfinite(r) | ~np.isfinite(jac).all(axis=1)
            r[bad] = UNIMAGED_RESIDUAL_PX
            jac[bad] = 0.0
            rows = slice(rows0[i], rows0[i + 1])
            res[rows] = r
            J[rows, :9] = jac[:, list(_JAC_INTRINSIC_COLS)]
            J[rows, 9 + 6 * i: 15 + 6 * i] = jac[:, :6]
        return res, J

    cache = {}

    def fun(x):
        cache["x"], (cache["r"], cache["J"]) = x.copy(), evaluate(x)
        return cache["r"]

    def jac(x):
        if "x" not in cache or not np.array_equal(cache["x"], x):
            fun(x)
        return cache["J"]

    # MINPACK's Levenberg-Marquardt: a dense QR of this small problem (no bounds needed,
    # xi and the focal lengths are checked afterwards).
    sol = least_squares(fun, x0, jac=jac, method="lm", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12,
                        max_nfev=2000)
    K, xi, D = unpack(sol.x)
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
        return CentralResult("failed", "none", message, tuple(attempts), np.full((3, 3), np.nan), math.nan,
                             np.full(4, np.nan), rvecs, tvecs, used, residuals, math.nan, math.nan, math.nan, 0,
                             size)
    for v in sol.rvecs:
        used[v] = True
        rvecs[v] = sol.rvecs[v]
        tvecs[v] = sol.tvecs[v]
        residuals[v] = obs[v] - _project_posed(board.points, rvecs[v], tvecs[v], sol.K, sol.xi, sol.dist)
    d = np.linalg.norm(residuals, axis=-1)
    d = d[np.isfinite(d)]
    rms = float(np.sqrt(np.mean(d * d)))
    message = (f"{sol.solver}: {int(used.sum())} of {V} views, {d.size} corners, rms {rms:.4f} px "
               f"({len(attempts)} attempt(s))")
    return CentralResult("ok", sol.solver, message, tuple(attempts), sol.K, sol.xi, sol.dist, rvecs, tvecs,
                         used, residuals, rms, float(d.mean()), float(d.max()), int(d.size), size)


# --------------------------------------------------------------------------- comparison


def radial_fraction(rig, pixels):
    """Radial fraction (...) of pixels (..., 2) in the mirror's image.

    The angle between each pixel's viewing ray and the direction to the mirror centre,
    over the limb angle ``asin(r/|c|)``: 0 at the mirror's image centre, 1 on its
    silhouette. NaN where the pixel cannot be unprojected.
    """
    cam = rig.camera.unproject(np.asarray(pixels, dtype=np.float64))
    rays, valid = cam.direction, cam.valid
    c = rig.mirror.center
    axis = c / np.linalg.norm(c)
    limb = math.asin(rig.mirror.radius / float(np.linalg.norm(c)))
    angle = np.arccos(np.clip(rays @ axis, -1.0, 1.0))
    return np.where(valid, angle / limb, np.nan)


def heldout_points(board):
    """The held-out board-frame points (mm): {"in_plane": (M, 3), "off_plane": (2 N, 3)}.

    in_plane: the square centres, then the mid-points of the square sides along x and
    along y, between the inner corners. off_plane: the corners lifted
    ``OFF_PLANE_SQUARES * square`` to the -z side (printed face, towards the mirror),
    then to the +z side.
    """
    s = board.square
    i, j = np.meshgrid(np.arange(board.cols - 1), np.arange(board.rows - 1))
    centres = np.stack([(i + 0.5) * s, (j + 0.5) * s], axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(board.cols - 1), np.arange(board.rows))
    along_x = np.stack([(i + 0.5) * s, j * s], axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(board.cols), np.arange(board.rows - 1))
    along_y = np.stack([i * s, (j + 0.5) * s], axis=-1).reshape(-1, 2)
    flat = np.concatenate([centres, along_x, along_y])
    in_plane = np.concatenate([flat, np.zeros((flat.shape[0], 1))], axis=-1)
    lift = np.array([0.0, 0.0, OFF_PLANE_SQUARES * s])
    off_plane = np.concatenate([board.points - lift, board.points + lift])
    return {"in_plane": in_plane, "off_plane": off_plane}


@dataclass(frozen=True, eq=False)
class Comparison:
    """Both models scored on the same data (see :func:`evaluate`).

    view_ids: the V views compared (detected, calibrated by the sphere model, and kept by
    the central fit). observed (V, N, 2): detected corners. residuals: {"sphere",
    "central"} -> (V, N, 2) observed - predicted, NaN where not scored (a corner is scored
    when both models predict it). radial (V, N): radial fraction of each detected corner.
    heldout: {set: {"sphere": (V, M), "central": (V, M), "true_px": (V, M, 2), "radial":
    (V, M)}}: prediction distances (px), the true pixels and their radial fraction, NaN
    where not scored.
    central: the :class:`CentralResult`. image_size: (width, height). metrics: the
    JSON-ready dict of :func:`compare`. limb: (the mirror's image centre (2,), [the
    centre/rim boundary (K, 2), the mirror's outline (K, 2)]) in px, for the figure.
    """

    view_ids: tuple
    observed: np.ndarray
    residuals: dict
    radial: np.ndarray
    heldout: dict
    central: CentralResult
    image_size: tuple
    metrics: dict
    limb: tuple


def evaluate(truth, detections, sphere, *, central=None, center_px=None) -> Comparison:
    """Score the sphere model and the central model side by side.

    truth: a :class:`spherecat.render.truth.Truth` or the path of truth.json (or of its
    folder). detections: the parsed detections.json ({"views": [{"id", "found",
    "corners_px" with null rows}]}) or its path. sphere: the sphere model's calibration, a
    ``CalibrationResult`` (fields ``mirror``, ``poses`` [(id, Pose)], optionally
    ``intrinsics``), a calib.json dict or its path. central: a :class:`CentralResult`
    already fitted on these detections (views in detections order), or None to fit one
    with :func:`calibrate_central` (``center_px`` passed on).
    """
    rig, board, true_poses = _load_truth(truth)
    detected = _load_detections(detections, board)
    s_mirror, s_poses, s_intrinsics = _load_sphere(sphere)
    camera = rig.camera if s_intrinsics is None else sc.Camera.from_intrinsics(s_intrinsics, rig.camera.size)
    s_rig = sc.Rig(camera, s_mirror)

    ids = [i for i in detected if i in true_poses]
    observed = np.stack([detected[i] for i in ids]) if ids else np.zeros((0, board.n, 2))
    if central is None:
        central = calibrate_central(board, observed, rig.camera.size, center_px=center_px)
    elif central.used.size != len(ids):
        raise ValueError(f"central: fitted on {central.used.size} views, but {len(ids)} views have detections "
                         "and truth")

    keep = [k for k, i in enumerate(ids) if i in s_poses and central.used[k]]
    view_ids = tuple(ids[k] for k in keep)
    obs = observed[keep]
    res_s = np.stack([obs[n] - s_rig.project(s_poses[ids[k]].transform(board.points)).pixels
                      for n, k in enumerate(keep)]) if keep else np.zeros((0, board.n, 2))
    res_c = central.residuals_px[keep]
    scored = np.isfinite(res_s).all(axis=-1) & np.isfinite(res_c).all(axis=-1)
    res_s = np.where(scored[..., None], res_s, np.nan)
    res_c = np.where(scored[..., None], res_c, np.nan)
    radial = radial_fraction(rig, obs) if keep else np.zeros((0, board.n))

    heldout = {}
    for name, pts in heldout_points(board).items():
        rad, err_s, err_c, where = [], [], [], []
        for k in keep:
            true_proj = rig.project(true_poses[ids[k]].transform(pts))
            seen = (np.asarray(true_proj.status) == sc.Status.VISIBLE) & np.asarray(true_proj.in_image, dtype=bool)
            true_px = np.where(seen[:, None], true_proj.pixels, np.nan)
            e_s = np.linalg.norm(s_rig.project(s_poses[ids[k]].transform(pts)).pixels - true_px, axis=-1)
            e_c = np.linalg.norm(central.project(pts, k) - true_px, axis=-1)
            ok = np.isfinite(e_s) & np.isfinite(e_c)
            rad.append(np.where(ok, radial_fraction(rig, np.where(ok[:, None], true_px, 0.0)), np.nan))
            err_s.append(np.where(ok, e_s, np.nan))
            err_c.append(np.where(ok, e_c, np.nan))
            where.append(np.where(ok[:, None], true_px, np.nan))
        empty = np.zeros((0, pts.shape[0]))
        heldout[name] = {"radial": np.array(rad) if keep else empty, "sphere": np.array(err_s) if keep else empty,
                         "central": np.array(err_c) if keep else empty,
                         "true_px": np.array(where) if keep else np.zeros((0, pts.shape[0], 2))}

    metrics = _metrics(res_s, res_c, radial, heldout, central, view_ids, len(ids), OFF_PLANE_SQUARES * board.square)
    return Comparison(view_ids, obs, {"sphere": res_s, "central": res_c}, radial, heldout, central,
                      rig.camera.size, metrics, _limb(rig))


def compare(truth, detections, sphere, *, central=None, center_px=None) -> dict:
    """The side-by-side metrics of :func:`evaluate` as a JSON-ready dict.

    Layout: {"sphere": {...}, "central": {...}, "sphere_ahead": bool, "rms_ratio":
    central RMS / sphere RMS, "views_compared", "views_total", "rim_fraction",
    "off_plane_mm"}, each model with "reprojection" {"all", "centre", "rim"} and
    "heldout" {"in_plane", "off_plane"} -> {"all", "centre", "rim"}, each leaf
    {"n", "mean_px", "max_px", "rms_px"} (floats; None where there are no points). The
    central model adds its fit: status, solver, message, K, xi, dist, views_used,
    attempts. :func:`flatten_metrics` turns it into {dotted name: number}.
    """
    return evaluate(truth, detections, sphere, central=central, center_px=center_px).metrics


def _stats(d):
    d = np.asarray(d, dtype=np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"n": 0, "mean_px": None, "max_px": None, "rms_px": None}
    return {"n": int(d.size), "mean_px": float(d.mean()), "max_px": float(d.max()),
            "rms_px": float(np.sqrt(np.mean(d * d)))}


def _by_region(d, radial):
    d = np.asarray(d, dtype=np.float64)
    centre = radial < RIM_FRACTION
    rim = radial >= RIM_FRACTION
    return {"all": _stats(d), "centre": _stats(d[centre]), "rim": _stats(d[rim])}


def _metrics(res_s, res_c, radial, heldout, central, view_ids, n_total, off_plane_mm):
    out = {}
    for name, res in (("sphere", res_s), ("central", res_c)):
        d = np.linalg.norm(res, axis=-1)
        out[name] = {"reprojection": _by_region(d, radial),
                     "heldout": {h: _by_region(v[name], v["radial"]) for h, v in heldout.items()}}
    out["central"].update(central.summary())
    rms_s = out["sphere"]["reprojection"]["all"]["rms_px"]
    rms_c = out["central"]["reprojection"]["all"]["rms_px"]
    both = rms_s is not None and rms_c is not None
    out["sphere_ahead"] = bool(both and rms_s < rms_c)
    out["rms_ratio"] = float(rms_c / rms_s) if both and rms_s > 0 else None
    out["views_compared"] = list(view_ids)
    out["views_total"] = int(n_total)
    out["rim_fraction"] = RIM_FRACTION
    out["off_plane_mm"] = float(off_plane_mm)
    return out


def flatten_metrics(metrics: dict, prefix: str = "central") -> dict:
    """{dotted name: float} of every number in :func:`compare`'s dict (booleans as 0/1).

    E.g. "central.sphere.reprojection.all.rms_px", "central.rms_ratio",
    "central.sphere_ahead". Lists (attempts, K, views) and strings are left out.
    """
    flat = {}

    def walk(node, name):
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, f"{name}.{key}")
        elif isinstance(node, bool):
            flat[name] = float(node)
        elif isinstance(node, (int, float)) and not isinstance(node, bool):
            flat[name] = float(node)

    walk(metrics, prefix)
    return flat


# --------------------------------------------------------------------------- inputs


def _load_json(source, what):
    if isinstance(source, dict):
        return source
    path = Path(source)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{what}: {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None


def _field(data, key, where):
    try:
        return data[key]
    except (KeyError, TypeError):
        raise ValueError(f"{where}: missing field {key!r}") from None


def _load_truth(truth):
    """(rig, board, {view id: Pose}) from a Truth or the path of truth.json (or its folder)."""
    if not isinstance(truth, Truth):
        truth = load_truth(truth)
    return truth.rig, truth.board, {v.id: v.pose for v in truth.views}


def _load_detections(detections, board):
    """{view id: (N, 2) pixels, NaN where not detected}, in file order."""
    data = _load_json(detections, "detections")
    views = data.get("views", data) if isinstance(data, dict) else data
    if isinstance(views, dict):
        views = [dict(v, id=k) if isinstance(v, dict) and "id" not in v else v for k, v in views.items()]
    out = {}
    for k, view in enumerate(views):
        where = f"detections: views[{k}]"
        view_id = str(_field(view, "id", where))
        corners = view.get("corners_px")
        px = np.full((board.n, 2), np.nan)
        if view.get("found", corners is not None) and corners is not None:
            rows = [[math.nan, math.nan] if c is None else c for c in corners]
            arr = np.array(rows, dtype=np.float64)
            if arr.shape != (board.n, 2):
                raise ValueError(f"{where} ({view_id}): corners_px: expected {board.n} corners, got shape {arr.shape}")
            px = arr
        out[view_id] = px
    return out


def _load_sphere(sphere):
    """(mirror, {id: Pose}, intrinsics (10,) or None) from a CalibrationResult or calib.json."""
    if hasattr(sphere, "mirror") and hasattr(sphere, "poses"):
        if sphere.mirror is None:
            raise ValueError("sphere: the calibration has no mirror (it failed: "
                             f"{getattr(sphere, 'status', '?')})")
        poses = {str(i): p for i, p in sphere.poses}
        intr = getattr(sphere, "intrinsics", None)
        refined = getattr(sphere, "refined_intrinsics", ())
        return sphere.mirror, poses, (np.asarray(intr) if intr is not None and refined else None)
    data = _load_json(sphere, "sphere")
    mir = _field(data, "mirror", "calib")
    mirror = sc.SphericalMirror(_field(mir, "center", "calib: mirror"), _field(mir, "radius", "calib: mirror"))
    poses = {}
    for k, view in enumerate(_field(data, "views", "calib")):
        where = f"calib: views[{k}]"
        poses[str(_field(view, "id", where))] = Pose(_field(view, "rvec", where), _field(view, "tvec", where))
    intr = data.get("intrinsics")
    return mirror, poses, (np.asarray(intr, dtype=np.float64) if intr is not None else None)


# --------------------------------------------------------------------------- figure


def _limb(rig):
    c = rig.mirror.center
    axis = c / np.linalg.norm(c)
    limb = math.asin(rig.mirror.radius / float(np.linalg.norm(c)))
    u = np.cross(axis, [0.0, 0.0, 1.0]) if abs(axis[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    phi = np.linspace(0.0, 2 * np.pi, 181)
    outlines = []
    for frac in (RIM_FRACTION, 1.0):
        a = frac * limb
        rays = (math.cos(a) * axis + math.sin(a) * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w))
        outlines.append(rig.camera.project(rays).pixels)
    return rig.camera.project(axis).pixels, outlines


def residual_figure(comparison: Comparison) -> Figure:
    """Error magnitude across the image, sphere model (left) and central model (right).

    Top row: each detected corner at its pixel, coloured by its reprojection distance
    (px). Bottom row: each off-plane held-out point at its true pixel, coloured by the
    distance between the model's prediction and the truth (px). Each row shares one
    colour scale (up to its 99th percentile); the centre/rim boundary is dotted, the
    mirror's outline dashed. Returns a matplotlib Figure on an Agg canvas.
    """
    w, h = comparison.image_size
    fig = Figure(figsize=(11.0, 9.0), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2, sharex=True, sharey=True)
    m = comparison.metrics
    off = comparison.heldout["off_plane"]
    rows = (
        ("reprojection", "reprojection distance (px)",
         {k: (comparison.observed, np.linalg.norm(v, axis=-1)) for k, v in comparison.residuals.items()},
         lambda key: m[key]["reprojection"]["all"]),
        ("off-plane held-out", "prediction error (px)",
         {k: (off["true_px"], off[k]) for k in ("sphere", "central")},
         lambda key: m[key]["heldout"]["off_plane"]["all"]),
    )
    names = {"sphere": "sphere model (non-central)", "central": f"central model ({m['central']['solver']})"}
    _, outlines = comparison.limb
    for row, (what, label, data, stats_of) in zip(axes, rows):
        finite = np.concatenate([v[np.isfinite(v)] for _, v in data.values()] + [np.zeros(1)])
        norm = Normalize(vmin=0.0, vmax=max(float(np.percentile(finite, 99)), 1e-6))
        scatter = None
        for ax, key in zip(row, ("sphere", "central")):
            px, mag = data[key]
            ok = np.isfinite(mag)
            scatter = ax.scatter(px[ok][:, 0], px[ok][:, 1], c=mag[ok], s=7, cmap="viridis", norm=norm,
                                 edgecolors="none")
            for outline, style in zip(outlines, (":", "--")):
                ax.plot(outline[:, 0], outline[:, 1], style, color="0.4", lw=0.8)
            st = stats_of(key)
            text = "no points" if st["n"] == 0 else (
                f"rms {st['rms_px']:.3f}  mean {st['mean_px']:.3f}  max {st['max_px']:.3f} px")
            ax.set_title(f"{names[key]}: {what}\n{text}", fontsize=9)
            ax.set_xlim(-0.5, w - 0.5)
            ax.set_ylim(h - 0.5, -0.5)
            ax.set_aspect("equal")
        row[0].set_ylabel("v (px)")
        fig.colorbar(scatter, ax=list(row), label=label, shrink=0.85)
    for ax in axes[-1]:
        ax.set_xlabel("u (px)")
    return fig


# --------------------------------------------------------------------------- entry point


def run_baseline(directory, calibration=None, *, figure_path=None, center_px=None) -> dict:
    """:func:`compare` on a rendered set: DIR/truth.json, DIR/detections.json and the
    sphere calibration (a CalibrationResult, a calib.json dict or path; None reads
    DIR/calib.json). figure_path: where to write :func:`residual_figure` as PNG
    (atomically), or None. Returns the metrics dict.
    """
    directory = Path(directory)
    calibration = directory / "calib.json" if calibration is None else calibration
    comparison = evaluate(directory / "truth.json", directory / "detections.json", calibration,
                          center_px=center_px)
    if figure_path is not None:
        write_bytes(figure_path, figures.png(residual_figure(comparison)))
    return comparison.metrics


def _finite_or_none(value):
    if isinstance(value, np.ndarray):
        return [_finite_or_none(v) for v in value.tolist()]
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    value = float(value)
    return value if math.isfinite(value) else None
