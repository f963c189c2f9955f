"""A validation run measured against its ground truth, one group of metrics at a time.

Each group is a function returning a small dataclass whose ``metrics()`` is its part of
the flat ``metrics`` table of metrics.json (names and units in docs/validation.md):

- :func:`detection_metrics`: boards found, detected against true corner pixels (px);
- :func:`calibration_metrics`: the recovered mirror against the true one (mm, sigma
  units, the Mahalanobis distance in the fit's covariance) and the fit's own numbers;
- :func:`pose_metrics`: recovered against true board poses (degrees, mm, sigma units);
- :func:`residual_metrics`: detected minus re-projected corners through the projector
  under test (px), and the normality of their x components;
- :func:`intrinsics_metrics`: the camera calibrated from the direct views (the two-step
  chain's first step) against the true camera, in values and in its own std;
- :func:`twostep_metrics`: the mirror calibrated with those intrinsics, as
  :func:`calibration_metrics` measures it, under ``twostep.*``;
- :func:`baseline_metrics`: the central (Mei unified) baseline on the same detections;
  :func:`baseline_without_truth` for data without truth (``spherecat report``).

:func:`compare_with_truth` runs the first four and joins them into a
:class:`TruthComparison` (with one row per view for the report).

Inputs: ``truth`` a :class:`spherecat.render.truth.Truth`; ``detections`` ``{view id:
(corners_px (N, 2) with NaN rows where not found, or None; found; reason)}``; ``calib``
a :class:`spherecat.verify.hooks.CalibrationOutput`; ``projector`` a
:class:`spherecat.verify.hooks.Projector`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import stats

from spherecat.baseline import evaluate as baseline
from spherecat.baseline.fit import calibrate_central
from spherecat.model.poses import rotation_error

NAN = float("nan")


def _mean(a) -> float:
    return float(np.mean(a)) if len(a) else NAN


def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if len(a) else NAN


def _max(a) -> float:
    return float(np.max(a)) if len(a) else NAN


def _std(a) -> float:
    return float(np.std(a, ddof=1)) if len(a) > 1 else NAN


def _concat(parts, width=None) -> np.ndarray:
    if parts:
        return np.concatenate(parts)
    return np.empty(0) if width is None else np.empty((0, width))


# --------------------------------------------------------------------------- detection


@dataclass(frozen=True)
class DetectionMetrics:
    """Boards and corners found. ``corner_err``: (n,) px, detected against true pixels
    of the corners both the truth and the detector have; ``detected``: per truth view
    the (N, 2) detected pixels or None (Fig. 6); ``rows``: per view id its report
    fields (found, reason, n_corners, corner_err_mean_px, corner_err_max_px)."""

    views_total: int
    views_found: int
    corners_expected: int
    corners_unexpected: int
    corner_err: np.ndarray
    detected: list
    rows: dict

    def metrics(self) -> dict:
        e = self.corner_err
        return {
            "detect.views_total": self.views_total, "detect.views_found": self.views_found,
            "detect.views_missing": self.views_total - self.views_found,
            "detect.corners_found": int(len(e)), "detect.corners_expected": self.corners_expected,
            "detect.corners_unexpected": self.corners_unexpected,
            "detect.corner_err.mean_px": _mean(e), "detect.corner_err.rms_px": _rms(e),
            "detect.corner_err.max_px": _max(e),
        }


def detection_metrics(truth, detections: dict) -> DetectionMetrics:
    """Detected corners against ``truth``'s (a view without a record is not found)."""
    errors, detected, rows = [], [], {}
    found_n = expected = unexpected = 0
    for v in truth.views:
        px, found, reason = detections.get(v.id, (None, False, "no detection record"))
        row = rows[v.id] = {"found": bool(found), "reason": reason, "n_corners": 0}
        if not (found and px is not None):
            detected.append(None)
            continue
        px = np.asarray(px, float)
        got = np.all(np.isfinite(px), axis=1)
        e = np.linalg.norm(px[got & v.visible] - v.corners_px[got & v.visible], axis=1)
        found_n += 1
        expected += int(v.visible.sum())
        unexpected += int((got & ~v.visible).sum())
        errors.append(e)
        detected.append(px)
        row.update(n_corners=int(got.sum()), corner_err_mean_px=float(e.mean()) if len(e) else None,
                   corner_err_max_px=float(e.max()) if len(e) else None)
    return DetectionMetrics(len(truth.views), found_n, expected, unexpected, _concat(errors), detected, rows)


