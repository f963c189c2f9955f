"""Mirror calibration: the sphere's centre and radius plus every board pose, by bundle adjustment.

Unknowns, the order of ``x`` and of the covariance (``CalibrationResult.names``): the
mirror ``(cx, cy, cz, r)`` in mm (camera frame), then per view the board -> camera pose
``(rvec (rad), tvec (mm))``, then optionally some camera intrinsics (in the order of
``spherecat.model.camera.INTRINSICS``). The fit minimises the squared forward-projection (FP)
reprojection error, in pixels, of every detected corner,
``sum_k |rig.project(R_v P_k + t_v) - u_k|^2``, with
``scipy.optimize.least_squares(method="trf")``.

Jacobian
    Analytic, assembled as a CSR matrix: the two residual rows (u, v) of a corner depend
    on the 4 mirror parameters, the 6 of its view's pose and the refined intrinsics
    only. The default trust-region solver is ``tr_solver="exact"``, which needs the
    matrix dense, so it is handed over densified; ``tr_solver="lsmr"`` takes the CSR
    matrix itself. Why exact: the problem is nearly degenerate (scaling the mirror
    about the camera while sliding every board along its rays changes the image by
    very little; corr(r, |c|) is 0.99 on the paper scene and 0.9999 with boards far
    from the mirror), and trf's lsmr subproblem solver stalls in that valley, ending
    away from the optimum with "ftol satisfied" (measured with far boards: radius
    1.3-2.5 mm off, a different answer per start, 200-500 evaluations, against 20-40
    for exact; with tight lsmr tolerances it converges, but 5-10x slower). The finite-difference alternatives
    (``jacobian="2-point" | "3-point"``, optionally with ``jac_sparsity``) exist to
    reproduce the paper's Table 1 (benchmarks/bench_calibration.py).
Bounds
    The centre within a box around the start (half-width ``max(25 mm, r0 / 2)``), the
    radius in ``[r0 / 2, 2 r0]``, the radius capped below the box's distance from the
    camera so that the camera stays outside the mirror. Poses and intrinsics are free.
Invisible corners
    A corner that the FP cannot see at trial parameters (not ``Status.VISIBLE``), or
    parameters that make no valid rig, get the constant residual
    ``resection.INVALID_RESIDUAL_PX`` with a zero Jacobian, never NaN: such a step raises
    the cost far above any reprojection error and the trust-region solver rejects it.
    Usable corners left out of the final fit are counted in ``n_dropped``; those not
    visible at the optimum (``n_invalid``) are left out of the statistics.
Initialisation, in stages
    The given rig's mirror (:func:`perturbed_mirror` makes the seeded start that
    :func:`calibrate_dataset` uses by default) and each board pose from
    :func:`spherecat.calib.resection.estimate_pose` with that mirror (back-projection, a
    rigid fit, then a per-view FP refinement): no pose prior. A corner whose pixel
    does not back-project onto the start's mirror cannot be matched yet (a 10 mm error
    on a 25 mm sphere moves the mirror's image by ~150 px), and pulling it in from there
    drove the fit into false minima. So the first fit uses the corners that resection
    used, and each further fit (at most :data:`MAX_STAGES` in all) re-admits, at the
    previous optimum, every usable corner visible there and re-tries the views left
    out, until the admitted set stops changing. The last fit therefore works on the same
    corners whatever the start, and reaches the same optimum (measured: the 16 corners
    of the +-10 mm, +-1 % start box on every scene in scenes/ agree to 2e-4 mm). A
    good start needs one fit.
Outliers
    One bad corner (a detector slip of 2-50 px) biased the plain fit by up to 13 sigma
    and still ended "converged" (issue 9, item 12). After the last stage, every corner
    is tested: sigma is the robust noise estimate (:func:`robust_sigma`, the MAD of the
    per-coordinate residuals), and a corner whose reprojection distance exceeds
    ``OUTLIER_K * sigma`` (5.26 sigma: a good corner is rejected with probability 1e-6
    under Gaussian noise) is flagged. When none is, the stage's fit stands as it is.
    Otherwise a robust fit (``loss="huber"``, ``f_scale = 1.345 sigma``) on every corner
    finds the bulk's optimum, then plain fits on the inliers alternate with re-testing
    every corner (re-admitting those that fit again) until the flagged set stops
    changing (at most :data:`MAX_REJECTION_ROUNDS`). The last plain fit gives the result
    and the covariance; the rejected corners are listed in ``outliers`` and calib.json.
    Each view keeps at least ``MIN_CORNERS`` corners. Measured on the issue's scene
    (quick.toml, 6 views 40-120 mm away, its renders): a corner moved by 2, 5, 10 or
    50 px changed the radius by 0.05 mm (0.2 sigma; it is the most influential corner),
    against 0.59, 1.48, 2.97 and 5.94 mm before. Real detections have heavier tails than
    Gaussian: on the paper scene's renders the rule rejects the 2 worst of 720 corners
    (detection errors 0.102 and 0.078 px against a mean of 0.019 px).
Uncertainty
    ``cov = s^2 (J^T J)^-1`` at the optimum with ``s^2 = 2 cost / (m - n)`` (m residuals,
    n unknowns); the std of every unknown; corr(r, |c|) and the std of derived
    quantities (``|c|``, the vertex distance ``|c| - r``, the angular radius
    ``asin(r / |c|)``) by the delta method.
Failures
    A status, never a traceback: see :data:`STATUSES`. Views without usable corners, or
    whose initial pose fails, are skipped and listed with the reason.

``calibrate_dataset(DIR)`` reads ``DIR/detections.json`` and ``DIR/truth.json`` (camera,
board, and the nominal mirror, used only as the start before perturbation);
``write_calibration`` writes ``calib.json``; ``add_arguments``/``run`` are the
``spherecat calibrate`` command.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

import spherecat as sc
from spherecat.cli import command, non_negative_int
from spherecat.calib.calibfile import CALIB_FILE, MirrorStd, write_calibration
from spherecat.io.outputs import output_file
from spherecat.model.camera import INTRINSICS
from spherecat.calib.resection import INVALID_RESIDUAL_PX, check_corners, estimate_pose
from spherecat.model.poses import Pose, transform

#: status -> meaning. ``success`` is True only for "converged".
STATUSES = {
    "converged": "least_squares met a tolerance with a plausible reprojection error",
    "max_nfev": "least_squares stopped at its evaluation limit",
    "at_bound": "a mirror parameter ended on its bound: the start (or the bounds) is too far off",
    "diverged": "the fit ended with an implausible reprojection error or lost most corners",
    "init_failed": "the initial mirror explains too few views to start (their resection failed)",
    "too_few_views": "fewer than 2 usable views, or fewer residuals than unknowns",
    "no_detections": "no view has usable corners",
}

#: Intrinsics refined by ``refine_intrinsics=True``.
DEFAULT_REFINED_INTRINSICS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
#: Default perturbation of the nominal start: centre per axis (mm), relative radius.
PERTURB_CENTER_MM = 10.0
PERTURB_RADIUS_FRAC = 0.01
MIN_VIEWS = 2
MIN_CORNERS = 4
#: At most this many fits: each admits the corners that the previous fit's mirror can
#: match (see ``_admit``); a start whose mirror image misses some corners needs two.
MAX_STAGES = 4
#: The outlier rule (module doc, "Outliers"): under Gaussian noise of std sigma per
#: coordinate a corner's reprojection distance d has P(d > k sigma) = exp(-k^2 / 2), so
#: k = sqrt(-2 ln OUTLIER_FALSE_REJECTION) = 5.26 rejects a good corner with probability
#: 1e-6 (7e-4 of a corner in the paper scene's 720).
OUTLIER_FALSE_REJECTION = 1e-6
OUTLIER_K = math.sqrt(-2.0 * math.log(OUTLIER_FALSE_REJECTION))
#: Huber's constant (95 % asymptotic efficiency on Gaussian residuals): the robust fit's
#: f_scale is HUBER_K * sigma, so one outlier pulls like a residual of that size.
HUBER_K = 1.345
#: Floor of the noise estimate, px: the renderer and model agree to about 1e-3 px (the
#: spawn-ray bias measured in shared/notes/mitsuba.md), so smaller residual spreads are
#: numerical and a corner within OUTLIER_K of that is never an outlier (noise-free data).
MIN_SIGMA_PX = 1e-3
#: Rejection rounds (plain fit on the inliers, re-test every corner) before stopping.
MAX_REJECTION_ROUNDS = 5


@dataclass
class CalibrationResult:
    """Result of :func:`calibrate` (SciPy style: named fields, ``success``, ``status``).

    mirror: the calibrated SphericalMirror (None when no fit ran); ``rig``: the rig with it.
    std: MirrorStd. pose_std: [(id, (6,) std of rvec (rad) and tvec (mm))].
    poses: [(id, Pose)] of the views used, in input order.
    names, covariance: the unknowns' names and their (n, n) covariance (mm, rad, px).
    correlation_radius_center_distance: corr(r, |c|), delta method.
    derived: {name: (value, std)} for "center_distance" |c| (mm), "vertex_distance"
        |c| - r (mm) and "angular_radius" asin(r/|c|) (rad), delta method.
    residuals_px: [(id, (N,) reprojection distance per board corner, NaN if unused)].
    rms_px, mean_px, max_px, min_px: over the corners used and visible at the optimum.
    sigma_px: sqrt(2 cost / (m - n)), the per-coordinate noise the fit implies.
    n_points (corners in the statistics), n_views, n_params; n_invalid (corners not
    visible at the optimum), n_dropped (usable corners left out of the final fit).
    nfev, njev: least_squares' counts, summed over the fits; n_residual_calls: every
    residual evaluation, finite-difference ones included; n_stages: the fits run.
    cost: 0.5 * sum of squared residuals (px^2) at the optimum, visible corners only.
    time_s: wall time of the call, initial poses included; solve_time_s: least_squares.
    status, success, message: see :data:`STATUSES`. skipped: [(id, reason)].
    intrinsics, intrinsics_std: (10,) in the order ``INTRINSICS`` ((13,),
    ``RATIONAL_INTRINSICS``, for an 8-term camera), std NaN for those held fixed;
    refined_intrinsics: the names refined.
    initial_mirror: the start. jacobian, tr_solver, jac_sparsity: how the fit was run.
    outliers: [(id, corner index, reprojection distance px at the optimum)] of the
    corners rejected by the outlier rule, left out of the final fit and the statistics.
    noise_sigma_px: the robust (MAD) per-coordinate noise estimate the rule used;
    outlier_threshold_px: ``OUTLIER_K * noise_sigma_px``, the distance beyond which a
    corner is an outlier.
    board: the Board; camera: the camera of the result (its refined intrinsics
    included; the start's when no fit ran); camera_source: where its intrinsics came
    from (:func:`calibrate_dataset` sets it; "" otherwise).
    corners: [(id, (index (K,), detected (K, 2) px, residual (K, 2) px = detected -
    re-projected with the calibrated rig and pose, NaN where not visible, outlier (K,)
    bool))] per view used, over the corners of the last fit and the outliers.
    """

    mirror: object | None
    std: MirrorStd
    poses: list
    covariance: np.ndarray
    correlation_radius_center_distance: float
    residuals_px: list
    rms_px: float
    mean_px: float
    max_px: float
    min_px: float
    n_points: int
    n_views: int
    nfev: int
    njev: int
    cost: float
    time_s: float
    status: str
    success: bool
    message: str
    intrinsics: np.ndarray | None = None
    intrinsics_std: np.ndarray | None = None
    refined_intrinsics: tuple = ()
    names: list = field(default_factory=list)
    pose_std: list = field(default_factory=list)
    derived: dict = field(default_factory=dict)
    sigma_px: float = float("nan")
    n_params: int = 0
    n_invalid: int = 0
    n_dropped: int = 0
    n_residual_calls: int = 0
    n_stages: int = 0
    solve_time_s: float = 0.0
    skipped: list = field(default_factory=list)
    initial_mirror: object | None = None
    jacobian: str = "analytic"
    tr_solver: str = "exact"
    jac_sparsity: bool | None = None
    rig: object | None = None
    outliers: list = field(default_factory=list)
    noise_sigma_px: float = float("nan")
    outlier_threshold_px: float = float("nan")
    board: object | None = None
    camera: object | None = None
    camera_source: str = ""
    corners: list = field(default_factory=list)


def perturbed_mirror(mirror, seed, center_mm=PERTURB_CENTER_MM, radius_frac=PERTURB_RADIUS_FRAC):
    """``mirror`` with its centre moved by U(-center_mm, center_mm) mm per axis and its
    radius scaled by 1 + U(-radius_frac, radius_frac), drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    dc = rng.uniform(-center_mm, center_mm, 3)
    dr = rng.uniform(-radius_frac, radius_frac)
    return sc.SphericalMirror(mirror.center + dc, mirror.radius * (1.0 + dr))


def check_observations(board, observations):
    """[(id, pixels, mask)] -> [(id (str), pixels (N, 2) float, usable (N,) bool)].

    usable = mask (None: all) and finite pixels. Wrong shapes raise ValueError naming
    ``observations[i]`` and the field.
    """
    checked = []
    for i, obs in enumerate(observations):
        if len(obs) != 3:
            raise ValueError(f"observations[{i}]: expected (view_id, pixels, mask), got {len(obs)} items")
        view_id, pixels, mask = obs
        pixels, use = check_corners(board, pixels, mask, name=f"observations[{i}] ({view_id}): ")
        checked.append((str(view_id), pixels, use))
    return checked


def mirror_bounds(mirror0, bounds=None):
    """Lower and upper bounds (4,) on (cx, cy, cz, r) for a start ``mirror0``.

    bounds: None for the defaults (module doc) or (lower, upper), 4 numbers each. The
    radius upper bound is capped below the distance from the camera to the centre box.
    Raises ValueError naming ``bounds`` when they are malformed or exclude the start.
    """
    r0, c0 = mirror0.radius, mirror0.center
    if bounds is None:
        half = max(25.0, 0.5 * r0)
        lo, hi = np.r_[c0 - half, 0.5 * r0], np.r_[c0 + half, 2.0 * r0]
    else:
        if len(bounds) != 2:
            raise ValueError("bounds: expected (lower, upper), each 4 numbers (cx, cy, cz, r)")
        lo, hi = (np.array(b, dtype=np.float64).reshape(-1) for b in bounds)
        if lo.shape != (4,) or hi.shape != (4,):
            raise ValueError(f"bounds: expected (lower, upper), each 4 numbers (cx, cy, cz, r), "
                             f"got {lo.shape}, {hi.shape}")
    closest = np.linalg.norm(np.clip(0.0, lo[:3], hi[:3]))
    hi[3] = min(hi[3], (1.0 - 1e-6) * closest)
    start = mirror0.params
    if not np.all(lo < hi) or not np.all((start >= lo) & (start <= hi)):
        raise ValueError(
            f"bounds: the initial mirror {start.tolist()} must lie inside lower {lo.tolist()} < upper {hi.tolist()} "
            "(the radius bound is capped below the centre box's distance from the camera)"
        )
    return lo, hi


def _intrinsic_indices(refine_intrinsics, known=INTRINSICS):
    if refine_intrinsics is False or refine_intrinsics is None:
        return ()
    names = DEFAULT_REFINED_INTRINSICS if refine_intrinsics is True else tuple(refine_intrinsics)
    for name in names:
        if name not in known:
            raise ValueError(f"refine_intrinsics: unknown intrinsic {name!r}; choose from {known}")
    return tuple(known.index(n) for n in dict.fromkeys(names))


class CalibrationProblem:
    """The bundle adjustment's residuals and sparse Jacobian, for a fixed corner set.

    rig0: sc.Rig (its camera gives the fixed intrinsics and the image size). board:
    Board. views: [(id, pixels (N, 2), usable (N,) bool)] as :func:`check_observations`
    returns them. intrinsics: indices into ``INTRINSICS`` of the refined intrinsics.
    Parameter vector: ``pack(mirror_params, poses, intrinsics)``. Residual order: corner
    by corner in view order, (u, v) each, in px.
    """

    def __init__(self, rig0, board, views, intrinsics=()):
        self.rig0, self.board = rig0, board
        self.ids = [v[0] for v in views]
        self.intr_idx = np.asarray(intrinsics, dtype=int)
        self.n_views = len(views)
        self.view = np.concatenate([np.full(int(u.sum()), i) for i, (_, _, u) in enumerate(views)])
        self.corner = np.concatenate([np.flatnonzero(u) for _, _, u in views])
        self.points = board.points[self.corner]
        self.pixels = np.concatenate([px[u] for _, px, u in views])
        self._select = [np.flatnonzero(self.view == v) for v in range(self.n_views)]
        self.n_params = 4 + 6 * self.n_views + self.intr_idx.size
        m, k = self.points.shape[0], 10 + self.intr_idx.size
        # Every row's non-zeros, in ascending column order: mirror, its pose, intrinsics.
        cols = np.concatenate([
            np.broadcast_to(np.arange(4), (m, 4)),
            4 + 6 * self.view[:, None] + np.arange(6),
            np.broadcast_to(4 + 6 * self.n_views + np.arange(self.intr_idx.size), (m, self.intr_idx.size)),
        ], axis=1)
        self._indices = np.repeat(cols, 2, axis=0).ravel()
        self._indptr = np.arange(0, 2 * m * k + 1, k)
        self.shape = (2 * m, self.n_params)
        self.calls = 0
        self.dense = False
        self._cache = None

    def pack(self, mirror_params, poses, intrinsics=None):
        """x from the mirror (4,), poses [(rvec, tvec)] or [Pose] and the full (10,) intrinsics."""
        vec = self.rig0.camera.intrinsics if intrinsics is None else np.asarray(intrinsics, dtype=np.float64)
        flat = [np.r_[p.rvec, p.tvec] if isinstance(p, Pose) else np.r_[p[0], p[1]] for p in poses]
        return np.concatenate([np.asarray(mirror_params, dtype=np.float64), *flat, vec[self.intr_idx]])

    def csr(self, data):
        """A CSR matrix with this problem's sparsity pattern and the given (2m*(10+k),) values."""
        return scipy.sparse.csr_matrix((data, self._indices, self._indptr), shape=self.shape)

    @property
    def sparsity(self):
        return self.csr(np.ones(self._indices.size))

    def rig_at(self, x):
        """The rig for parameters ``x``, or None where they make no valid mirror or camera."""
        try:
            rig = self.rig0.with_mirror(sc.SphericalMirror.from_params(x[:4]))
            if self.intr_idx.size:
                vec = self.rig0.camera.intrinsics.copy()
                vec[self.intr_idx] = x[4 + 6 * self.n_views:]
                rig = rig.with_camera(sc.Camera.from_intrinsics(vec, self.rig0.camera.size))
            return rig
        except ValueError:
            return None

    def evaluate(self, x, jacobian=False):
        """(residuals (2m,), visible (m,) bool, CSR Jacobian (2m, n) or None)."""
        self.calls += 1
        m = self.points.shape[0]
        rig = self.rig_at(x)
        if rig is None:
            jac = self.csr(np.zeros(self._indices.size)) if jacobian else None
            return np.full(2 * m, INVALID_RESIDUAL_PX), np.zeros(m, dtype=bool), jac
        poses = x[4:4 + 6 * self.n_views].reshape(self.n_views, 6)
        points = np.empty((m, 3))
        d_pose = np.empty((m, 3, 6)) if jacobian else None
        for v, sel in enumerate(self._select):
            if jacobian:
                points[sel], d_pose[sel] = transform(poses[v, :3], poses[v, 3:], self.points[sel], jacobian=True)
            else:
                points[sel] = transform(poses[v, :3], poses[v, 3:], self.points[sel])
        proj = rig.project(points, jacobian=jacobian)
        visible = (np.asarray(proj.status) == sc.Status.VISIBLE) & np.isfinite(proj.pixels).all(axis=-1)
        res = np.where(visible[:, None], proj.pixels - self.pixels, INVALID_RESIDUAL_PX).ravel()
        if not jacobian:
            return res, visible, None
        blocks = [proj.d_mirror, np.einsum("nab,nbk->nak", proj.d_points, d_pose)]
        if self.intr_idx.size:
            blocks.append(proj.d_intrinsics[:, :, self.intr_idx])
        data = np.concatenate(blocks, axis=2)
        data[~visible] = 0.0
        return res, visible, self.csr(data.ravel())

    def fun(self, x):
        """Residuals only (what the finite-difference runs evaluate)."""
        return self.evaluate(x)[0]

    def fun_with_jacobian(self, x):
        """Residuals, keeping the Jacobian for the ``jac`` call least_squares makes next."""
        res, _, jac = self.evaluate(x, jacobian=True)
        self._cache = (x.copy(), jac)
        return res

    def jac(self, x):
        if self._cache is not None and np.array_equal(self._cache[0], x):
            jac = self._cache[1]
        else:
            jac = self.evaluate(x, jacobian=True)[2]
        return jac.toarray() if self.dense else jac


def _covariance(jac_dense, cost, m, n):
    """s^2 (J^T J)^-1 with column equilibration. Unknowns touched by a direction the data
    do not determine (relative singular value < 1e-12) get an infinite variance."""
    if m <= n:
        return np.full((n, n), np.nan), "no covariance: fewer residuals than unknowns"
    scale = np.linalg.norm(jac_dense, axis=0)
    scale[scale == 0] = 1.0
    _, s, vt = np.linalg.svd(jac_dense / scale, full_matrices=False)
    keep = s > s[0] * 1e-12
    cov = 2.0 * cost / (m - n) * ((vt[keep].T / s[keep] ** 2) @ vt[keep]) / np.outer(scale, scale)
    if keep.all():
        return cov, ""
    lost = (vt[~keep] ** 2).sum(axis=0) > 1e-6
    cov[lost, :] = np.nan
    cov[:, lost] = np.nan
    cov[lost, lost] = np.inf
    return cov, (f"the Jacobian is rank-deficient ({int((~keep).sum())} directions): "
                 f"{int(lost.sum())} unknowns undetermined")


def _derived(params, cov4):
    """{name: (value, std)} of functions of (c, r), by the delta method, and corr(r, |c|)."""
    c, r = params[:3], params[3]
    dist = float(np.linalg.norm(c))
    u = c / dist
    grads = {
        "center_distance": (dist, np.r_[u, 0.0]),
        "vertex_distance": (dist - r, np.r_[u, -1.0]),
        "angular_radius": (float(np.arcsin(r / dist)),
                           np.r_[-r * u / (dist**2 * np.sqrt(1 - (r / dist) ** 2)), 1.0 / np.sqrt(dist**2 - r**2)]),
    }
    derived = {name: (value, float(np.sqrt(g @ cov4 @ g))) for name, (value, g) in grads.items()}
    g = grads["center_distance"][1]
    var_dist = g @ cov4 @ g
    corr = float("nan")
    if var_dist > 0 and cov4[3, 3] > 0:
        corr = float((cov4[3, :3] @ u) / np.sqrt(cov4[3, 3] * var_dist))
    return derived, corr


def initial_poses(rig0, board, observations):
    """{id: PoseEstimate} from :func:`spherecat.calib.resection.estimate_pose` with ``rig0``."""
    views = check_observations(board, observations)
    return {view_id: estimate_pose(rig0, board, px, use) for view_id, px, use in views}


def _empty_result(status, message, *, skipped, mirror0, camera, board, t0, jacobian, tr_solver, n_views=0):
    nan = float("nan")
    return CalibrationResult(
        mirror=None, std=MirrorStd(np.full(3, nan), nan), poses=[], covariance=np.zeros((0, 0)),
        correlation_radius_center_distance=nan, residuals_px=[], rms_px=nan, mean_px=nan, max_px=nan,
        min_px=nan, n_points=0, n_views=n_views, nfev=0, njev=0, cost=nan, time_s=time.perf_counter() - t0,
        status=status, success=False, message=message, skipped=skipped, initial_mirror=mirror0,
        jacobian=jacobian, tr_solver=tr_solver, board=board, camera=camera,
    )


def calibrate(
    rig0,
    board,
    observations,
    *,
    bounds=None,
    refine_intrinsics=False,
    jacobian="analytic",
    jac_sparsity=None,
    x_scale="jac",
    tr_solver="exact",
    ftol=1e-10,
    xtol=1e-10,
    gtol=1e-10,
    max_nfev=None,
    max_rms_px=3.0,
    initial=None,
    skipped=(),
) -> CalibrationResult:
    """Calibrate the mirror and the board poses from detected corners.

    rig0: sc.Rig with the camera (intrinsics fixed unless refined) and the initial mirror.
    board: Board. observations: [(view_id, pixels (board.n, 2), mask (board.n,) bool or
        None)]; NaN pixels count as masked.
    bounds: None (defaults, see the module doc) or (lower (4,), upper (4,)) on
        (cx, cy, cz, r); the start must lie inside.
    refine_intrinsics: False, True (``DEFAULT_REFINED_INTRINSICS``) or names from
        the camera's ``intrinsic_names`` (``INTRINSICS``, plus k4..k6 for 8 terms).
    jacobian: "analytic" (default), "2-point" or "3-point" finite differences.
    jac_sparsity: whether the finite-difference runs get the sparsity pattern; None
        (default) gives it exactly when ``tr_solver="lsmr"`` (least_squares refuses a
        pattern with "exact").
    x_scale, tr_solver ("exact" | "lsmr"), ftol, xtol, gtol, max_nfev: least_squares'.
    max_rms_px: an RMS reprojection distance above this at the end is "diverged".
    initial: optional {id: PoseEstimate or Pose} to start from instead of resection.
    skipped: [(id, reason)] of views the caller already left out, carried into the result.
    Returns a :class:`CalibrationResult`; bad arguments raise ValueError naming them.
    """
    # The matrices here are small (at most a few thousand by a few hundred): BLAS threads
    # only add synchronisation, and on a busy 2-core machine they made the paper-sized
    # solve 10-40x slower (measured: 3-13 s against 0.3-0.5 s single-threaded).
    with threadpool_limits(limits=1, user_api="blas"):
        return _calibrate(rig0, board, observations, bounds=bounds, refine_intrinsics=refine_intrinsics,
                          jacobian=jacobian, jac_sparsity=jac_sparsity, x_scale=x_scale, tr_solver=tr_solver,
                          ftol=ftol, xtol=xtol, gtol=gtol, max_nfev=max_nfev, max_rms_px=max_rms_px,
                          initial=initial, skipped=skipped)


def _calibrate(rig0, board, observations, *, bounds, refine_intrinsics, jacobian, jac_sparsity, x_scale, tr_solver,
               ftol, xtol, gtol, max_nfev, max_rms_px, initial, skipped):
    t0 = time.perf_counter()
    if jacobian not in ("analytic", "2-point", "3-point"):
        raise ValueError(f"jacobian: expected 'analytic', '2-point' or '3-point', got {jacobian!r}")
    if tr_solver not in ("exact", "lsmr"):
        raise ValueError(f"tr_solver: expected 'exact' or 'lsmr', got {tr_solver!r}")
    if jac_sparsity is None:
        jac_sparsity = tr_solver == "lsmr"
    if jacobian != "analytic" and jac_sparsity and tr_solver == "exact":
        raise ValueError("jac_sparsity: least_squares needs tr_solver='lsmr' with a sparsity pattern")
    mirror0 = rig0.mirror
    lo_m, hi_m = mirror_bounds(mirror0, bounds)
    intr_idx = _intrinsic_indices(refine_intrinsics, rig0.camera.intrinsic_names)
    views_all = check_observations(board, observations)
    skipped = list(skipped)
    n_given = len(views_all) + len(skipped)
    common = dict(mirror0=mirror0, camera=rig0.camera, board=board, t0=t0, jacobian=jacobian, tr_solver=tr_solver)

    views = []
    for view_id, px, use in views_all:
        if use.sum() < MIN_CORNERS:
            skipped.append((view_id, f"only {int(use.sum())} usable corners (need >= {MIN_CORNERS})"))
        else:
            views.append((view_id, px, use))
    if not views:
        return _empty_result("no_detections", f"no view has >= {MIN_CORNERS} usable corners "
                             f"({len(views_all)} observations, {len(skipped)} views skipped)",
                             skipped=skipped, **common)

    problem, sol, started, counts = None, None, None, dict(nfev=0, njev=0, calls=0, time=0.0, stages=0)
    options = dict(method="trf", x_scale=x_scale, ftol=ftol, xtol=xtol, gtol=gtol, max_nfev=max_nfev,
                   tr_solver=tr_solver)
    rig, poses, masks_prev, reasons = rig0, {}, None, {}
    for _ in range(MAX_STAGES):
        masks = _admit(rig, board, views, poses, reasons, initial if problem is None else None)
        if _same_masks(masks, masks_prev):
            break
        chosen = [(view_id, px, masks[view_id]) for view_id, px, _ in views if view_id in masks]
        if len(chosen) < MIN_VIEWS:
            if problem is not None:
                break  # keep the last fit; the views it lost are reported below
            status = "init_failed" if len(views) >= MIN_VIEWS else "too_few_views"
            why = "; ".join(f"{i}: {r}" for i, r in reasons.items())
            return _empty_result(status, f"{len(chosen)} usable views (need >= {MIN_VIEWS}); {why}",
                                 skipped=skipped + list(reasons.items()), n_views=len(chosen), **common)
        stage = CalibrationProblem(rig, board, chosen, intr_idx)
        m, n = stage.shape
        if m <= n:
            if problem is not None:
                break
            return _empty_result("too_few_views", f"{m} residuals for {n} unknowns",
                                 skipped=skipped + list(reasons.items()), n_views=len(chosen), **common)
        problem, started, masks_prev = stage, chosen, masks
        x0 = problem.pack(rig.mirror.params, [poses[v[0]] for v in chosen], rig.camera.intrinsics)
        sol = _solve(problem, x0, lo_m, hi_m, jacobian, jac_sparsity, options, counts)
        rig = problem.rig_at(sol.x) or rig
        for v, (view_id, _, _) in enumerate(chosen):
            p = sol.x[4 + 6 * v:10 + 6 * v]
            poses[view_id] = Pose(p[:3], p[3:])
    used = {v[0] for v in started}
    skipped += [(view_id, reasons.get(view_id, "left out")) for view_id, _, _ in views if view_id not in used]
    n_dropped = sum(int((use & ~masks_prev[view_id]).sum()) for view_id, _, use in views if view_id in used)
    common["jac_sparsity"] = bool(jac_sparsity) if jacobian != "analytic" else None
    problem, sol, started, common["outliers"], common["sigma"] = _reject_outliers(
        problem, sol, started, lo_m, hi_m, jacobian, jac_sparsity, options, counts)
    return _finish(problem, sol, board, started, n_given, skipped, lo_m, hi_m, intr_idx, max_rms_px, n_dropped,
                   counts, common)


def _admit(rig, board, views, poses, reasons, initial):
    """{id: corner mask} of the views a stage fits, updating ``poses`` and ``reasons``.

    A view with a current pose keeps the usable corners visible at it. A view without
    one gets a pose from ``initial`` or from resection with ``rig``, and keeps the
    corners that resection could use (their pixels back-project onto the current
    mirror) and that are visible at the fitted pose: a corner whose pixel lies off the
    current mirror's image cannot be matched yet.
    """
    masks = {}
    for view_id, px, use in views:
        pose = poses.get(view_id)
        seen = None
        if pose is None:
            est = estimate_pose(rig, board, px, use) if initial is None else initial.get(view_id)
            if est is None:
                reasons[view_id] = "no initial pose given"
                continue
            if isinstance(est, Pose):
                pose = est
            elif not est.ok:
                reasons[view_id] = f"initial pose failed: {est.message}"
                continue
            else:
                pose, seen = est.pose, use & np.isfinite(est.residuals_px)
        if seen is None:
            proj = rig.project(pose.transform(board.points))
            seen = use & (np.asarray(proj.status) == sc.Status.VISIBLE)
        if seen.sum() < MIN_CORNERS:
            reasons[view_id] = f"only {int(seen.sum())} corners visible at its pose"
            continue
        poses[view_id] = pose
        masks[view_id] = seen
    return masks


def _same_masks(a, b):
    return b is not None and a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _solve(problem, x0, lo_m, hi_m, jacobian, jac_sparsity, options, counts):
    """One least_squares run on ``problem`` from ``x0``; accumulates ``counts``."""
    n = problem.n_params
    bounds = (np.r_[lo_m, np.full(n - 4, -np.inf)], np.r_[hi_m, np.full(n - 4, np.inf)])
    x0 = x0.copy()
    x0[:4] = np.clip(x0[:4], lo_m, hi_m)
    problem.dense = options["tr_solver"] == "exact"
    t = time.perf_counter()
    if jacobian == "analytic":
        sol = least_squares(problem.fun_with_jacobian, x0, jac=problem.jac, bounds=bounds, **options)
    else:
        sol = least_squares(problem.fun, x0, jac=jacobian, jac_sparsity=problem.sparsity if jac_sparsity else None,
                            bounds=bounds, **options)
    counts["time"] += time.perf_counter() - t
    counts["nfev"] += int(sol.nfev)
    counts["njev"] += int(sol.njev or 0)
    counts["calls"] += problem.calls
    counts["stages"] += 1
    return sol


def robust_sigma(residuals):
    """Per-coordinate noise std (px) of residuals (k,) by the median absolute deviation,
    ``1.4826 median|r - median r|`` (consistent for Gaussian noise; a few outliers do not
    move it), floored at :data:`MIN_SIGMA_PX`."""
    r = np.asarray(residuals, dtype=np.float64)
    if r.size == 0:
        return MIN_SIGMA_PX
    return max(MIN_SIGMA_PX, 1.4826 * float(np.median(np.abs(r - np.median(r)))))


def _outlier_test(problem, x, out):
    """(distance (m,) px, NaN where not visible; sigma px; flagged (m,) bool) at ``x`` for
    every corner of ``problem``: sigma from the visible corners not in ``out``, flagged =
    farther than ``OUTLIER_K * sigma``, at most ``n - MIN_CORNERS`` per view (the worst)."""
    res, visible, _ = problem.evaluate(x)
    res = res.reshape(-1, 2)
    sigma = robust_sigma(res[visible & ~out].ravel())
    dist = np.where(visible, np.hypot(res[:, 0], res[:, 1]), np.nan)
    with np.errstate(invalid="ignore"):
        flagged = dist > OUTLIER_K * sigma
    for sel in problem._select:
        extra = int(flagged[sel].sum()) - (sel.size - MIN_CORNERS)
        if extra > 0:
            keep = sel[flagged[sel]][np.argsort(dist[sel][flagged[sel]])[:extra]]
            flagged[keep] = False
    return dist, sigma, flagged


def _reject_outliers(problem, sol, started, lo_m, hi_m, jacobian, jac_sparsity, options, counts):
    """Find and drop the corners that the fit cannot explain (the module doc's rule).

    ``problem``/``sol``/``started``: the last stage's fit on every admitted corner.
    Returns (problem, sol, started, outliers, sigma): the final plain fit on the inliers
    (the stage's own when no corner is flagged) and ``outliers`` [(view id, corner index,
    distance px at the final fit)].
    """
    full = problem
    none = np.zeros(full.points.shape[0], dtype=bool)
    _, sigma, out = _outlier_test(full, sol.x, none)
    if not out.any():
        return problem, sol, started, [], sigma
    robust = {**options, "loss": "huber", "f_scale": HUBER_K * sigma}
    x = _solve(full, sol.x, lo_m, hi_m, jacobian, jac_sparsity, robust, counts).x
    out = none
    for _ in range(MAX_REJECTION_ROUNDS):
        _, sigma, flagged = _outlier_test(full, x, out)
        if np.array_equal(flagged, out) and problem is not full:
            break
        out = flagged
        inliers = _drop(started, full, out)
        problem = CalibrationProblem(full.rig0, full.board, inliers, full.intr_idx)
        sol = _solve(problem, x, lo_m, hi_m, jacobian, jac_sparsity, options, counts)
        x = sol.x
    dist = _outlier_test(full, x, out)[0]
    outliers = [(full.ids[full.view[i]], int(full.corner[i]), float(dist[i])) for i in np.flatnonzero(out)]
    return problem, sol, inliers, outliers, sigma


def _drop(started, problem, out):
    """``started`` [(id, pixels, mask)] with the corners flagged in ``out`` (problem order) unmasked."""
    kept = []
    for v, (view_id, px, use) in enumerate(started):
        mask = use.copy()
        mask[problem.corner[problem._select[v]][out[problem._select[v]]]] = False
        kept.append((view_id, px, mask))
    return kept


def _finish(problem, sol, board, started, n_given, skipped, lo_m, hi_m, intr_idx, max_rms_px, n_dropped,
            counts, common):
    x = sol.x
    res, visible, jac = problem.evaluate(x, jacobian=True)
    rows = np.repeat(visible, 2)
    r_vis = res[rows]
    cost = 0.5 * float(r_vis @ r_vis)
    m, n = int(rows.sum()), problem.n_params
    cov, note = _covariance(jac[rows].toarray(), cost, m, n)
    std = np.sqrt(np.diag(cov))
    derived, corr = _derived(x[:4], cov[:4, :4])

    dist_all = np.full(problem.points.shape[0], np.nan)
    dist_all[visible] = np.hypot(*res.reshape(-1, 2)[visible].T)
    d = dist_all[visible]
    stats = (float(np.sqrt(np.mean(d**2))), float(np.mean(d)), float(np.max(d)), float(np.min(d))) if d.size \
        else (float("nan"),) * 4

    names = ["cx", "cy", "cz", "r"]
    poses, pose_std, residuals = [], [], []
    for v, (view_id, _, seen) in enumerate(started):
        p = x[4 + 6 * v:10 + 6 * v]
        names += [f"{view_id}.{k}" for k in ("rx", "ry", "rz", "tx", "ty", "tz")]
        poses.append((view_id, Pose(p[:3], p[3:])))
        pose_std.append((view_id, std[4 + 6 * v:10 + 6 * v]))
        full = np.full(board.n, np.nan)
        full[seen] = dist_all[problem.view == v]
        residuals.append((view_id, full))
    names += [problem.rig0.camera.intrinsic_names[i] for i in intr_idx]

    n_invalid = int((~visible).sum())
    tol = 1e-9 * (1.0 + np.abs(x[:4]))
    at_bound = np.flatnonzero((x[:4] - lo_m < tol) | (hi_m - x[:4] < tol))
    rms = stats[0]
    if sol.status == 0:
        status, message = "max_nfev", f"least_squares: {sol.message.rstrip('.')}"
    elif not np.isfinite(rms) or n_invalid > 0.5 * visible.size:
        status, message = "diverged", f"{n_invalid} of {visible.size} corners are not visible at the end"
    elif at_bound.size:
        status, message = "at_bound", "ended on the bound of " + ", ".join(names[i] for i in at_bound)
    elif rms > max_rms_px:
        status, message = "diverged", f"RMS reprojection distance {rms:.3g} px > max_rms_px = {max_rms_px:g}"
    elif sol.status < 0:
        status, message = "diverged", f"least_squares: {sol.message.rstrip('.')}"
    else:
        status, message = "converged", f"least_squares: {sol.message.rstrip('.')}"
    notes = [note] if note else []
    if n_invalid:
        notes.append(f"{n_invalid} corners not visible at the optimum (left out of the statistics)")
    if n_dropped:
        notes.append(f"{n_dropped} usable corners left out (not visible at the last start)")
    if common["outliers"]:
        n_out = len(common["outliers"])
        what = "corner rejected as outlier" if n_out == 1 else "corners rejected as outliers"
        notes.append(f"{n_out} {what} (reprojection > {OUTLIER_K * common['sigma']:.3g} px = "
                     f"{OUTLIER_K:.2f} x the robust noise sigma)")
    if skipped:
        notes.append(f"{len(skipped)} of {n_given} views skipped")

    rig = problem.rig_at(x)
    corners = _corner_residuals(rig, board, started, poses, common["outliers"])
    intr_std = np.full(problem.rig0.camera.intrinsics.size, np.nan)
    intr_std[list(intr_idx)] = std[4 + 6 * len(started):]
    return CalibrationResult(
        mirror=None if rig is None else rig.mirror, std=MirrorStd(std[:3].copy(), float(std[3])), poses=poses,
        covariance=cov, correlation_radius_center_distance=corr, residuals_px=residuals, rms_px=rms,
        mean_px=stats[1], max_px=stats[2], min_px=stats[3], n_points=int(visible.sum()), n_views=len(started),
        nfev=counts["nfev"], njev=counts["njev"], cost=cost, time_s=time.perf_counter() - common["t0"],
        status=status, success=status == "converged", message="; ".join([message, *notes]),
        intrinsics=None if rig is None else rig.camera.intrinsics.copy(), intrinsics_std=intr_std,
        refined_intrinsics=tuple(problem.rig0.camera.intrinsic_names[i] for i in intr_idx), names=names, pose_std=pose_std,
        derived=derived, sigma_px=float(np.sqrt(2.0 * cost / (m - n))) if m > n else float("nan"), n_params=n,
        n_invalid=n_invalid, n_dropped=n_dropped, n_residual_calls=counts["calls"], solve_time_s=counts["time"],
        n_stages=counts["stages"],
        skipped=skipped, initial_mirror=common["mirror0"], jacobian=common["jacobian"],
        tr_solver=common["tr_solver"], jac_sparsity=common["jac_sparsity"], rig=rig,
        outliers=common["outliers"], noise_sigma_px=common["sigma"],
        outlier_threshold_px=OUTLIER_K * common["sigma"], board=board,
        camera=problem.rig0.camera if rig is None else rig.camera, corners=corners,
    )


def _corner_residuals(rig, board, started, poses, outliers) -> list:
    """``CalibrationResult.corners``: per view, the corners of the last fit and its
    outliers, detected - re-projected through ``rig`` (None: NaN) and each view's pose."""
    out = []
    for (view_id, px, seen), (_, pose) in zip(started, poses):
        rejected = np.zeros(board.n, dtype=bool)
        rejected[[k for i, k, _ in outliers if i == view_id]] = True
        index = np.flatnonzero(seen | rejected)
        residual = np.full((index.size, 2), np.nan)
        if rig is not None:
            proj = rig.project(pose.transform(board.points[index]))
            ok = np.asarray(proj.status) == sc.Status.VISIBLE
            residual[ok] = px[index][ok] - proj.pixels[ok]
        out.append((view_id, (index, px[index], residual, rejected[index])))
    return out


# ------------------------------------------------------------------------ data sets, I/O


def calibrate_dataset(directory, init_center=None, init_radius=None, seed=0, refine_intrinsics=False, scene=None,
                      **kwargs) -> CalibrationResult:
    """Calibrate a detected set: ``DIR/detections.json`` with ``DIR/truth.json`` (or ``scene``).

    The camera and board come from truth.json, or from the scene file ``scene`` for a
    folder of real images. The start: ``init_center`` (3,) / ``init_radius`` where given;
    otherwise the nominal mirror's centre (radius) perturbed as :func:`perturbed_mirror`
    does with ``seed`` (both draws are made either way, so one flag does not change the
    other's start). Views whose board was not found are skipped with the detector's
    reason. kwargs go to :func:`calibrate`. Unreadable files raise ValueError naming them.
    """
    from spherecat.calib.detect import load_detections
    from spherecat.render.truth import load_truth

    directory = Path(directory)
    if scene is not None:
        from spherecat.scene.scenefile import load_scene

        s = load_scene(scene)
        camera, nominal, board = s.camera, s.mirror, s.board
        camera_source = f"scene file {scene}: camera"
    else:
        truth = load_truth(directory)
        camera, nominal, board = truth.camera, truth.mirror, truth.board
        camera_source = f"ground truth {directory / 'truth.json'}: camera"
    det = load_detections(directory)
    if scene is None:
        _check_known_views(det, truth, directory / "truth.json")
    if (det.board.cols, det.board.rows, det.board.square) != (board.cols, board.rows, board.square):
        raise ValueError(f"{det.path}: board: {det.board.cols}x{det.board.rows} ({det.board.square} mm) does not match "
                         f"the camera's source ({board.cols}x{board.rows}, {board.square} mm)")
    start = perturbed_mirror(nominal, seed)
    center = start.center if init_center is None else np.asarray(init_center, dtype=np.float64)
    radius = start.radius if init_radius is None else float(init_radius)
    try:
        mirror0 = sc.SphericalMirror(center, radius)
    except ValueError as exc:
        raise ValueError(f"init_center, init_radius: {exc}") from None
    skipped = [(v.id, f"board not found: {v.reason}") for v in det.views if not v.found]
    observations = [(v.id, v.corners_px, np.isfinite(v.corners_px).all(axis=-1)) for v in det.views if v.found]
    result = calibrate(sc.Rig(camera, mirror0), board, observations, refine_intrinsics=refine_intrinsics,
                       skipped=skipped, **kwargs)
    result.camera_source = camera_source + (" (refined here: " + ", ".join(result.refined_intrinsics) + ")"
                                            if result.refined_intrinsics else "")
    return result


def _check_known_views(det, truth, truth_path) -> None:
    """ValueError ``detections.json: views[i].id: ... is not a view of truth.json`` for a
    detection of a view that the truth does not have (its pose could not be compared)."""
    known = {v.id for v in truth.views}
    for i, v in enumerate(det.views):
        if v.id not in known:
            raise ValueError(f"{det.path}: views[{i}].id: {v.id!r} is not a view of {truth_path}")


def add_arguments(parser) -> None:
    """Arguments of ``spherecat calibrate``."""
    parser.add_argument("dir", metavar="DIR", help="a detected set: DIR/detections.json and DIR/truth.json")
    parser.add_argument("--init-center", nargs=3, type=float, metavar=("X", "Y", "Z"), default=None,
                        help="initial mirror centre, mm, camera frame (default: the nominal one, perturbed)")
    parser.add_argument("--init-radius", type=float, metavar="R", default=None,
                        help="initial mirror radius, mm (default: the nominal one, perturbed)")
    parser.add_argument("--out", metavar="FILE", default=None, help=f"output file (default: DIR/{CALIB_FILE})")
    parser.add_argument("--seed", type=non_negative_int, default=0,
                        help="seed of the perturbed nominal start, an integer >= 0 (default 0)")
    parser.add_argument("--refine-intrinsics", action="store_true",
                        help="also refine " + ", ".join(DEFAULT_REFINED_INTRINSICS))
    parser.add_argument("--scene", metavar="SCENE", default=None,
                        help="scene file for the camera and board when DIR has no truth.json")


def _checked_output(args) -> Path:
    """``--out`` (default DIR/calib.json), checked before the fit: writable, and none of
    the data set's files (truth.json, detections.json, the scene file, the images and
    every file named like an image: a view's render record ``view_000.json``)."""
    from spherecat.calib.detect import DETECTIONS_FILE, IMAGE_SUFFIXES
    from spherecat.render.truth import TRUTH_FILE

    directory = Path(args.dir)
    suffixes = (*IMAGE_SUFFIXES, ".exr")
    files = list(directory.iterdir()) if directory.is_dir() else []
    stems = {p.stem for p in files if p.suffix.lower() in suffixes}
    rendered = [p for p in files if p.stem in stems]
    return output_file(directory / CALIB_FILE if args.out is None else args.out,
                       inputs=[directory / TRUTH_FILE, directory / DETECTIONS_FILE, args.scene, *rendered])


@command("calibrate")
def run(args) -> int:
    """``spherecat calibrate DIR``: write calib.json; 0 when converged, 1 for a failed fit,
    2 for unusable input or output."""
    out = _checked_output(args)
    result = calibrate_dataset(args.dir, init_center=args.init_center, init_radius=args.init_radius,
                               seed=args.seed, refine_intrinsics=args.refine_intrinsics, scene=args.scene)
    write_calibration(result, out)
    print(f"calibrate: {result.status}: {result.message}")
    if result.mirror is not None:
        c, sc_ = result.mirror.center, result.std.center
        print(f"  centre [{c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}] mm +- [{sc_[0]:.4f}, {sc_[1]:.4f}, {sc_[2]:.4f}]; "
              f"radius {result.mirror.radius:.4f} +- {result.std.radius:.4f} mm; "
              f"corr(r, |c|) {result.correlation_radius_center_distance:.4f}")
        print(f"  {result.n_views} views, {result.n_points} corners: reprojection mean {result.mean_px:.4f} px, "
              f"rms {result.rms_px:.4f}, max {result.max_px:.4f}; {result.nfev} evaluations, {result.time_s:.2f} s")
    for view_id, reason in result.skipped:
        print(f"  skipped {view_id}: {reason}")
    for view_id, k, dist in result.outliers:
        print(f"  outlier {view_id} corner {k}: {dist:.3f} px")
    print(f"  wrote {out}")
    return 0 if result.success else 1
