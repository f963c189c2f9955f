"""Board pose from detected corners, through the non-central mirror camera (resection).

``estimate_pose(rig, board, pixels)`` finds the board -> camera pose (Rodrigues rvec,
tvec in mm, ``X_cam = R @ P_board + t``) that best explains the detected corners of one
view, with the rig (camera and mirror) held fixed.

Method, in three stages:

1. *Linear.* Each usable corner is back-projected (``rig.backproject``) to a ray with
   origin ``o_k`` on the mirror and unit direction ``d_k``;
   :func:`spherecat.model.poses.pose_from_rays` solves the board corners onto those
   rays linearly (a central approximation about the point closest to all rays, then
   the non-central translation).
2. *Object space.* Least squares on the angle-weighted distance of each corner from
   its ray: smooth and defined for every pose, so it cannot get stuck on corners that
   the forward projection cannot see.
3. *Image space.* Least squares on the forward-projection (FP) reprojection error in
   pixels, with the analytic Jacobian ``d_pixels/d_points @ d_points/d_pose``.

Failures are a result, never an exception: fewer than 4 usable corners (masked,
non-finite, or off the mirror when back-projected), or corners that the fitted pose
cannot see, give ``ok=False`` and a message. A wrong array shape is a ``ValueError``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

import spherecat as sc
from spherecat.model.poses import Pose, pose_from_rays, transform

#: Residual (px, per coordinate) given to the least-squares solvers for a corner whose
#: forward projection does not exist at the trial parameters (hidden, inside the
#: mirror, ...). Its Jacobian is zero. A step that loses a corner therefore raises the
#: cost far above any real reprojection error and the trust-region solver rejects it.
INVALID_RESIDUAL_PX = 1.0e3

#: Fewest usable corners for a pose (6 unknowns, 2 equations per corner, planar board).
MIN_CORNERS = 4


@dataclass(frozen=True)
class PoseEstimate:
    """Result of :func:`estimate_pose`.

    pose: the fitted board -> camera pose, or None when none could be fitted.
    rms_px, max_px: RMS and largest reprojection distance (px) over the corners used.
    residuals_px: (N,) reprojection distance of every board corner at ``pose``; NaN
        for corners not used (masked, non-finite pixels, rays missing the mirror) and
        for corners the pose cannot see.
    ok: True when a pose was fitted and every corner used is visible at it.
    message: what happened, in words.
    n_used: number of corners used in the fit.
    """

    pose: Pose | None
    rms_px: float
    max_px: float
    residuals_px: np.ndarray
    ok: bool
    message: str
    n_used: int = 0


def project_residuals(rig, points_cam, pixels, jacobian=False):
    """FP reprojection residuals ``project(points) - pixels`` with the invalid fallback.

    points_cam (N, 3) mm, pixels (N, 2). Returns residuals (N, 2), visible (N,) bool and,
    with ``jacobian=True``, d_residuals / d_points (N, 2, 3) (else None). Corners not
    visible get :data:`INVALID_RESIDUAL_PX` in both coordinates and a zero Jacobian.
    """
    proj = rig.project(points_cam, jacobian=jacobian)
    visible = (np.asarray(proj.status) == sc.Status.VISIBLE) & np.isfinite(proj.pixels).all(axis=-1)
    res = np.where(visible[:, None], proj.pixels - pixels, INVALID_RESIDUAL_PX)
    d_points = np.where(visible[:, None, None], proj.d_points, 0.0) if jacobian else None
    return res, visible, d_points


def check_corners(board, pixels, mask, name=""):
    """(pixels (N, 2) float64, usable (N,) bool) for one view's corners of ``board``.

    usable = mask (None: all) and finite pixels. A wrong shape raises ValueError naming
    the field, after ``name`` (e.g. "observations[3] (view_003): ").
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.shape != (board.n, 2):
        raise ValueError(f"{name}pixels: expected shape ({board.n}, 2) for the {board.cols}x{board.rows} board, "
                         f"got {pixels.shape}")
    use = np.isfinite(pixels).all(axis=-1)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != (board.n,):
            raise ValueError(f"{name}mask: expected shape ({board.n},), got {mask.shape}")
        use &= mask.astype(bool)
    return pixels, use