# --------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class CalibrationMetrics:
    """The recovered mirror against the true one. ``error``: (cx, cy, cz, r) estimate
    minus truth, mm (None without a mirror); ``mahalanobis``: sqrt(e^T C^-1 e) in the
    fit's (4, 4) covariance; ``summary``: the truth and calibration records of
    metrics.json."""

    calib: object
    error: np.ndarray | None
    mahalanobis: float
    summary: dict

    def metrics(self) -> dict:
        c = self.calib
        out = {"calib.success": int(c.success), "calib.rms_px": c.rms_px, "calib.time_s": c.time_s,
               "calib.nfev": c.nfev, "calib.n_points": c.n_points,
               "calib.correlation_radius_center_distance": c.correlation_radius_center_distance}
        if self.error is None:
            return out | dict.fromkeys(("calib.radius.err_mm", "calib.radius.abs_err_mm", "calib.radius.std_mm",
                                        "calib.radius.err_sigma", "calib.center.err_mm",
                                        "calib.mirror.mahalanobis"), NAN)
        e_c, e_r, s_c, s_r = self.error[:3], float(self.error[3]), c.std_center, c.std_radius
        return out | {
            "calib.radius.err_mm": e_r, "calib.radius.abs_err_mm": abs(e_r),
            "calib.radius.std_mm": s_r, "calib.radius.err_sigma": abs(e_r) / s_r if s_r > 0 else NAN,
            "calib.center.err_mm": float(np.linalg.norm(e_c)),
            "calib.center.err_x_mm": float(e_c[0]), "calib.center.err_y_mm": float(e_c[1]),
            "calib.center.err_z_mm": float(e_c[2]),
            "calib.center.err_sigma_max": float(np.max(np.abs(e_c) / s_c)) if np.all(s_c > 0) else NAN,
            "calib.mirror.mahalanobis": self.mahalanobis,
        }


def calibration_metrics(truth, calib) -> CalibrationMetrics:
    """The calibrated mirror of ``calib`` against ``truth.mirror``."""
    summary = {"truth": {"mirror": {"center": truth.mirror.center.tolist(), "radius": float(truth.mirror.radius)}}}
    record = {}
    error, maha = None, NAN
    if calib.mirror is not None:
        error = np.r_[np.asarray(calib.mirror.center) - truth.mirror.center, calib.mirror.radius - truth.mirror.radius]
        try:
            maha = float(np.sqrt(error @ np.linalg.solve(calib.covariance, error)))
        except np.linalg.LinAlgError:
            maha = NAN
        record = {"mirror": {"center": np.asarray(calib.mirror.center).tolist(), "radius": float(calib.mirror.radius)},
                  "std": {"center": calib.std_center.tolist(), "radius": calib.std_radius}}
    summary["calibration"] = record | {
        "status": calib.status, "success": calib.success, "message": calib.message, "nfev": calib.nfev,
        "n_points": calib.n_points, "n_views": calib.n_views, "time_s": calib.time_s, "sigma_px": calib.sigma_px,
        "correlation_radius_center_distance": calib.correlation_radius_center_distance, "skipped": calib.skipped,
        "outliers": [list(o) for o in getattr(calib.result, "outliers", [])],
        "outlier_threshold_px": getattr(calib.result, "outlier_threshold_px", None),
        "derived": {k: {"value": v, "std": s} for k, (v, s) in getattr(calib.result, "derived", {}).items()},
    }
    return CalibrationMetrics(calib, error, maha, summary)


# --------------------------------------------------------------------------- poses


