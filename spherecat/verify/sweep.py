"""``spherecat sweep``: the chain (render, detect, calibrate, compare) over parameter values.

A sweep varies dotted scene fields over lists of values, from the command line::

    spherecat sweep scenes/paper.toml --set camera.sensor.read_noise=0,6,12,24 --set render.spp=16,64

or from a sweep file holding a ``[sweep]`` table (paths relative to the file)::

    [sweep]
    scene = "../scenes/paper.toml"
    mode = "grid"                         # "grid": every combination; "each": one at a time
    [sweep.parameters]
    "camera.sensor.read_noise" = [0.0, 6.0, 12.0, 24.0]   # sensor noise (electrons)
    "render.spp" = [16, 64, 256]                          # samples per pixel
    "views.count" = [5, 10, 15]                           # number of views
    "mirror.center" = [[-1.9, -8.6, 284.3], [20.0, -8.6, 284.3]]   # mirror offset (mm)
    "views.distance" = [[150.0, 250.0], [300.0, 450.0]]   # board distance range (mm)

``sensor.X`` is short for ``camera.sensor.X``. On the command line each ``--set``
value list is TOML array items: ``--set mirror.center=[0,0,300],[20,0,300]``.

Every job runs as one task on a Dask ``distributed`` cluster: a ``LocalCluster`` (2
worker processes, 1 thread each) by default, or the scheduler at ``--scheduler ADDRESS``
(the workers then need spherecat installed, the scene file and output folder on a
shared file system, and one thread each, ``dask worker --nthreads 1``: two Mitsuba scene
loads in one process race on Mitsuba's global file resolver, see
``spherecat.render.render``'s mirror integrator). Results land in one folder::

    OUT/jobs/<job id>/renders/   the job's rendered set (resumed like any render)
    OUT/jobs/<job id>/result.json   {"id", "params", "metrics", "timings_s", "render"}, written
                                  atomically when the job finishes
    OUT/sweep.md, sweep.html, sweep.json, figures/sweep_<parameter>.png

An interrupted sweep resumes: jobs whose result.json exists are skipped. A job that
raises is tried again, up to ``MAX_TRIES`` tries in all, each retry announced on
stderr with the error: a worker can fail for reasons that a rerun does not repeat (a
worker process that died: dask's ``KilledWorker``; a race inside a library). A
``ValueError`` is bad input and is not retried. A job that still fails is reported
with its last error (and every earlier one) and retried by the next run; the others
carry on. A job that needed retries records their errors in its result.json
(``"retried"``), so a transient failure is never silent. The retries are resubmitted
here rather than with dask's own ``retries=``, which keeps no record of the errors.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import sys
import time
import tomllib
from pathlib import Path

from spherecat.cli import command
from spherecat.io.outputs import output_dir
from spherecat.verify.thresholds import read_toml

#: Error metrics tabulated and plotted against each swept parameter.
ERRORS = ("calib.radius.abs_err_mm", "calib.radius.err_sigma", "calib.center.err_mm", "calib.reproj.mean_px",
          "detect.corner_err.mean_px", "pose.rot_err.max_deg")
ALIASES = {"sensor.": "camera.sensor."}
#: Tries of one job before it counts as failed (the first and two retries).
MAX_TRIES = 3


def canonical(field: str) -> str:
    """The dotted scene field a sweep parameter names (``sensor.x`` -> ``camera.sensor.x``)."""
    for short, full in ALIASES.items():
        if field.startswith(short):
            return full + field[len(short):]
    return field


def parse_set(text: str) -> tuple[str, list]:
    """``"render.spp=16,64,256"`` -> ``("render.spp", [16, 64, 256])``; the values are
    TOML array items. Raises ValueError naming the option."""
    key, sep, values = text.partition("=")
    if not sep or not key.strip() or not values.strip():
        raise ValueError(f"--set {text!r}: expected FIELD=V1,V2,..., e.g. render.spp=16,64")
    try:
        parsed = tomllib.loads(f"v = [{values}]")["v"]
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"--set {text!r}: the values are not a valid TOML list ({exc})") from None
    return canonical(key.strip()), parsed


def jobs(parameters: dict[str, list], mode: str = "grid") -> list[dict]:
    """The parameter sets of a sweep: every combination ("grid") or each parameter
    varied alone with the others at the scene's values ("each")."""
    if not parameters:
        raise ValueError("sweep: no parameters to vary (use --set FIELD=V1,V2 or a [sweep.parameters] table)")
    for name, values in parameters.items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"sweep: parameter {name!r}: needs a non-empty list of values")
    if mode == "grid":
        names = list(parameters)
        return [dict(zip(names, combo)) for combo in itertools.product(*parameters.values())]
    if mode == "each":
        return [{name: v} for name, values in parameters.items() for v in values]
    raise ValueError(f"sweep: mode must be 'grid' or 'each', got {mode!r}")


