"""FP and BP throughput of spherecat's Rig: vectorised against a per-point loop.

The analogue of Figure 4 of Barone et al. (2018): time to project n points (FP) and
back-project n pixels (BP) on the paper's rig (1280 x 960, f = 3440.86 px, mirror
c = (-1.9, -8.6, 284.3) mm, r = 50 mm), for n = 1 ... 1e6, in one process. FP points
are seen in the image (400 mm along reflected rays of random pixels); BP pixels are
random over the whole image (about 83 % hit the mirror).

Each time is the best of several runs (at least ``repeats``, and at least
``min_time`` s in total). Both wall-clock and CPU time (``time.process_time``) are
recorded: on a machine shared with other jobs the CPU time is the cost of the code
itself, while the wall time also counts the other jobs; on an idle machine they
agree. The median wall time and the load average are recorded too.

Usage::

    .venv/bin/python benchmarks/bench_projection.py            # full: n up to 1e6, loop to 1e4
    .venv/bin/python benchmarks/bench_projection.py --quick    # a few seconds

Writes ``projection.md`` (table), ``projection.json`` (numbers) and ``projection.png``
(plot) into ``--out`` (default ``reports/benchmark``). Other code can call
:func:`measure` and :func:`write_report` directly.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import spherecat as sc

PAPER_F = 16.0 / 4.65e-3
FULL_SIZES = tuple(int(v) for v in np.unique(np.round(np.logspace(0, 6, 13))))
FULL_LOOP_SIZES = (1, 3, 10, 32, 100, 316, 1000, 3162, 10000)
QUICK_SIZES = (1, 100, 10_000, 1_000_000)
QUICK_LOOP_SIZES = (1, 100)
TARGETS = {"fp_points_per_s": 1.5e6, "bp_points_per_s": 5.0e6, "scaling_max": 120.0}


def paper_rig(dist=None) -> sc.Rig:
    cam = sc.Camera([[PAPER_F, 0.0, 639.5], [0.0, PAPER_F, 479.5], [0.0, 0.0, 1.0]], dist,
                    (1280, 960))
    return sc.Rig(cam, sc.SphericalMirror((-1.9, -8.6, 284.3), 50.0))


def _inputs(rig: sc.Rig, n: int, seed: int):
    """n random pixels over the image and n points seen in it."""
    rng = np.random.default_rng(seed)
    w, h = rig.camera.size
    pixels = rng.uniform((-0.5, -0.5), (w - 0.5, h - 0.5), size=(n, 2))
    pts = np.empty((0, 3))
    while len(pts) < n:
        rays = rig.backproject(rng.uniform((-0.5, -0.5), (w - 0.5, h - 0.5),
                                           size=(max(2 * n, 16), 2)))
        pts = np.concatenate([pts, (rays.origin + 400.0 * rays.direction)[rays.valid]])
    return pixels, pts[:n]


def _best(fn, repeats: int, min_time: float, batch_time: float = 0.02):
    """Best wall time, median wall time and best CPU time of one fn() call.

    Calls are timed in batches of at least ``batch_time`` seconds, so that small and
    large n average over the same stretches of time, and the batches repeat at
    least ``repeats`` times and for at least ``min_time`` seconds. On a machine
    shared with other jobs the CPU time (``time.process_time``) is the cost of the
    code itself, the wall time also counts the other jobs; on an idle machine the
    two agree."""
    t0 = time.perf_counter()
    fn()
    inner = max(1, int(np.ceil(batch_time / max(time.perf_counter() - t0, 1e-9))))
    wall, cpu = [], []
    start = time.perf_counter()
    while len(wall) < repeats or time.perf_counter() - start < min_time:
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(inner):
            fn()
        wall.append((time.perf_counter() - t0) / inner)
        cpu.append((time.process_time() - c0) / inner)
    return min(wall), float(np.median(wall)), min(cpu)


def measure(sizes=FULL_SIZES, loop_sizes=FULL_LOOP_SIZES, repeats: int = 5,
            min_time: float = 0.2, rig: sc.Rig | None = None, seed: int = 0) -> dict:
    """Time vectorised FP/BP for each n in ``sizes`` and per-point loops for
    ``loop_sizes``. Returns a JSON-ready dict: per-n rows with wall times (best,
    median) and CPU times in s; throughputs (points/s) and the 1e6/1e4 time ratios
    from CPU times (``*_cpu``) and from wall times (``*_wall``); ``meets_targets``
    (CPU basis) and ``meets_targets_wall``."""
    rig = paper_rig() if rig is None else rig
    load = os.getloadavg()[0]
    big_pix, big_pts = _inputs(rig, max(sizes), seed)
    rows = []
    for n in sizes:
        pix, pts = big_pix[:n], big_pts[:n]
        row = {"n": int(n)}
        for name, fn in (("fp", lambda: rig.project(pts)), ("bp", lambda: rig.backproject(pix))):
            row[f"{name}_s"], row[f"{name}_median_s"], row[f"{name}_cpu_s"] = \
                _best(fn, repeats, min_time)
        if n in loop_sizes:
            row["fp_loop_s"] = _best(lambda: [rig.project(x) for x in pts], 1, 0.0)[0]
            row["bp_loop_s"] = _best(lambda: [rig.backproject(u) for u in pix], 1, 0.0)[0]
        rows.append(row)
    by_n = {row["n"]: row for row in rows}
    top = max(sizes)
    out = {
        "rig": repr(rig),
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "loadavg_1min": load},
        "rows": rows,
        "at_n": top,
        "targets": TARGETS,
    }
    for basis, key in (("cpu", "_cpu_s"), ("wall", "_s")):
        for name in ("fp", "bp"):
            out[f"{name}_points_per_s_{basis}"] = top / by_n[top][name + key]
            if 10_000 in by_n and 1_000_000 in by_n:
                out[f"{name}_scaling_1e6_over_1e4_{basis}"] = \
                    by_n[1_000_000][name + key] / by_n[10_000][name + key]
        out["meets_targets" + ("" if basis == "cpu" else "_wall")] = bool(
            out[f"fp_points_per_s_{basis}"] >= TARGETS["fp_points_per_s"]
            and out[f"bp_points_per_s_{basis}"] >= TARGETS["bp_points_per_s"]
            and out.get(f"fp_scaling_1e6_over_1e4_{basis}", np.inf) <= TARGETS["scaling_max"]
            and out.get(f"bp_scaling_1e6_over_1e4_{basis}", np.inf) <= TARGETS["scaling_max"])
    loops = [row for row in rows if "fp_loop_s" in row]
    if loops:
        last = loops[-1]
        out["fp_loop_points_per_s"] = last["n"] / last["fp_loop_s"]
        out["bp_loop_points_per_s"] = last["n"] / last["bp_loop_s"]
    return out


def _temp_beside(path: Path, suffix: str):
    """A temporary file next to ``path`` with ordinary permissions: (fd, name)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)
    return fd, tmp


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = _temp_beside(path, ".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _table(res: dict) -> str:
    def fmt(v):
        return "" if v is None else f"{v:.3g}"

    top = res["at_n"]
    lines = [
        "# Projection throughput",
        "",
        f"Rig: `{res['rig']}`.",
        f"Machine: {res['machine']['cpus']} CPUs, Python {res['machine']['python']}, "
        f"numpy {res['machine']['numpy']}; 1-min load average at the start "
        f"{res['machine']['loadavg_1min']:.2f}. One process, best of several runs. CPU time "
        "is the cost of the code itself; wall time also counts other jobs on the machine "
        "(the two agree on an idle machine).",
        "",
        "| | CPU time basis | wall time basis | target |",
        "|---|---:|---:|---:|",
    ]
    for name in ("fp", "bp"):
        lines.append(f"| {name.upper()} points/s at n = {top:,} | "
                     f"{res[name + '_points_per_s_cpu'] / 1e6:.2f} M | "
                     f"{res[name + '_points_per_s_wall'] / 1e6:.2f} M | "
                     f">= {TARGETS[name + '_points_per_s'] / 1e6:.1f} M |")
    for name in ("fp", "bp"):
        key = f"{name}_scaling_1e6_over_1e4"
        if key + "_cpu" in res:
            lines.append(f"| {name.upper()} time(1e6) / time(1e4) | {res[key + '_cpu']:.1f} | "
                         f"{res[key + '_wall']:.1f} | <= {TARGETS['scaling_max']:.0f} |")
    lines.append(f"| all targets met | {'yes' if res['meets_targets'] else 'no'} | "
                 f"{'yes' if res['meets_targets_wall'] else 'no'} | |")
    if "fp_loop_points_per_s" in res:
        lines += ["", f"Per-point loop (one `Rig.project` / `Rig.backproject` call per point): "
                      f"FP {res['fp_loop_points_per_s'] / 1e3:.1f} k points/s, "
                      f"BP {res['bp_loop_points_per_s'] / 1e3:.1f} k points/s (wall)."]
    lines += ["", "| n | FP wall s | FP CPU s | FP M pts/s (CPU) | BP wall s | BP CPU s | "
                  "BP M pts/s (CPU) | FP loop s | BP loop s |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in res["rows"]:
        n = row["n"]
        lines.append(f"| {n:,} | {fmt(row['fp_s'])} | {fmt(row['fp_cpu_s'])} | "
                     f"{n / row['fp_cpu_s'] / 1e6:.3g} | {fmt(row['bp_s'])} | "
                     f"{fmt(row['bp_cpu_s'])} | {n / row['bp_cpu_s'] / 1e6:.3g} | "
                     f"{fmt(row.get('fp_loop_s'))} | {fmt(row.get('bp_loop_s'))} |")
    return "\n".join(lines) + "\n"


def _plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res["rows"]
    n = np.array([r["n"] for r in rows])
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(11, 4.2))
    series = (("fp_s", "FP vectorised, wall", "o-", "C0"),
              ("fp_cpu_s", "FP vectorised, CPU", "x:", "C0"),
              ("fp_loop_s", "FP per-point loop", "o--", "C2"),
              ("bp_s", "BP vectorised, wall", "s-", "C1"),
              ("bp_cpu_s", "BP vectorised, CPU", "+:", "C1"),
              ("bp_loop_s", "BP per-point loop", "s--", "C3"))
    for key, label, style, color in series:
        sel = [r for r in rows if key in r]
        x = np.array([r["n"] for r in sel])
        t = np.array([r[key] for r in sel])
        ax_t.loglog(x, t, style, color=color, label=label)
        ax_r.loglog(x, x / t, style, color=color, label=label)
    ax_t.loglog(n, n / TARGETS["fp_points_per_s"], "-", color="grey", lw=0.8,
                label="FP target rate")
    ax_t.set(xlabel="points n", ylabel="time (s)", title="Time")
    ax_r.axhline(TARGETS["fp_points_per_s"], color="C0", ls=":", lw=1)
    ax_r.axhline(TARGETS["bp_points_per_s"], color="C1", ls=":", lw=1)
    ax_r.set(xlabel="points n", ylabel="points / s", title="Throughput (dotted: targets)")
    for ax in (ax_t, ax_r):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("spherecat FP/BP on the paper rig (cf. Barone et al. 2018, Fig. 4)")
    fig.tight_layout()
    fd, tmp = _temp_beside(path, ".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=110)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    finally:
        plt.close(fig)


def write_report(res: dict, out_dir) -> dict:
    """Write projection.md, projection.json and projection.png into out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(out / "projection.json", (json.dumps(res, indent=2) + "\n").encode())
    _atomic_write(out / "projection.md", _table(res).encode())
    _plot(res, out / "projection.png")
    return {k: str(out / f"projection.{k}") for k in ("md", "json", "png")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="n in (1, 1e2, 1e4, 1e6), loops to 100 points: a few seconds")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1]
                                             / "reports" / "benchmark"),
                        help="output folder (default: reports/benchmark)")
    args = parser.parse_args(argv)
    if args.quick:
        res = measure(QUICK_SIZES, QUICK_LOOP_SIZES, repeats=5, min_time=0.05)
    else:
        res = measure()
    paths = write_report(res, args.out)
    print(_table(res))
    print("wrote", ", ".join(paths.values()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
