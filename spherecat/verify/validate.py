"""``spherecat validate``: run the whole chain on a scene, compare with the ground truth,
write a report, and exit non-zero when a metric is outside its threshold.

The chain (``validate_scene``):

1. model checks (:mod:`spherecat.verify.modelcheck`, on the projector under test): the
   full-grid BP -> FP round trip, FP against the independent brute force on a sample,
   hidden and inside-the-mirror points that must come out invalid, and the Jacobians
   against finite differences;
2. render (finished views in ``OUT/renders`` are reused), detect, calibrate;
3. comparison with ``truth.json``: mirror radius and centre error (mm and sigma units),
   per-view pose error (rotation in degrees, translation in mm), detected-vs-true corner
   error, reprojection residuals and their normality;
4. Table 1 (analytic vs finite-difference Jacobian), the FP/BP throughput (Fig. 4) and,
   when :mod:`spherecat.baseline` is present, the central (Mei unified) baseline;
5. the report (``report.md``, ``report.html``, ``metrics.json``, ``figures/``), the
   threshold checks of ``validation/thresholds.toml`` and, with ``--baseline``, the
   regression comparison.

Every metric is a number in the flat table ``metrics`` of ``metrics.json``, named by a
dotted path (``calib.radius.abs_err_mm``); thresholds and regression tolerances refer to
those names. Units: mm, px, degrees, seconds, as the names say.

This module is the chain, suite runs (:func:`run_suite`) and the command line; the
thresholds live in :mod:`spherecat.verify.thresholds`, the suite files in :mod:`spherecat.verify.suite`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from spherecat.verify import modelcheck
from spherecat.verify.suite import Options, Suite, load_suite
from spherecat.verify.thresholds import check_limits, checks_table, format_value, load_thresholds, merge_limits, read_toml

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_SCENE = REPO_ROOT / "scenes" / "paper.toml"
#: The committed projection benchmark (benchmarks/bench_projection.py), read for Fig. 4.
BENCHMARK_FILE = REPO_ROOT / "reports" / "benchmark" / "projection.json"
SCHEMA = "spherecat.verify.validate/1"


# --------------------------------------------------------------------------- model checks


def model_checks(rig, projector, options: Options, seed: int = 0) -> dict:
    """Step 1: the checks of :mod:`spherecat.verify.modelcheck` on the forward projection
    ``projector`` (a hooks.Projector) on ``rig``, sized by ``options``.

    Returns ``{"round_trip": .., "visibility": .., "reference": .., "jacobian": ..}``
    (dicts of plain numbers, the ``model.<group>.<name>`` metrics); "jacobian" only for
    the default projector, whose derivatives the calibration uses.
    """
    out = {
        "round_trip": modelcheck.round_trip(rig, options.round_trip_distance, project=projector),
        "visibility": modelcheck.visibility_check(rig, options.visibility_sample, seed, project=projector),
        "reference": modelcheck.reference_check(rig, options.reference_sample, seed, project=projector),
    }
    if projector.name == "default":
        out["jacobian"] = modelcheck.jacobian_check(rig, options.jacobian_sample, seed)
    return out


# --------------------------------------------------------------------------- comparison with the truth


@dataclass
class Comparison:
    """The run measured against its ground truth.

    metrics: flat {name: number}; views: one row per view for the report; detected,
    reprojected: per view (N, 2) px arrays (None where missing), for Fig. 6;
    residuals: (M, 2) detected - re-projected px, for Fig. 7; true_poses, est_poses:
    per view (R, t) or None, for Fig. 8; summary: the calibration and truth values
    that metrics.json records beside the metrics.
    """

    metrics: dict
    views: list
    detected: list
    reprojected: list
    residuals: np.ndarray
    true_poses: list
    est_poses: list
    normality: dict
    summary: dict


def compare(truth, detections: dict, calib, projector) -> Comparison:
    """Compare detections and a calibration with the ground truth.

    truth: :class:`spherecat.render.truth.Truth`; detections: {view id: (corners_px (N, 2) with
    NaN rows where not found, found, reason)}; calib: a CalibrationResult (see
    :mod:`spherecat.verify.hooks` for the fields used); projector: a hooks.Projector, used to
    re-project the board corners with the calibrated mirror and poses.
    """
    from scipy.spatial.transform import Rotation

    nan = float("nan")
    board_points = truth.board.points
    metrics: dict[str, float] = {}
    rows, det_list, rep_list, res_all, true_poses, est_poses = [], [], [], [], [], []
    est_by_id = dict(calib.poses) if calib.mirror is not None else {}
    std_by_id = {i: np.asarray(s, float) for i, s in getattr(calib, "pose_std", [])}
    est_rig = None
    if calib.mirror is not None:  # the calibrated rig, refined intrinsics included when there are any
        est_rig = getattr(calib, "rig", None) or truth.rig.with_mirror(calib.mirror)
    corner_err, found_n, expected_n, unexpected_n = [], 0, 0, 0
    rot_err, trans_err, trans_sigma = [], [], []
    truth_fp_err, truth_fp_disagree = [], 0
    for v in truth.views:
        px, found, reason = detections.get(v.id, (None, False, "no detection record"))
        row = {"id": v.id, "found": bool(found), "reason": reason, "n_corners": 0}
        true_poses.append((v.pose.R, v.tvec))
        tp, tvalid = projector(truth.rig, v.corners_cam)
        both = tvalid & v.visible
        truth_fp_err.append(np.linalg.norm(tp[both] - v.corners_px[both], axis=1))
        truth_fp_disagree += int(((tvalid & _in_image(truth.camera, tp)) != v.visible).sum())
        if found and px is not None:
            px = np.asarray(px, float)
            got = np.all(np.isfinite(px), axis=1)
            row["n_corners"] = int(got.sum())
            found_n += 1
            expected_n += int(v.visible.sum())
            e = np.linalg.norm(px[got & v.visible] - v.corners_px[got & v.visible], axis=1)
            corner_err.append(e)
            unexpected_n += int((got & ~v.visible).sum())
            row["corner_err_mean_px"] = float(e.mean()) if len(e) else None
            row["corner_err_max_px"] = float(e.max()) if len(e) else None
            det_list.append(px)
        else:
            det_list.append(None)
        pose = est_by_id.get(v.id)
        if pose is not None and est_rig is not None:
            rep, rvalid = projector(est_rig, pose.transform(board_points))
            rep_list.append(rep)
            est_poses.append((pose.R, pose.tvec))
            if det_list[-1] is not None:
                use = np.all(np.isfinite(det_list[-1]), axis=1) & rvalid
                r = det_list[-1][use] - rep[use]
                res_all.append(r)
                row["reproj_mean_px"] = float(np.linalg.norm(r, axis=1).mean()) if len(r) else None
            rot = Rotation.from_matrix(pose.R @ v.pose.R.T).magnitude()
            row["rot_err_deg"] = float(np.degrees(rot))
            row["trans_err_mm"] = float(np.linalg.norm(pose.tvec - v.tvec))
            rot_err.append(row["rot_err_deg"])
            trans_err.append(row["trans_err_mm"])
            std = std_by_id.get(v.id)
            if std is not None and np.all(std[3:] > 0):
                row["trans_err_sigma"] = float(np.max(np.abs(pose.tvec - v.tvec) / std[3:]))
                trans_sigma.append(row["trans_err_sigma"])
        else:
            rep_list.append(None)
            est_poses.append(None)
        rows.append(row)

    tf = np.concatenate(truth_fp_err) if truth_fp_err else np.empty(0)
    metrics["model.truth_fp.max_px"] = _max(tf)
    metrics["model.truth_fp.disagree"] = truth_fp_disagree
    ce = np.concatenate(corner_err) if corner_err else np.empty(0)
    metrics.update({
        "detect.views_total": len(truth.views), "detect.views_found": found_n,
        "detect.views_missing": len(truth.views) - found_n,
        "detect.corners_found": int(len(ce)), "detect.corners_expected": expected_n,
        "detect.corners_unexpected": unexpected_n,
        "detect.corner_err.mean_px": _mean(ce), "detect.corner_err.rms_px": _rms(ce),
        "detect.corner_err.max_px": _max(ce),
    })
    res = np.concatenate(res_all) if res_all else np.empty((0, 2))
    dist = np.linalg.norm(res, axis=1)
    corr = float(getattr(calib, "correlation_radius_center_distance", nan))
    metrics.update({
        "calib.success": int(bool(calib.success)),
        "calib.reproj.mean_px": _mean(dist), "calib.reproj.rms_px": _rms(dist), "calib.reproj.max_px": _max(dist),
        "calib.reproj.n": int(len(dist)),
        "calib.rms_px": float(calib.rms_px), "calib.time_s": float(calib.time_s), "calib.nfev": int(calib.nfev),
        "calib.n_points": int(calib.n_points), "calib.correlation_radius_center_distance": corr,
    })
    summary = {"truth": {"mirror": {"center": truth.mirror.center.tolist(), "radius": float(truth.mirror.radius)}}}
    if calib.mirror is not None:
        e_c = np.asarray(calib.mirror.center) - truth.mirror.center
        e_r = float(calib.mirror.radius - truth.mirror.radius)
        s_c = np.asarray(calib.std.center, float)
        s_r = float(calib.std.radius)
        e = np.r_[e_c, e_r]
        try:
            maha = float(np.sqrt(e @ np.linalg.solve(np.asarray(calib.covariance)[:4, :4], e)))
        except (np.linalg.LinAlgError, IndexError, ValueError):
            maha = nan
        metrics.update({
            "calib.radius.err_mm": e_r, "calib.radius.abs_err_mm": abs(e_r),
            "calib.radius.std_mm": s_r, "calib.radius.err_sigma": abs(e_r) / s_r if s_r > 0 else nan,
            "calib.center.err_mm": float(np.linalg.norm(e_c)),
            "calib.center.err_x_mm": float(e_c[0]), "calib.center.err_y_mm": float(e_c[1]),
            "calib.center.err_z_mm": float(e_c[2]),
            "calib.center.err_sigma_max": float(np.max(np.abs(e_c) / s_c)) if np.all(s_c > 0) else nan,
            "calib.mirror.mahalanobis": maha,
        })
        summary["calibration"] = {
            "mirror": {"center": np.asarray(calib.mirror.center).tolist(), "radius": float(calib.mirror.radius)},
            "std": {"center": s_c.tolist(), "radius": s_r},
        }
    else:
        for k in ("calib.radius.err_mm", "calib.radius.abs_err_mm", "calib.radius.std_mm", "calib.radius.err_sigma",
                  "calib.center.err_mm", "calib.mirror.mahalanobis"):
            metrics[k] = nan
        summary["calibration"] = {}
    summary["calibration"].update({
        "status": calib.status, "success": bool(calib.success), "message": calib.message,
        "nfev": int(calib.nfev), "n_points": int(calib.n_points),
        "n_views": int(getattr(calib, "n_views", len(est_by_id))),
        "time_s": float(calib.time_s), "sigma_px": float(getattr(calib, "sigma_px", nan)),
        "correlation_radius_center_distance": corr,
        "skipped": [list(s) for s in getattr(calib, "skipped", [])],
    })
    metrics.update({
        "pose.views": len(rot_err),
        "pose.rot_err.mean_deg": _mean(np.array(rot_err)), "pose.rot_err.max_deg": _max(np.array(rot_err)),
        "pose.trans_err.mean_mm": _mean(np.array(trans_err)), "pose.trans_err.max_mm": _max(np.array(trans_err)),
    })
    if trans_sigma:
        metrics["pose.trans_err.max_sigma"] = _max(np.array(trans_sigma))
    normality = normality_test(res[:, 0])
    metrics.update({
        "residuals.x_normality_p": normality["p"],
        "residuals.x_mean_px": _mean(res[:, 0]), "residuals.x_std_px": _std(res[:, 0]),
        "residuals.y_mean_px": _mean(res[:, 1]), "residuals.y_std_px": _std(res[:, 1]),
    })
    return Comparison(metrics, rows, det_list, rep_list, res, true_poses, est_poses, normality, summary)


def normality_test(x) -> dict:
    """Normality of residuals: Shapiro-Wilk for n <= 5000, D'Agostino-Pearson above
    (scipy.stats); p is NaN for fewer than 8 values."""
    from scipy import stats

    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) < 8:
        return {"test": "none (fewer than 8 residuals)", "statistic": float("nan"), "p": float("nan"), "n": len(x)}
    if len(x) <= 5000:
        r = stats.shapiro(x)
        name = "Shapiro-Wilk"
    else:
        r = stats.normaltest(x)
        name = "D'Agostino-Pearson"
    return {"test": name, "statistic": float(r.statistic), "p": float(r.pvalue), "n": int(len(x))}


def _in_image(camera, px):
    px = np.asarray(px, float)
    w, h = camera.size
    with np.errstate(invalid="ignore"):
        return (px[:, 0] >= -0.5) & (px[:, 0] <= w - 0.5) & (px[:, 1] >= -0.5) & (px[:, 1] <= h - 0.5)


def _mean(a) -> float:
    return float(np.mean(a)) if len(a) else float("nan")


def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a)))) if len(a) else float("nan")


def _max(a) -> float:
    return float(np.max(a)) if len(a) else float("nan")


def _std(a) -> float:
    return float(np.std(a, ddof=1)) if len(a) > 1 else float("nan")


# --------------------------------------------------------------------------- the chain


@dataclass
class RunResult:
    """One validated scene: its folder, the metrics.json document, the threshold checks
    and (with a baseline) the regression comparison."""

    name: str
    out_dir: Path
    doc: dict
    checks: list
    regression: list | None
    passed: bool


class Steps:
    """Step lines with wall times on stderr: ``[2/9] render ... 41.3 s``."""

    def __init__(self, total: int, quiet: bool = False, prefix: str = ""):
        self.total, self.quiet, self.prefix = total, quiet, prefix
        self.index, self.times = 0, {}

    def run(self, key: str, label: str, fn, *args, **kwargs):
        self.index += 1
        if not self.quiet:
            print(f"{self.prefix}[{self.index}/{self.total}] {label} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        result = fn(*args, **kwargs)
        self.times[key] = time.perf_counter() - t0
        if not self.quiet:
            print(f"{self.prefix}[{self.index}/{self.total}] {label}: {self.times[key]:.1f} s", file=sys.stderr,
                  flush=True)
        return result


def run_chain(scene, data_dir: Path, calibrator, steps: Steps, progress: bool = True):
    """Render (resuming), detect and calibrate ``scene`` into ``data_dir``.

    Returns (truth, {view id: (corners_px (N, 2) NaN where rejected, or None when the
    board was not found; found; reason)}, calibration, render summary). Used by
    ``validate`` and by each sweep job.
    """
    from spherecat.calib.detect import detect_dataset
    from spherecat.render.render import render_scene
    from spherecat.render.truth import load_truth

    rendered = steps.run("render", f"render {len(scene.poses)} views", render_scene, scene, data_dir,
                         progress=progress)
    found = steps.run("detect", "detect corners", detect_dataset, data_dir, progress=progress)
    detections = {v.id: (v.corners_px if v.found else None, v.found, v.reason) for v in found.views}
    calib = steps.run("calibrate", f"calibrate ({calibrator.name})", calibrator, data_dir, seed=scene.seed)
    render = {"variant": rendered.variant, "views_reused": sum(v.resumed for v in rendered.views),
              "views_rendered": sum(not v.resumed for v in rendered.views),
              "view_time_s": sum(v.time_s for v in rendered.views)}
    return load_truth(data_dir), detections, calib, render


def throughput(rig, max_n: int, repeats: int = 3) -> dict:
    """A short FP/BP throughput measurement (Fig. 4): best of ``repeats`` wall times per
    call for n = 10, 100, ... up to ``max_n`` points, on visible points of ``rig``."""
    rng = np.random.default_rng(0)
    w, h = rig.camera.size
    ns = [int(n) for n in np.logspace(1, math.log10(max_n), int(round(math.log10(max_n))))]
    pool = rig.backproject(rng.uniform([-0.5, -0.5], [w - 0.5, h - 0.5], (2 * max_n, 2)))
    ok = np.flatnonzero(pool.valid)
    pix = rng.uniform([-0.5, -0.5], [w - 0.5, h - 0.5], (max_n, 2))
    pts = pool.origin[ok] + 400.0 * pool.direction[ok]
    pts = np.resize(pts, (max_n, 3))
    series = {"FP (rig.project)": [], "BP (rig.backproject)": []}
    for n in ns:
        for label, fn, arg in (("FP (rig.project)", rig.project, pts[:n]),
                               ("BP (rig.backproject)", rig.backproject, pix[:n])):
            best = math.inf
            for _ in range(repeats):
                t0 = time.perf_counter()
                fn(arg)
                best = min(best, time.perf_counter() - t0)
            series[label].append(best)
    return {"n": ns, "series": series, "source": f"measured in this run (best of {repeats})"}


def read_benchmark(path: Path) -> dict:
    """Fig. 4's series from benchmarks/bench_projection.py's JSON (rows of n and seconds
    per call: fp_s, bp_s and, for small n, the per-point loops fp_loop_s, bp_loop_s)."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    rows = data["rows"]
    series = {"FP (rig.project)": "fp_s", "BP (rig.backproject)": "bp_s",
              "FP, per-point loop": "fp_loop_s", "BP, per-point loop": "bp_loop_s"}
    nan = float("nan")
    machine = data.get("machine", {})
    return {"n": [r["n"] for r in rows],
            "series": {label: [nan if r.get(key) is None else r[key] for r in rows] for label, key in series.items()
                       if any(r.get(key) is not None for r in rows)},
            "source": f"{display_path(path)} (benchmarks/bench_projection.py; {machine.get('cpus', '?')} CPUs, "
                      f"load {machine.get('loadavg_1min', float('nan')):.1f})"}