def job_id(params: dict) -> str:
    """A stable folder name for a parameter set: readable prefix + content hash."""
    text = json.dumps(params, sort_keys=True)
    slug = "_".join(f"{k.rsplit('.', 1)[-1]}-{_short(v)}" for k, v in params.items())
    slug = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in slug)[:60]
    return f"{slug}_{hashlib.sha1(text.encode()).hexdigest()[:8]}"


def run_job(scene_path: str, params: dict, job_dir: str, calibrator: str | None = None) -> dict:
    """One sweep job (runs on a Dask worker): the scene with ``params`` applied, rendered
    (resuming) into ``job_dir/renders``, detected, calibrated and compared with the
    truth. Returns {"params", "metrics", "timings_s", "render"}; the caller writes
    result.json."""
    from spherecat.verify import hooks
    from spherecat.scene.scenefile import load_scene
    from spherecat.verify.metrics import compare_with_truth
    from spherecat.verify.validate import Steps, run_chain

    scene = load_scene(scene_path, overrides=params)
    steps = Steps(3, quiet=True)
    truth, detections, calib, render = run_chain(scene, Path(job_dir) / "renders", hooks.calibrator(calibrator),
                                                 steps, progress=False)
    t0 = time.perf_counter()
    metrics = compare_with_truth(truth, detections, calib, hooks.projector()).metrics()
    steps.times["compare"] = time.perf_counter() - t0
    return {"params": params, "metrics": metrics, "timings_s": steps.times, "render": render}


def load_sweep_file(path: Path) -> tuple[Path, dict, str]:
    """(scene path, parameters, mode) from a file with a ``[sweep]`` table."""
    data = read_toml(path, "sweep")
    table = data.get("sweep")
    if not isinstance(table, dict):
        raise ValueError(f"{path}: no [sweep] table (a scene file needs --set FIELD=V1,V2 instead)")
    unknown = set(table) - {"scene", "mode", "parameters"}
    if unknown:
        raise ValueError(f"{path}: sweep: unknown keys {sorted(unknown)} (expected scene, mode, parameters)")
    if "scene" not in table:
        raise ValueError(f"{path}: sweep.scene: missing (the scene file, relative to this file)")
    scene = (path.parent / table["scene"]).resolve()
    params = table.get("parameters", {})
    if not isinstance(params, dict):
        raise ValueError(f"{path}: sweep.parameters: must be a table of field = [values]")
    return scene, {canonical(k): v for k, v in params.items()}, table.get("mode", "grid")