def _refine_object_space(x0, P, origins, directions):
    """Stage 2: angle-weighted point-to-ray distances, 3 residuals per corner."""
    proj = np.eye(3) - directions[:, :, None] * directions[:, None, :]
    points0 = transform(x0[:3], x0[3:], P)
    depth = np.einsum("na,na->n", directions, points0 - origins)
    weight = 1.0 / np.maximum(depth, 1e-3 * np.abs(depth).max() + 1e-9)

    def fun(x):
        pts = transform(x[:3], x[3:], P)
        return (weight[:, None] * np.einsum("nab,nb->na", proj, pts - origins)).ravel()

    def jac(x):
        _, d = transform(x[:3], x[3:], P, jacobian=True)
        return (weight[:, None, None] * np.einsum("nab,nbk->nak", proj, d)).reshape(-1, 6)

    return least_squares(fun, x0, jac=jac, method="lm").x


def _refine_image_space(rig, x0, P, pixels):
    """Stage 3: FP reprojection error (px), analytic Jacobian."""

    def fun(x):
        pts = transform(x[:3], x[3:], P)
        return project_residuals(rig, pts, pixels)[0].ravel()

    def jac(x):
        pts, d = transform(x[:3], x[3:], P, jacobian=True)
        d_points = project_residuals(rig, pts, pixels, jacobian=True)[2]
        return np.einsum("nab,nbk->nak", d_points, d).reshape(-1, 6)

    return least_squares(fun, x0, jac=jac, method="trf", x_scale="jac")


def _failure(board, message, n_used=0):
    return PoseEstimate(None, np.nan, np.nan, np.full(board.n, np.nan), False, message, n_used)


def estimate_pose(rig, board, pixels, mask=None) -> PoseEstimate:
    """Fit the pose of ``board`` to its detected corners seen through ``rig``.

    rig: sc.Rig (camera and mirror, held fixed). board: spherecat.scene.board.Board.
    pixels: (board.n, 2) detected corners in board order (OpenCV pixels); NaN rows are
        ignored. mask: optional (board.n,) bool, True for corners to use.
    Returns a :class:`PoseEstimate`; never raises for geometry (too few corners, rays
    missing the mirror, an unfittable ordering), only for wrong shapes (ValueError).
    A wrong corner ordering (e.g. a handedness flip) still yields a pose, with a large
    ``rms_px``: comparing ``rms_px`` across orderings is up to the caller.
    """
    pixels, use = check_corners(board, pixels, mask)
    if use.sum() < MIN_CORNERS:
        return _failure(board, f"only {int(use.sum())} usable corners (need >= {MIN_CORNERS})", int(use.sum()))
    rays = rig.backproject(pixels[use])
    hit = np.asarray(rays.valid, dtype=bool) & np.isfinite(rays.origin).all(-1) & np.isfinite(rays.direction).all(-1)
    idx = np.flatnonzero(use)[hit]
    if idx.size < MIN_CORNERS:
        return _failure(board, f"only {idx.size} corners back-project onto the mirror (need >= {MIN_CORNERS})",
                        idx.size)
    P = board.points[idx]
    origins, directions = rays.origin[hit], rays.direction[hit]

    start = pose_from_rays(P, origins, directions)
    if start is None:
        return _failure(board, f"the {idx.size} corners' rays give no linear pose", idx.size)
    x = _refine_object_space(np.r_[start.rvec, start.tvec], P, origins, directions)
    sol = _refine_image_space(rig, x, P, pixels[idx])
    pose = Pose(sol.x[:3], sol.x[3:])

    residuals = np.full(board.n, np.nan)
    res, visible, _ = project_residuals(rig, pose.transform(P), pixels[idx])
    residuals[idx[visible]] = np.linalg.norm(res[visible], axis=-1)
    if not visible.any():
        return PoseEstimate(pose, np.nan, np.nan, residuals, False,
                            f"none of the {idx.size} corners is visible at the fitted pose", idx.size)
    used = residuals[idx[visible]]
    rms, worst = float(np.sqrt(np.mean(used**2))), float(used.max())
    if not visible.all():
        return PoseEstimate(pose, rms, worst, residuals, False,
                            f"{int((~visible).sum())} of {idx.size} corners are not visible at the fitted pose",
                            idx.size)
    if not np.isfinite(sol.x).all() or sol.status <= 0:
        return PoseEstimate(pose, rms, worst, residuals, False, f"refinement failed: {sol.message}", idx.size)
    return PoseEstimate(pose, rms, worst, residuals, True, f"fitted to {idx.size} corners", idx.size)