def validate_scene(scene_path, out_dir, *, overrides=None, limits=None, tolerances=None, options=None,
                   projector=None, calibrator=None, baseline=None, suite=None, rerender=False,
                   progress=True, prefix="") -> RunResult:
    """Run the whole validation chain on one scene file and write its report.

    scene_path: a scene TOML; out_dir: the run's folder (renders go to out_dir/renders,
    reused when they match the scene); overrides: dotted scene fields; limits:
    {metric: Limit} (default: thresholds.toml for this scene's name); tolerances: the
    regression tolerances (default: thresholds.toml's); options: :class:`Options`;
    projector, calibrator: hook names or hooks objects (see :mod:`spherecat.verify.hooks`);
    baseline: a stored metrics.json (or its folder) to compare with. Raises ValueError
    (SceneError included) for bad input, before anything runs.
    """
    import shutil

    from spherecat.verify import hooks
    from spherecat.report import report
    from spherecat.io.atomic import write_json
    from spherecat.calib.calibrate import CalibrationResult, write_calibration
    from spherecat.baseline.evaluate import flatten_metrics
    from spherecat.verify.regression import compare as regress
    from spherecat.verify.regression import load_baseline
    from spherecat.scene.scenefile import load_scene

    options = options or Options()
    projector = projector if isinstance(projector, hooks.Projector) else hooks.projector(projector)
    calibrator = calibrator if isinstance(calibrator, hooks.Calibrator) else hooks.calibrator(calibrator)
    scene = load_scene(scene_path, overrides=overrides)
    if limits is None or tolerances is None:
        th = load_thresholds()
        limits = th.for_scene(scene.name) if limits is None else limits
        tolerances = th.tolerances if tolerances is None else tolerances
    baseline_metrics = load_baseline(baseline) if baseline is not None else None
    out_dir = Path(out_dir)
    data_dir = out_dir / "renders"
    if rerender and data_dir.exists():
        shutil.rmtree(data_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    t_start = time.perf_counter()
    n_steps = 6 + options.table1 + options.central + (options.benchmark != "none")
    steps = Steps(n_steps, quiet=not progress, prefix=prefix)
    mc = steps.run("model_checks", f"model checks ({projector.name})", model_checks, scene.rig, projector, options,
                   scene.seed)
    truth, detections, calib, render = run_chain(scene, data_dir, calibrator, steps, progress)
    cmp = steps.run("compare", "compare with the truth", compare, truth, detections, calib, projector)
    if isinstance(calib, CalibrationResult):
        write_calibration(calib, out_dir / "calib.json")
    else:  # a calibrator hook's own result type: what the comparison used
        write_json(out_dir / "calib.json", {**cmp.summary["calibration"], "views": [
            {"id": i, "rvec": p.rvec, "tvec": p.tvec} for i, p in calib.poses]})
    metrics = {f"model.{group}.{k}": v for group, d in mc.items() for k, v in d.items()}
    metrics.update(cmp.metrics)
    doc = {
        "schema": SCHEMA,
        "scene": {"name": scene.name, "file": display_path(scene_path), "seed": scene.seed,
                  "overrides": dict(overrides or {}),
                  "views": len(scene.poses), "spp": scene.render.spp, "sensor": scene.sensor.model},
        "suite": suite, "projector": projector.name, "calibrator": calibrator.name, "started": started,
        "host": _host(), "timings_s": {}, "render": render, "metrics": metrics, **cmp.summary,
        "views": cmp.views, "model_checks": mc,
        "residuals": {"normality": cmp.normality, **{k.split(".", 1)[1]: v for k, v in cmp.metrics.items()
                                                     if k.startswith("residuals.") and "normality" not in k}},
    }
    figs = {}
    if options.table1:
        doc["table1"] = steps.run("table1", "Table 1: analytic vs finite-difference Jacobian", _table1, scene, truth,
                                  detections)
        metrics.update(_table1_metrics(doc["table1"]))
    if options.central:
        central_doc, central_fig = steps.run("central", "central baseline (Mei unified model)", _central,
                                             data_dir, calib)
        doc["central"] = central_doc
        if central_fig is not None:
            figs["central"] = central_fig
        metrics.update(flatten_metrics({k: v for k, v in central_doc.items() if k != "message"}))
    if options.benchmark != "none":
        if options.benchmark == "auto" and BENCHMARK_FILE.is_file():
            doc["benchmark"] = steps.run("benchmark", "FP/BP throughput", read_benchmark, BENCHMARK_FILE)
        else:
            doc["benchmark"] = steps.run("benchmark", "FP/BP throughput", throughput, scene.rig,
                                         options.benchmark_max_n)

    figs.update(steps.run("figures", "figures", _figures, scene, truth, data_dir, cmp, doc))
    checks = check_limits(metrics, limits)
    doc["checks"] = [{"metric": c.metric, "value": c.value, "limit": c.limit.describe(), "status": c.status}
                     for c in checks]
    rows = None
    if baseline_metrics is not None:
        rows = regress(metrics, baseline_metrics, tolerances)
        doc["regression"] = {"baseline": display_path(baseline), "rows": [
            {"metric": r.metric, "baseline": r.baseline, "value": r.value, "change": r.change,
             "allowed": r.allowed, "status": r.status} for r in rows]}
    doc["passed"] = not any(c.failed for c in checks) and not any(r.failed for r in rows or [])
    doc["timings_s"] = {**steps.times, "total": time.perf_counter() - t_start}
    report.write(out_dir, report.validation_report(doc, figs), doc)
    return RunResult(scene.name, out_dir, doc, checks, rows, doc["passed"])


def display_path(path) -> str:
    """``path`` relative to the spherecat checkout when it lies inside it (so that
    committed reports do not carry this machine's folders), else absolute."""
    path = Path(path).resolve()
    try:
        return str(path.relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def _host() -> dict:
    import importlib.metadata
    import os
    import platform

    versions = {}
    for dist in ("spherecat", "numpy", "scipy", "mitsuba", "opencv-contrib-python-headless", "matplotlib"):
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            versions[dist] = None
    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "versions": versions}


def _observations(truth, detections) -> list:
    out = []
    for v in truth.views:
        px, found, _ = detections.get(v.id, (None, False, None))
        if found and px is not None:
            out.append((v.id, px, np.all(np.isfinite(px), axis=1)))
    return out


#: Table 1's runs, by label of spherecat.calib.calibrate.TABLE1_METHODS: the analytic sparse
#: Jacobian, and the paper's comparison, finite differences without it.
TABLE1_RUNS = ("analytic", "2-point FD, dense")


def _table1(scene, truth, detections) -> list[dict]:
    """The paper's Table 1 on this run's detections: the same calibration with the
    analytic sparse Jacobian and with finite differences, from the same seeded start;
    each timed three times, the fastest kept."""
    from spherecat.calib.calibrate import TABLE1_METHODS, perturbed_mirror, table1

    rig0 = truth.rig.with_mirror(perturbed_mirror(truth.mirror, scene.seed))
    methods = [m for m in TABLE1_METHODS if m[0] in TABLE1_RUNS]
    return table1(rig0, truth.board, _observations(truth, detections), methods=methods, truth=truth.mirror,
                  repeat=3)


def _table1_metrics(rows: list[dict]) -> dict:
    """table1.speedup (solve time without the Jacobian / with it) and
    table1.cost_rel_diff (relative difference of the final costs), from the dense
    finite-difference row."""
    fd = [r for r in rows if r.get("method") == "2-point FD, dense"]
    if not fd:
        return {}
    return {"table1.speedup": fd[0]["speedup"], "table1.cost_rel_diff": abs(fd[0]["d_cost_rel"])}


def _central(data_dir: Path, calib):
    """The central baseline on this run's detections: (its metrics dict, its figure or
    None). A failed sphere calibration or a failed central fit is reported, not raised."""
    from spherecat.baseline import evaluate as baseline
    from spherecat.report import figures
    from spherecat.report.report import Figure

    if calib.mirror is None:
        return {"message": f"not run: the sphere calibration failed ({calib.status})"}, None
    try:
        comparison = baseline.evaluate(data_dir / "truth.json", data_dir / "detections.json", calib)
    except ValueError as exc:
        return {"message": f"not run: {exc}"}, None
    fig = Figure("central", "Residuals across the image: sphere model and central model",
                 "Drawn by `spherecat.report.figures.central_baseline`: each detected corner at its pixel, coloured by its "
                 "reprojection distance, and the held-out points by their prediction error, one colour scale per row "
                 "for both models; dotted: the centre/rim boundary, dashed: the mirror's outline.",
                 figures.central_baseline(comparison))
    return comparison.metrics, fig


def _figures(scene, truth, data_dir: Path, cmp: Comparison, doc: dict) -> dict:
    import cv2

    from spherecat.report import figures
    from spherecat.report.report import Figure

    images = [cv2.imread(str(data_dir / v.image), cv2.IMREAD_UNCHANGED) for v in truth.views]
    out = {
        "views": Figure(
            "views", "Figure 6: detected and re-projected corners",
            "Each view cropped to its board: detected corners (yellow circles) and the corners re-projected "
            f"with the calibrated mirror and pose through the `{doc['projector']}` projector (red crosses).",
            figures.views(images, cmp.detected, cmp.reprojected, [v.id for v in truth.views])),
        "residuals": Figure(
            "residuals", "Figure 7: reprojection residuals",
            f"Detected minus re-projected corner, px, over {len(cmp.residuals)} corners; right: the x errors with "
            f"a normal fit and the {cmp.normality['test']} test.",
            figures.residuals(cmp.residuals, cmp.normality)),
    }
    cal = doc.get("calibration", {})
    center = cal.get("mirror", {}).get("center", truth.mirror.center)
    radius = cal.get("mirror", {}).get("radius", truth.mirror.radius)
    out["rig"] = Figure(
        "rig", "Figure 8: camera, mirror and board poses",
        "The camera at the origin with its image frustum, the recovered mirror, the true boards (green) and "
        "the recovered ones (red, dashed); camera frame, mm.",
        figures.rig(center, radius, truth.board.points, cmp.true_poses, cmp.est_poses,
                    image_size=truth.camera.size, K=truth.camera.K))
    if doc.get("benchmark"):
        out["throughput"] = Figure(
            "throughput", "Figure 4: forward and backward projection throughput",
            "Points per second against the number of points per call: one vectorised call for n points and, "
            f"where measured, a per-point Python loop. Source: {doc['benchmark']['source']}.",
            figures.throughput(doc["benchmark"]))
    return out


# --------------------------------------------------------------------------- suites and the command line


def run_suite(suite: Suite, out_dir, *, projector=None, calibrator=None, baseline=None, rerender=False,
              progress=True) -> list[RunResult]:
    """Run every scene of a suite into ``out_dir/<run name>/`` and write
    ``out_dir/suite.md`` and ``suite.json``. ``baseline``: a folder holding an earlier
    run of the same suite (``<run name>/metrics.json`` each)."""
    from spherecat.io.atomic import write_bytes, write_json

    out_dir = Path(out_dir)
    base = Path(baseline) if baseline is not None else None
    if base is not None and not base.is_dir():
        raise ValueError(f"--baseline {base}: for a suite, give the folder of an earlier run of it")
    results = []
    for k, run in enumerate(suite.runs):
        limits = merge_limits(suite.thresholds.limits, suite.thresholds.scenes.get(_scene_name(run.scene), {}),
                              run.limits)
        if progress:
            print(f"== suite {suite.name}: run {k + 1}/{len(suite.runs)}: {run.name} ({run.scene})", file=sys.stderr)
        result = validate_scene(
            run.scene, out_dir / run.name, overrides=run.overrides, limits=limits,
            tolerances=suite.thresholds.tolerances, options=suite.options, projector=projector,
            calibrator=calibrator, baseline=None if base is None else base / run.name / "metrics.json",
            suite=suite.name, rerender=rerender, progress=progress, prefix=f"{run.name} ")
        results.append(replace(result, name=run.name))
    rows = [{"run": r.name, "passed": r.passed, "failed": [c.metric for c in r.checks if c.failed]
             + [x.metric for x in r.regression or [] if x.failed], "time_s": r.doc["timings_s"]["total"],
             "report": str(Path(run.name) / "report.html")} for r, run in zip(results, suite.runs)]
    write_json(out_dir / "suite.json", {"suite": suite.name, "file": display_path(suite.path),
                                        "passed": all(r.passed for r in results), "runs": rows})
    lines = [f"# spherecat suite {suite.name}: {'PASS' if all(r.passed for r in results) else 'FAIL'}", "",
             suite.description, "", "| run | result | failed metrics | time (s) | report |", "|---|---|---|---:|---|"]
    lines += [f"| {r['run']} | {'pass' if r['passed'] else 'FAIL'} | {', '.join(r['failed']) or '-'} "
              f"| {r['time_s']:.1f} | [{r['report']}]({r['report']}) |" for r in rows]
    write_bytes(out_dir / "suite.md", ("\n".join(lines) + "\n").encode("utf-8"))
    return results


def _scene_name(path: Path) -> str:
    try:
        return str(read_toml(path, "scene").get("name", path.stem))
    except ValueError:
        return path.stem


def default_scene() -> Path:
    """``scenes/paper.toml`` of the spherecat checkout (works from any folder when
    spherecat is installed editable); ValueError when it is not there."""
    if not DEFAULT_SCENE.is_file():
        raise ValueError(f"no SCENE given and the default scene {DEFAULT_SCENE} does not exist (spherecat is "
                         "not installed from a checkout?): pass a scene file, e.g. spherecat validate my_scene.toml")
    return DEFAULT_SCENE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``spherecat validate``."""
    parser.add_argument("scene", nargs="?", metavar="SCENE",
                        help="scene file (TOML); default: scenes/paper.toml of the spherecat checkout")
    parser.add_argument("--suite", metavar="NAME", help="run a suite instead: quick, paper, stress "
                        "(validation/NAME.toml) or a suite file")
    parser.add_argument("--out", metavar="DIR", help="output folder (default: out/<scene name>, or out/suite-<name> "
                        "for a suite, under the current folder); renders go to DIR/renders and are reused")
    parser.add_argument("--baseline", metavar="PATH", help="compare with a stored run: its metrics.json or folder "
                        "(for a suite: the folder of an earlier run of the suite)")
    parser.add_argument("--thresholds", metavar="FILE", help="thresholds file (default: validation/thresholds.toml)")
    parser.add_argument("--projector", metavar="HOOK", help="forward projection to check: an entry point of "
                        "spherecat.projectors, module:function or file.py:function (default: spherecat's own)")
    parser.add_argument("--calibrator", metavar="HOOK", help="calibration function: an entry point of "
                        "spherecat.calibrators, module:function or file.py:function (default: spherecat's own)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a scene field, e.g. --set render.spp=64 (repeatable; not with --suite)")
    parser.add_argument("--rerender", action="store_true", help="delete DIR/renders first instead of reusing it")
    parser.add_argument("--quiet", action="store_true", help="no progress display")


def run(args: argparse.Namespace) -> int:
    """``spherecat validate``: 0 when every check passes, 1 when any fails (a table of
    the failures on stderr), 2 for bad input."""
    from spherecat.verify.regression import table as regression_table
    from spherecat.scene.scenefile import parse_override

    try:
        if args.suite and (args.scene or args.overrides):
            raise ValueError("--suite: give either a suite or a SCENE (with --set), not both")
        if args.suite:
            suite = load_suite(args.suite)
            if args.thresholds:
                suite = replace(suite, thresholds=load_thresholds(args.thresholds))
            out = Path(args.out or Path("out") / f"suite-{suite.name}")
            results = run_suite(suite, out, projector=args.projector, calibrator=args.calibrator,
                                baseline=args.baseline, rerender=args.rerender, progress=not args.quiet)
        else:
            scene = Path(args.scene) if args.scene else default_scene()
            overrides = dict(parse_override(o) for o in args.overrides)
            th = load_thresholds(args.thresholds)
            name = _scene_name(scene)
            out = Path(args.out or Path("out") / name)
            results = [validate_scene(scene, out, overrides=overrides, limits=th.for_scene(name),
                                      tolerances=th.tolerances, projector=args.projector,
                                      calibrator=args.calibrator, baseline=args.baseline, rerender=args.rerender,
                                      progress=not args.quiet)]
    except ValueError as exc:
        print(f"spherecat validate: {exc}", file=sys.stderr)
        return 2
    for r in results:
        m = r.doc["metrics"]
        print(f"{r.name}: {'PASS' if r.passed else 'FAIL'}  radius err {format_value(m.get('calib.radius.err_mm'))} mm, "
              f"centre err {format_value(m.get('calib.center.err_mm'))} mm, reprojection mean "
              f"{format_value(m.get('calib.reproj.mean_px'))} px, {r.doc['timings_s']['total']:.0f} s "
              f"-> {r.out_dir / 'report.html'}")
        if any(c.failed for c in r.checks):
            print(f"\n{r.name}: metrics outside their thresholds:\n{checks_table(r.checks, only_failed=True)}\n",
                  file=sys.stderr)
        if r.regression and any(x.failed for x in r.regression):
            print(f"\n{r.name}: metrics worse than the baseline allows:\n"
                  f"{regression_table(r.regression, only_failed=True)}\n", file=sys.stderr)
    return 0 if all(r.passed for r in results) else 1