def sweep(scene_path, parameters: dict, out_dir, *, mode="grid", scheduler=None, workers=2, calibrator=None,
          progress=True) -> list[dict]:
    """Run a sweep (see the module docstring) and write its table and plots.

    Returns the results of every job (finished earlier or now), in job order; a job
    that failed has "error" instead of "metrics". Raises ValueError for bad input,
    which is checked (every parameter set builds a valid scene) before any job runs.
    """
    from spherecat.io.atomic import write_json
    from spherecat.scene.scenefile import load_scene

    scene_path = Path(scene_path).resolve()
    out_dir = Path(out_dir)
    todo = jobs(parameters, mode)
    for params in todo:
        load_scene(scene_path, overrides=params)
    (out_dir / "jobs").mkdir(parents=True, exist_ok=True)
    results, pending = {}, []
    for params in todo:
        jid = job_id(params)
        done = out_dir / "jobs" / jid / "result.json"
        if done.is_file():
            results[jid] = json.loads(done.read_text())
        else:
            pending.append((jid, params))
    if progress:
        print(f"sweep: {len(todo)} jobs, {len(todo) - len(pending)} already done, {len(pending)} to run",
              file=sys.stderr)
    if pending:
        for jid, outcome in _run_on_dask(scene_path, pending, out_dir, scheduler, workers, calibrator, progress):
            results[jid] = outcome
            if "error" not in outcome:
                write_json(out_dir / "jobs" / jid / "result.json", outcome)
            else:
                print(f"sweep: job {jid} failed after {outcome['tries']} tries: {outcome['error']}", file=sys.stderr)
    ordered = [results[job_id(p)] for p in todo]
    _write_summary(out_dir, scene_path, parameters, mode, ordered)
    return ordered


def _run_on_dask(scene_path, pending, out_dir, scheduler, workers, calibrator, progress, job=run_job):
    """Run ``job`` (``run_job``'s signature) for each (job id, params) in ``pending`` on
    the scheduler at ``scheduler`` or on a LocalCluster of ``workers`` processes; yields
    (job id, outcome) as jobs finish (see :func:`_gather`)."""
    from dask.distributed import Client, LocalCluster
    from tqdm import tqdm

    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    bar = tqdm(total=len(pending), desc="sweep", unit="job", disable=not progress, file=sys.stderr)
    try:
        for jid, outcome in _gather(client, job, (str(scene_path), str(out_dir), calibrator), pending, progress):
            bar.update(1)
            yield jid, outcome
    finally:
        bar.close()
        client.close()
        if cluster is not None:
            cluster.close()


def _gather(client, job, args, pending, progress):
    """Submit every pending job, retry the failed ones (module doc) and yield (job id,
    outcome) as they finish: the job's result with "id" (and "retried", the errors of
    the tries that failed), or {"id", "params", "error", "tries", "errors"}."""
    from dask.distributed import as_completed

    scene_path, out_dir, calibrator = args
    errors = {jid: [] for jid, _ in pending}

    def submit(jid, params):
        return client.submit(job, scene_path, params, str(Path(out_dir) / "jobs" / jid), calibrator,
                             key=f"spherecat-sweep-{jid}-try{len(errors[jid]) + 1}", pure=False)

    futures = {submit(jid, params): (jid, params) for jid, params in pending}
    queue = as_completed(list(futures))
    for fut in queue:
        jid, params = futures.pop(fut)
        try:
            outcome = dict(fut.result(), id=jid)
        except Exception as exc:  # a failed job is retried or reported; the sweep goes on
            errors[jid].append(f"{type(exc).__name__}: {exc}")
            if len(errors[jid]) < MAX_TRIES and not isinstance(exc, ValueError):
                if progress:
                    print(f"sweep: job {jid} failed (try {len(errors[jid])} of {MAX_TRIES}), retrying: "
                          f"{errors[jid][-1]}", file=sys.stderr)
                retry = submit(jid, params)
                futures[retry] = (jid, params)
                queue.add(retry)
                continue
            outcome = {"id": jid, "params": params, "error": errors[jid][-1], "tries": len(errors[jid]),
                       "errors": errors[jid]}
        else:
            if errors[jid]:
                outcome["retried"] = errors[jid]
        yield jid, outcome


