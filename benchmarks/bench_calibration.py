"""The paper's Table 1: mirror calibration with the analytic Jacobian against finite differences.

Usage (from the repository root)::

    .venv/bin/python benchmarks/bench_calibration.py [--scene scenes/paper.toml] [--dir DIR]
        [--sigma 0.05] [--seed 0] [--repeat 3] [--out reports/calibration] [--no-accuracy]

The problem: the scene's boards (15 views of 48 corners on the paper scene: 4 + 6*15 = 94
unknowns, 720 corners) with synthetic detections, the model's FP of the true corners plus
N(0, sigma^2) px noise, or the detections of a rendered set DIR (DIR/detections.json and
DIR/truth.json). The start: the nominal mirror perturbed (+-10 mm per axis, +-1 % radius,
seeded), initial poses by resection, shared by every run. Each method is run ``repeat``
times and its fastest solve is reported (least_squares only; the initial poses are not
timed). The full :func:`spherecat.calib.calibrate.calibrate` call, initial poses included, is
timed the same way against the 2 s target.

Writes OUT/table1.md and OUT/table1.json; unless --no-accuracy, also OUT/accuracy.md and
OUT/accuracy.json: per scene in scenes/, the uncertainty of the mirror that the fit
reports for detection noise of 0.015 px (what the detector measured on a photoreal
render of the paper scene) and 0.05 px.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy
from scipy import stats
from threadpoolctl import threadpool_limits

from spherecat.calib import calibrate as cal
from spherecat.calib.detect import load_detections
from spherecat.io import atomic
from spherecat.render.truth import load_truth
from spherecat.render.synthetic import synthetic_observations
from spherecat.scene.scenefile import load_scene
from spherecat.verify.thresholds import load_thresholds

ROOT = Path(__file__).resolve().parents[1]
#: The targets, from the one table of them (validation/thresholds.toml): the speed-up
#: and time goals of its [targets], the same-optimum limits and the paper scene's
#: accuracy limits of its [limits] and [scenes.paper.limits].
THRESHOLDS = load_thresholds()
SPEEDUP_TARGET = THRESHOLDS.targets["table1.speedup"].min
TIME_TARGET_S = THRESHOLDS.targets["calib.time_s"].max
COST_REL_LIMIT = THRESHOLDS.limits["table1.cost_rel_diff"].max
MIRROR_SIGMA_LIMIT = THRESHOLDS.limits["table1.mirror_diff_sigma"].max
RADIUS_TARGET_MM = THRESHOLDS.for_scene("paper")["calib.radius.abs_err_mm"].max
CENTER_TARGET_MM = THRESHOLDS.for_scene("paper")["calib.center.err_mm"].max
#: Detection noise levels (px per coordinate) for the accuracy table: 0.015 px is what
#: spherecat's detector measured on a photoreal (8-bit CCD) render of the paper scene.
LEVELS_PX = (0.015, 0.05)


#: The runs of :func:`table1`: (label, calibrate keyword arguments).
TABLE1_METHODS = (
    ("analytic", {}),
    ("2-point FD, dense", {"jacobian": "2-point"}),
    ("3-point FD, dense", {"jacobian": "3-point"}),
    ("2-point FD + jac_sparsity", {"jacobian": "2-point", "tr_solver": "lsmr"}),
    ("analytic, lsmr", {"tr_solver": "lsmr"}),
)


def table1(rig0, board, observations, *, methods=TABLE1_METHODS, truth=None, repeat=1, **kwargs) -> list[dict]:
    """The paper's Table 1: the same problem with the analytic and finite-difference Jacobians.

    Every run starts from the same initial poses (resection with ``rig0``, done once,
    not timed) and mirror. ``methods``: [(label, calibrate kwargs)]; the first is the
    reference: ``speedup`` is this row's solve time over the reference's (how many times
    faster the reference is), the ``d_*`` columns are differences from its optimum.
    truth: optional SphericalMirror for error columns. repeat: runs per method, of which
    the fastest is kept (timings on a shared machine only ever err upwards).
    Returns one dict per run (times in s, distances in px, mirror in mm).
    """
    init = cal.initial_poses(rig0, board, observations)
    rows = []
    for label, extra in methods:
        runs = [cal.calibrate(rig0, board, observations, initial=init, **{**kwargs, **extra}) for _ in range(repeat)]
        res = min(runs, key=lambda r: r.solve_time_s)
        row = {
            "method": label, "jacobian": res.jacobian, "tr_solver": res.tr_solver,
            "jac_sparsity": res.jac_sparsity,
            "status": res.status, "solve_time_s": res.solve_time_s, "nfev": res.nfev, "njev": res.njev,
            "n_residual_calls": res.n_residual_calls, "cost": res.cost, "rms_px": res.rms_px, "mean_px": res.mean_px,
            "max_px": res.max_px, "min_px": res.min_px,
            "radius": None if res.mirror is None else res.mirror.radius,
            "center": None if res.mirror is None else res.mirror.center.tolist(),
            "std_radius": res.std.radius,
        }
        if truth is not None and res.mirror is not None:
            row["radius_error"] = res.mirror.radius - truth.radius
            row["center_error"] = (res.mirror.center - truth.center).tolist()
        rows.append(row)
    ref = rows[0]
    for row in rows:
        row["speedup"] = row["solve_time_s"] / ref["solve_time_s"] if ref["solve_time_s"] > 0 else float("nan")
        row["d_cost_rel"] = (row["cost"] - ref["cost"]) / ref["cost"] if ref["cost"] > 0 else float("nan")
        ok = row["radius"] is not None and ref["radius"] is not None
        row["d_radius"] = row["radius"] - ref["radius"] if ok else None
        row["d_center"] = float(np.max(np.abs(np.subtract(row["center"], ref["center"])))) if ok else None
    return rows


def problem_from_args(args):
    """(rig0, board, observations, truth mirror, description)."""
    if args.dir is not None:
        truth = load_truth(args.dir)
        det = load_detections(args.dir)
        obs = [(v.id, v.corners_px, np.isfinite(v.corners_px).all(axis=-1)) for v in det.views if v.found]
        rig0 = truth.rig.with_mirror(cal.perturbed_mirror(truth.mirror, args.seed))
        return rig0, truth.board, obs, truth.mirror, f"detections of {args.dir}"
    scene = load_scene(args.scene)
    obs = synthetic_observations(scene.rig, scene.board, scene.poses, sigma_px=args.sigma, seed=args.seed)
    rig0 = scene.rig.with_mirror(cal.perturbed_mirror(scene.mirror, args.seed))
    return rig0, scene.board, obs, scene.mirror, f"{scene.name} scene, synthetic detections, sigma {args.sigma} px"


def evaluation_times(rig0, board, obs, repeat=20):
    """Seconds for one residual vector and one analytic CSR Jacobian, at the start."""
    init = cal.initial_poses(rig0, board, obs)
    views = [v for v in cal.check_observations(board, obs) if init[v[0]].ok]
    problem = cal.CalibrationProblem(rig0, board, views)
    x = problem.pack(rig0.mirror.params, [init[v[0]].pose for v in views])
    out = {}
    with threadpool_limits(limits=1, user_api="blas"):
        for name, jac in (("residuals_s", False), ("analytic_jacobian_s", True)):
            best = np.inf
            for _ in range(repeat):
                t = time.perf_counter()
                problem.evaluate(x, jacobian=jac)
                best = min(best, time.perf_counter() - t)
            out[name] = best
    out["n_params"] = problem.n_params
    out["n_residuals"] = problem.shape[0]
    return out


def run_table1(rig0, board, obs, truth, repeat):
    best = None
    for _ in range(repeat):
        rows = table1(rig0, board, obs, truth=truth)
        if best is None:
            best = rows
        else:
            for kept, row in zip(best, rows):
                if row["solve_time_s"] < kept["solve_time_s"]:
                    kept.update(row)
    ref = best[0]["solve_time_s"]
    for row in best:
        row["speedup"] = row["solve_time_s"] / ref
    return best


def time_calibrate(rig0, board, obs, repeat):
    times, result = [], None
    for _ in range(repeat):
        result = cal.calibrate(rig0, board, obs)
        times.append(result.time_s)
    return times, result


def fmt(value, spec):
    return "-" if value is None or (isinstance(value, float) and not np.isfinite(value)) else format(value, spec)


def table1_markdown(meta, rows, times, result, evals):
    analytic = rows[0]
    dense = [r for r in rows if r["jacobian"] != "analytic" and not r["jac_sparsity"]]
    speedups = [r["speedup"] for r in dense]
    same = all(abs(r["d_cost_rel"]) <= COST_REL_LIMIT and abs(r["d_radius"]) <= MIRROR_SIGMA_LIMIT * analytic["std_radius"]
               for r in dense)
    lines = [
        "# Table 1: analytic against finite-difference Jacobian",
        "",
        f"Problem: {meta['problem']}; {meta['n_views']} views, {meta['n_points']} corners, "
        f"{meta['n_params']} unknowns. Start: nominal mirror perturbed with seed {meta['seed']}. "
        f"least_squares(method='trf'), bounds on the mirror, x_scale='jac', ftol = xtol = gtol = 1e-10. "
        f"Times: the fastest of {meta['repeat']} runs, solve only (initial poses shared, not timed), "
        f"single-threaded BLAS. Machine: {meta['machine']}; load average at the start {meta['load']}.",
        "",
        "| method | tr_solver | status | solve time (s) | x analytic | nfev | njev | residual evals | "
        "final cost (px^2) | mean (px) | max (px) | min (px) | radius (mm) | d radius vs analytic (mm) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['tr_solver']} | {r['status']} | {r['solve_time_s']:.3f} | {r['speedup']:.1f} | "
            f"{r['nfev']} | {r['njev']} | {r['n_residual_calls']} | {r['cost']:.9g} | {r['mean_px']:.4f} | "
            f"{r['max_px']:.4f} | {r['min_px']:.5f} | {fmt(r['radius'], '.6f')} | {fmt(r['d_radius'], '+.2e')} |"
        )
    fd_per_jac = evals["n_params"] * evals["residuals_s"]
    lines += [
        "",
        f"One residual vector: {evals['residuals_s'] * 1e3:.2f} ms; one analytic CSR Jacobian "
        f"({evals['n_residuals']} x {evals['n_params']}, residuals included): "
        f"{evals['analytic_jacobian_s'] * 1e3:.2f} ms; a dense 2-point FD Jacobian needs {evals['n_params']} "
        f"residual vectors, about {fd_per_jac * 1e3:.0f} ms "
        f"({fd_per_jac / evals['analytic_jacobian_s']:.0f}x the analytic one). The trust-region step "
        "(an SVD of the dense Jacobian per iteration) is shared by both and bounds the overall speed-up.",
        "",
        "## Targets",
        "",
        f"- analytic >= {SPEEDUP_TARGET:.0f}x faster than dense finite differences: "
        + ", ".join(f"{r['method']} {r['speedup']:.1f}x" for r in dense)
        + (" -> **met**" if min(speedups) >= SPEEDUP_TARGET else " -> **not met**"),
        f"- the same optimum (cost within {COST_REL_LIMIT:g} relative, radius within {MIRROR_SIGMA_LIMIT:g} sigma): "
        + ("**met**" if same else "**not met**"),
        f"- the full calibration (initial poses + fit) in <= {TIME_TARGET_S:.0f} s: fastest {min(times):.3f} s, "
        f"median {np.median(times):.3f} s of {len(times)} -> " + ("**met**" if min(times) <= TIME_TARGET_S
                                                                   else "**not met**"),
        "",
        f"Calibration: {result.status}; radius {result.mirror.radius:.4f} +- {result.std.radius:.4f} mm, "
        f"centre {np.array2string(result.mirror.center, precision=4)} +- "
        f"{np.array2string(result.std.center, precision=4)} mm, corr(r, |c|) = "
        f"{result.correlation_radius_center_distance:.5f}; reprojection mean {result.mean_px:.4f} px, "
        f"max {result.max_px:.4f} px; {result.n_stages} fit(s), {result.nfev} evaluations.",
    ]
    if meta.get("truth"):
        t = meta["truth"]
        err_r = result.mirror.radius - t["radius"]
        err_c = result.mirror.center - np.asarray(t["center"])
        lines.append(f"Error against the truth: radius {err_r:+.4f} mm ({err_r / result.std.radius:+.2f} sigma), "
                     f"centre {np.array2string(err_c, precision=4)} mm.")
    lines += ["", "The lsmr rows: trf's lsmr subproblem solver stalls in this problem's near-degenerate "
              "scale valley and stops early, away from the optimum; see spherecat/calib/calibrate.py."]
    return "\n".join(lines) + "\n"


def accuracy(seed):
    """Per scene: the reported mirror std at the noise levels LEVELS_PX (the covariance
    scales with sigma), from one fit to synthetic detections with 0.1 px noise."""
    rows = []
    for path in sorted((ROOT / "scenes").glob("*.toml")):
        scene = load_scene(path)
        sigma = 0.1
        obs = synthetic_observations(scene.rig, scene.board, scene.poses, sigma_px=sigma, seed=seed)
        res = cal.calibrate(scene.rig.with_mirror(cal.perturbed_mirror(scene.mirror, seed)), scene.board, obs)
        row = {"scene": scene.name, "n_views": res.n_views, "n_points": res.n_points, "status": res.status,
               "sigma_px": res.sigma_px, "corr_radius_center_distance": res.correlation_radius_center_distance,
               "time_s": res.time_s}
        for level in LEVELS_PX:
            k = level / res.sigma_px
            row[f"std_at_{level}px"] = {
                "center": (res.std.center * k).tolist(), "radius": res.std.radius * k,
                "center_distance": res.derived["center_distance"][1] * k,
                "vertex_distance": res.derived["vertex_distance"][1] * k,
                "angular_radius_deg": np.degrees(res.derived["angular_radius"][1] * k),
            }
        rows.append(row)
    return rows


def accuracy_markdown(rows):
    lines = [
        "# How well the mirror is determined",
        "",
        "Reported standard deviations (sigma^2 (J^T J)^-1 at the optimum) of a calibration on synthetic "
        "detections of each scene's boards, scaled to a per-coordinate detection noise of 0.015 px (what "
        "spherecat's detector measured on a photoreal 8-bit render of the paper scene) and 0.05 px. The "
        "covariance is validated against Monte Carlo errors in tests/test_calibrate.py.",
        "",
        "| scene | views | corners | corr(r, abs(c)) | noise (px) | std cx, cy, cz (mm) | std r (mm) | "
        "std abs(c) (mm) | std abs(c) - r (mm) | std asin(r/abs(c)) (deg) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for level in LEVELS_PX:
            s = r[f"std_at_{level}px"]
            lines.append(
                f"| {r['scene']} | {r['n_views']} | {r['n_points']} | {r['corr_radius_center_distance']:.5f} | "
                f"{level} | {', '.join(f'{v:.4f}' for v in s['center'])} | {s['radius']:.4f} | "
                f"{s['center_distance']:.4f} | {s['vertex_distance']:.4f} | {s['angular_radius_deg']:.2e} |"
            )
    lines += [
        "",
        "The radius and the centre's distance move together (corr close to 1): a bigger mirror farther away, "
        "with every board slid along its rays, images almost the same, and only the boards' known size "
        "breaks the tie. Their ratio, the mirror's angular size asin(r/|c|), is far better determined than "
        "either; the vertex distance |c| - r is not.",
    ]
    paper = next((r for r in rows if r["scene"] == "paper"), None)
    if paper is not None:
        s = paper[f"std_at_{LEVELS_PX[0]}px"]
        z_r, z_c = RADIUS_TARGET_MM / s["radius"], CENTER_TARGET_MM / s["center"][2]
        lines += ["", f"The issue's targets for the paper scene (radius within {RADIUS_TARGET_MM} mm, centre within "
                  f"{CENTER_TARGET_MM} mm of the truth) sit at {z_r:.2f} and {z_c:.2f} standard deviations "
                  f"(radius, depth of the centre) for {LEVELS_PX[0]} px detections: with unbiased, independent "
                  f"detection errors a fit meets the tighter of the two about "
                  f"{100 * (2 * stats.norm.cdf(min(z_r, z_c)) - 1):.0f} % of the time. A detection bias shared by "
                  "the corners is not averaged away and moves the mirror along the degenerate direction."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default=str(ROOT / "scenes" / "paper.toml"))
    parser.add_argument("--dir", default=None, help="a detected set (detections.json + truth.json) instead")
    parser.add_argument("--sigma", type=float, default=0.05, help="synthetic detection noise, px per coordinate")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--out", default=str(ROOT / "reports" / "calibration"))
    parser.add_argument("--no-accuracy", action="store_true")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    load = os.getloadavg()
    rig0, board, obs, truth, what = problem_from_args(args)
    evals = evaluation_times(rig0, board, obs)
    times, result = time_calibrate(rig0, board, obs, args.repeat)
    rows = run_table1(rig0, board, obs, truth, args.repeat)
    meta = {
        "problem": what, "seed": args.seed, "repeat": args.repeat, "n_views": result.n_views,
        "n_points": result.n_points, "n_params": result.n_params,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
                   f"numpy {np.__version__}, scipy {scipy.__version__}",
        "load": " ".join(f"{v:.2f}" for v in load),
        "truth": {"center": truth.center.tolist(), "radius": truth.radius},
    }
    doc = {"meta": meta, "rows": rows, "evaluation": evals, "calibrate_times_s": times,
           "calibration": cal.calibration_dict(result)}
    atomic.write_json(out / "table1.json", doc)
    text = table1_markdown(meta, rows, times, result, evals)
    atomic.write_bytes(out / "table1.md", text.encode("utf-8"))
    print(text)
    if not args.no_accuracy:
        acc = accuracy(args.seed)
        atomic.write_json(out / "accuracy.json", {"rows": acc})
        text = accuracy_markdown(acc)
        atomic.write_bytes(out / "accuracy.md", text.encode("utf-8"))
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