@dataclass(frozen=True)
class PoseMetrics:
    """Recovered against true board poses, over the views the calibration posed.
    ``rot_err`` (deg), ``trans_err`` (mm), ``trans_sigma`` (largest per-axis |error| /
    std, where the calibration gave a std); ``true_poses``, ``est_poses``: per truth
    view (R, t), None where not posed (Fig. 8); ``rows``: per view id its fields."""

    rot_err: np.ndarray
    trans_err: np.ndarray
    trans_sigma: np.ndarray
    true_poses: list
    est_poses: list
    rows: dict

    def metrics(self) -> dict:
        out = {"pose.views": len(self.rot_err),
               "pose.rot_err.mean_deg": _mean(self.rot_err), "pose.rot_err.max_deg": _max(self.rot_err),
               "pose.trans_err.mean_mm": _mean(self.trans_err), "pose.trans_err.max_mm": _max(self.trans_err)}
        if len(self.trans_sigma):
            out["pose.trans_err.max_sigma"] = _max(self.trans_sigma)
        return out


def pose_metrics(truth, calib) -> PoseMetrics:
    """Each pose of ``calib`` against its truth view's (none without a mirror)."""
    poses = calib.poses if calib.mirror is not None else {}
    rot, trans, sigma, true_poses, est_poses, rows = [], [], [], [], [], {}
    for v in truth.views:
        true_poses.append((v.pose.R, v.tvec))
        pose = poses.get(v.id)
        est_poses.append(None if pose is None else (pose.R, pose.tvec))
        if pose is None:
            continue
        row = rows[v.id] = {"rot_err_deg": float(np.degrees(rotation_error(pose.R, v.pose.R))),
                            "trans_err_mm": float(np.linalg.norm(pose.tvec - v.tvec))}
        rot.append(row["rot_err_deg"])
        trans.append(row["trans_err_mm"])
        std = calib.pose_std.get(v.id)
        if std is not None and np.all(std[3:] > 0):
            row["trans_err_sigma"] = float(np.max(np.abs(pose.tvec - v.tvec) / std[3:]))
            sigma.append(row["trans_err_sigma"])
    return PoseMetrics(np.array(rot), np.array(trans), np.array(sigma), true_poses, est_poses, rows)


# --------------------------------------------------------------------------- residuals


@dataclass(frozen=True)
class ResidualMetrics:
    """Detected minus re-projected corners. ``residuals``: (M, 2) px over the views
    both detected and posed; ``reprojected``: per truth view (N, 2) px or None (Fig.
    6); ``normality``: :func:`normality_test` of the x components; ``rows``: per view
    id its reproj_mean_px."""

    residuals: np.ndarray
    reprojected: list
    normality: dict
    rows: dict

    def metrics(self) -> dict:
        res, dist = self.residuals, np.linalg.norm(self.residuals, axis=1)
        return {
            "calib.reproj.mean_px": _mean(dist), "calib.reproj.rms_px": _rms(dist), "calib.reproj.max_px": _max(dist),
            "calib.reproj.n": int(len(dist)),
            "residuals.x_normality_p": self.normality["p"],
            "residuals.x_mean_px": _mean(res[:, 0]), "residuals.x_std_px": _std(res[:, 0]),
            "residuals.y_mean_px": _mean(res[:, 1]), "residuals.y_std_px": _std(res[:, 1]),
        }


def residual_metrics(truth, detected: list, calib, projector) -> ResidualMetrics:
    """The board corners re-projected by ``projector`` through the calibrated rig (its
    refined intrinsics included, when the calibrator gave a rig) and each view's
    calibrated pose, against ``detected`` (per truth view, as DetectionMetrics has it)."""
    rig = None
    if calib.mirror is not None:
        rig = calib.rig or truth.rig.with_mirror(calib.mirror)
    residuals, reprojected, rows = [], [], {}
    for v, px in zip(truth.views, detected):
        pose = calib.poses.get(v.id) if rig is not None else None
        if pose is None:
            reprojected.append(None)
            continue
        rep, valid = projector(rig, pose.transform(truth.board.points))
        reprojected.append(rep)
        if px is not None:
            r = px[np.all(np.isfinite(px), axis=1) & valid] - rep[np.all(np.isfinite(px), axis=1) & valid]
            residuals.append(r)
            rows[v.id] = {"reproj_mean_px": float(np.linalg.norm(r, axis=1).mean()) if len(r) else None}
    res = _concat(residuals, 2)
    return ResidualMetrics(res, reprojected, normality_test(res[:, 0]), rows)