def _write_summary(out_dir: Path, scene_path: Path, parameters: dict, mode: str, results: list[dict]) -> None:
    from spherecat.report import figures
    from spherecat.report.report import Figure, Report, write
    from spherecat.verify.validate import display_path

    rep = Report(f"spherecat sweep: {scene_path.name}")
    ok = [r for r in results if "metrics" in r]
    rep.paragraph(f"Scene `{display_path(scene_path)}`, mode `{mode}`: {len(results)} jobs, {len(ok)} finished"
                  + (f", {len(results) - len(ok)} failed." if len(ok) < len(results) else "."))
    names = list(parameters)
    header = ["job"] + names + list(ERRORS) + ["views found (or error)"]
    rows = []
    for r in results:
        m = r.get("metrics", {})
        found = f"{_int(m.get('detect.views_found'))}/{_int(m.get('detect.views_total'))}" if m else r.get("error")
        rows.append([r["id"]] + [_short(r["params"].get(n)) for n in names] + [m.get(e) for e in ERRORS] + [found])
    rep.heading("Results")
    rep.table(header, rows, align="l" * (1 + len(names)) + "r" * len(ERRORS) + "l")
    rep.heading("Recovered-parameter error against each parameter")
    for name in names:
        if len({json.dumps(r["params"].get(name)) for r in ok}) < 2:
            continue  # a parameter held at one value has nothing to plot
        plot_rows = [{"params": {name: _plot_value(r["params"].get(name))}, "metrics": r["metrics"]} for r in ok]
        rep.figure(Figure(f"sweep_{name.replace('.', '_')}", f"Errors against {name}",
                          f"Each error metric of every finished job against {name} (dots); the line joins the medians.",
                          figures.sweep(plot_rows, name, list(ERRORS))))
    doc = {"scene": display_path(scene_path), "mode": mode, "parameters": parameters, "jobs": results}
    current = {f"{fig.name}.png" for fig in rep.figures()}
    for old in (out_dir / "figures").glob("sweep_*.png"):
        if old.name not in current:  # from an earlier sweep in this folder over other parameters
            old.unlink()
    write(out_dir, rep, doc, stem="sweep", json_name="sweep.json")


def _plot_value(v):
    return v if isinstance(v, (int, float)) and not isinstance(v, bool) else _short(v)


def _short(v) -> str:
    if isinstance(v, list):
        return "[" + ",".join(_short(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _int(v) -> str:
    return "-" if not isinstance(v, (int, float)) or not math.isfinite(v) else str(int(v))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``spherecat sweep``."""
    parser.add_argument("file", metavar="SCENE", help="a scene file (with --set), or a file with a [sweep] table")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="FIELD=V1,V2,...",
                        help="a scene field and its values, e.g. --set render.spp=16,64,256 (repeatable)")
    parser.add_argument("--mode", choices=("grid", "each"), default=None,
                        help="grid: every combination (default); each: one parameter at a time")
    parser.add_argument("--out", metavar="DIR", help="results folder (default: out/sweep-<scene stem>); resumed")
    parser.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address (default: a LocalCluster)")
    parser.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default 2)")
    parser.add_argument("--calibrator", metavar="HOOK", help="calibration hook (see spherecat validate --calibrator)")
    parser.add_argument("--quiet", action="store_true", help="no progress display")


@command("sweep")
def run(args: argparse.Namespace) -> int:
    """``spherecat sweep``: 0 when every job finished, 1 when some failed, 2 for bad input
    or an unwritable ``--out``."""
    path = Path(args.file)
    data = read_toml(path, "sweep")
    if "sweep" in data:
        scene, parameters, mode = load_sweep_file(path)
    else:
        scene, parameters, mode = path, {}, "grid"
    for text in args.sets:
        key, values = parse_set(text)
        parameters[key] = values
    mode = args.mode or mode
    if args.workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {args.workers}")
    out = output_dir(Path("out") / f"sweep-{path.stem}" if args.out is None else args.out,
                     files=("sweep.md", "sweep.html", "sweep.json"), dirs=("jobs", "figures"), inputs=[path, scene])
    results = sweep(scene, parameters, out, mode=mode, scheduler=args.scheduler, workers=args.workers,
                    calibrator=args.calibrator, progress=not args.quiet)
    failed = [r for r in results if "error" in r]
    print(f"sweep: {len(results) - len(failed)} of {len(results)} jobs finished -> {out / 'sweep.html'}")
    return 1 if failed else 0