def normality_test(x) -> dict:
    """Normality of residuals: Shapiro-Wilk for n <= 5000 (its documented range of
    accurate p-values), D'Agostino-Pearson above (scipy.stats); p is NaN for fewer than
    8 values (the D'Agostino test's minimum)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) < 8:
        return {"test": "none (fewer than 8 residuals)", "statistic": NAN, "p": NAN, "n": len(x)}
    name, r = ("Shapiro-Wilk", stats.shapiro(x)) if len(x) <= 5000 else ("D'Agostino-Pearson", stats.normaltest(x))
    return {"test": name, "statistic": float(r.statistic), "p": float(r.pvalue), "n": int(len(x))}


# --------------------------------------------------------------------------- the comparison


@dataclass(frozen=True)
class TruthComparison:
    """The four groups of one run. ``metrics()``: their flat table; ``views``: one row
    per truth view for the report; ``summary``: the truth and calibration records."""

    detection: DetectionMetrics
    calibration: CalibrationMetrics
    poses: PoseMetrics
    residuals: ResidualMetrics
    view_ids: list = field(default_factory=list)

    def metrics(self) -> dict:
        return (self.detection.metrics() | self.residuals.metrics() | self.calibration.metrics()
                | self.poses.metrics())

    @property
    def summary(self) -> dict:
        return self.calibration.summary

    @property
    def views(self) -> list[dict]:
        return [{"id": i, **self.detection.rows[i], **self.residuals.rows.get(i, {}), **self.poses.rows.get(i, {})}
                for i in self.view_ids]


def compare_with_truth(truth, detections: dict, calib, projector) -> TruthComparison:
    """Detections and a calibration against the ground truth (see the module docstring)."""
    detection = detection_metrics(truth, detections)
    return TruthComparison(detection, calibration_metrics(truth, calib), pose_metrics(truth, calib),
                           residual_metrics(truth, detection.detected, calib, projector),
                           [v.id for v in truth.views])


# --------------------------------------------------------------------------- the two-step chain


@dataclass(frozen=True)
class IntrinsicsMetrics:
    """The intrinsics calibrated from the direct views against the true camera.

    ``names``: the estimated intrinsics (an IntrinsicsResult's order); ``value``,
    ``truth``, ``std``: (n,) estimate, true value (0 for a term the true camera lacks) and
    the estimate's std, px for fx..cy, unitless for the distortion terms; ``rms_px``:
    OpenCV's RMS reprojection error; ``n_views``: direct views calibrated."""

    names: tuple
    value: np.ndarray
    truth: np.ndarray
    std: np.ndarray
    rms_px: float
    n_views: int

    def metrics(self) -> dict:
        """``intrinsics.<name>.err`` (estimate - truth) and ``.err_sigma`` (|err| / std)
        for each estimated intrinsic, ``.rel_err`` (|err| / truth) for fx and fy (the
        issue's 0.1 % target), and the fit's ``rms_px`` and ``n_views``."""
        err = self.value - self.truth
        out = {"intrinsics.rms_px": self.rms_px, "intrinsics.n_views": self.n_views}
        for name, e, s, t in zip(self.names, err, self.std, self.truth):
            out[f"intrinsics.{name}.err"] = float(e)
            out[f"intrinsics.{name}.err_sigma"] = abs(float(e)) / s if s > 0 else NAN
            if name in ("fx", "fy"):
                out[f"intrinsics.{name}.rel_err"] = abs(float(e)) / t
        return out

    @property
    def record(self) -> dict:
        """metrics.json's ``intrinsics`` rows: name, value, std, truth per intrinsic."""
        return {"rms_px": self.rms_px, "n_views": self.n_views,
                "rows": [{"name": n, "value": float(v), "std": float(s), "truth": float(t)}
                         for n, v, s, t in zip(self.names, self.value, self.std, self.truth)]}


def intrinsics_metrics(true_camera, result) -> IntrinsicsMetrics:
    """``result`` (a :class:`spherecat.calib.intrinsics.IntrinsicsResult`) against
    ``true_camera`` (a Camera), intrinsic by intrinsic, by name."""
    est = dict(zip(result.camera.intrinsic_names, result.camera.intrinsics))
    true = dict(zip(true_camera.intrinsic_names, true_camera.intrinsics))
    names = tuple(result.names)
    return IntrinsicsMetrics(names, np.array([est[n] for n in names]), np.array([true.get(n, 0.0) for n in names]),
                             np.asarray(result.std, float), float(result.rms_px), len(result.view_rms_px))


#: calibration_metrics' names that twostep_metrics leaves out: wall time (never a gate).
TWOSTEP_SKIP = ("calib.time_s",)


def twostep_metrics(truth, calib, one_step) -> tuple[dict, dict]:
    """The two-step mirror ``calib`` (a CalibrationOutput, fitted with the intrinsics of
    the direct views and their covariance) against ``truth``: (metrics, record).

    metrics: :func:`calibration_metrics`' ``calib.*`` names as ``twostep.*`` (the error
    sigma and Mahalanobis distance are in ``calib``'s covariance, the intrinsics' share
    propagated), and ``twostep.radius.change_mm`` / ``twostep.center.change_mm``: the
    two-step mirror minus ``one_step``'s (the run's calibration with the true
    intrinsics; NaN where either has no mirror). record: its ``calibration`` summary."""
    cm = calibration_metrics(truth, calib)
    out = {"twostep." + k.split(".", 1)[1]: v for k, v in cm.metrics().items() if k not in TWOSTEP_SKIP}
    both = calib.mirror is not None and one_step.mirror is not None
    out["twostep.radius.change_mm"] = float(calib.mirror.radius - one_step.mirror.radius) if both else NAN
    out["twostep.center.change_mm"] = float(np.linalg.norm(np.asarray(calib.mirror.center)
                                                           - np.asarray(one_step.mirror.center))) if both else NAN
    return out, cm.summary["calibration"]


# --------------------------------------------------------------------------- the central baseline


@dataclass(frozen=True)
class BaselineMetrics:
    """The central baseline: ``doc`` its record in metrics.json (a ``message`` alone
    when it did not run); ``comparison`` the baseline's own result, for its figure."""

    doc: dict
    comparison: object | None = None

    def metrics(self) -> dict:
        return baseline.flatten_metrics({k: v for k, v in self.doc.items() if k != "message"})


def baseline_metrics(data_dir: Path, calib) -> BaselineMetrics:
    """The central baseline fitted on ``data_dir``'s detections, beside ``calib``'s
    sphere. A failed sphere calibration or a failed central fit is reported, not raised."""
    if calib.mirror is None:
        return BaselineMetrics({"message": f"not run: the sphere calibration failed ({calib.status})"})
    try:
        comparison = baseline.evaluate(data_dir / "truth.json", data_dir / "detections.json", calib.result)
    except ValueError as exc:
        return BaselineMetrics({"message": f"not run: {exc}"})
    return BaselineMetrics(comparison.metrics, comparison)


def baseline_without_truth(board, observed: dict, calib) -> BaselineMetrics:
    """The central baseline on data without truth: the Mei model fitted on the detected
    corners beside the sphere model's reprojection, by region of the calibrated mirror's
    image; no held-out points (their true pixels need the true poses).

    board: the Board; observed: {view id: (N, 2) detected px, NaN where not found};
    calib: a :class:`spherecat.calib.calibfile.Calibration`. A failed central fit is
    reported, not raised."""
    ids = [i for i in observed if i in calib.poses]
    obs = np.stack([observed[i] for i in ids]) if ids else np.zeros((0, board.n, 2))
    try:
        central = calibrate_central(board, obs, calib.rig.camera.size)
    except ValueError as exc:
        return BaselineMetrics({"message": f"not run: {exc}"})
    keep = np.flatnonzero(central.used)
    if keep.size == 0:
        return BaselineMetrics({"message": f"not run: the central fit kept no view ({central.status})"})
    res_s = np.stack([obs[k] - calib.rig.project(calib.poses[ids[k]].transform(board.points)).pixels for k in keep])
    res_c = central.residuals_px[keep]
    scored = (np.isfinite(res_s).all(axis=-1) & np.isfinite(res_c).all(axis=-1))[..., None]
    radial = baseline.radial_fraction(calib.rig, obs[keep])
    return BaselineMetrics(baseline.metrics_dict(np.where(scored, res_s, np.nan), np.where(scored, res_c, np.nan),
                                                 radial, {}, central, [ids[k] for k in keep], len(ids), 0.0))
