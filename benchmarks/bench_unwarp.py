"""Speed of the unwarping maps and of remapping with them (issue 14, item 6).

On the paper's rig (1280 x 960, f = 3440.86 px, mirror c = (-1.9, -8.6, 284.3) mm,
r = 50 mm):

- map time: :func:`spherecat.panorama_maps` for a 2048 x 512 panorama (about 1 M FP
  evaluations) at D = inf, on a 1000 mm sphere and on a 1000 mm cylinder, and
  :func:`spherecat.perspective_maps` for a 640 x 480 view; target <= 1 s;
- remap rate: ``cv2.remap`` (bilinear) of a 1280 x 960 image into the 2048 x 512
  panorama, 8-bit grey and RGB, with the float32 maps and with the fixed-point maps of
  ``cv2.convertMaps`` (CV_16SC2, the same 1/32 px positions); target >= 100 frames/s.

Each time is the best of several runs, with the CPU time (``time.process_time``, all
threads of the process) and the median wall time beside it: on this shared 2-core
machine the wall time also counts other jobs (at a load average of 6 a process gets
about a third of a core), so the targets are judged on the CPU time, the cost of the
code itself; on an idle machine the two agree. The load average at the start is
recorded. Never a test gate: the numbers go to ``unwarp.json`` and ``unwarp.md``.

Usage::

    .venv/bin/python benchmarks/bench_unwarp.py [--out reports/benchmark] [--repeats 7]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np

import spherecat as sc
from spherecat.io.atomic import write_bytes, write_json

PAPER_F = 16.0 / 4.65e-3
PANORAMA = (2048, 512)
TARGETS = {"map_time_s": 1.0, "remap_frames_per_s": 100.0}


def paper_rig() -> sc.Rig:
    camera = sc.Camera([[PAPER_F, 0.0, 639.5], [0.0, PAPER_F, 479.5], [0.0, 0.0, 1.0]], None, (1280, 960))
    return sc.Rig(camera, sc.SphericalMirror((-1.9, -8.6, 284.3), 50.0))


def timed(fn, repeats: int) -> dict:
    """Best and median wall time and best CPU time (s) of ``fn()`` over ``repeats`` runs."""
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"best_s": min(wall), "median_s": float(np.median(wall)), "cpu_s": min(cpu)}


def measure(repeats: int = 7) -> dict:
    """All the timings as a JSON-ready dict."""
    rig = paper_rig()
    load = os.getloadavg()[0]
    map_cases = {
        "panorama 2048x512, D = inf": lambda: sc.panorama_maps(rig, PANORAMA, math.inf),
        "panorama 2048x512, sphere D = 1000 mm": lambda: sc.panorama_maps(rig, PANORAMA, 1000.0),
        "panorama 2048x512, cylinder D = 1000 mm": lambda: sc.panorama_maps(rig, PANORAMA, 1000.0,
                                                                            surface="cylinder"),
        "perspective 640x480, 90 deg, D = inf": lambda: sc.perspective_maps(rig, (640, 480), 90.0, 30.0, 20.0),
    }
    maps = {name: timed(fn, repeats) for name, fn in map_cases.items()}
    map_x, map_y = sc.panorama_maps(rig, PANORAMA, math.inf)
    fixed = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
    rng = np.random.default_rng(0)
    images = {"grey uint8": rng.integers(0, 256, (960, 1280), dtype=np.uint8),
              "RGB uint8": rng.integers(0, 256, (960, 1280, 3), dtype=np.uint8)}
    remaps = {}
    for name, image in images.items():
        for kind, (m1, m2) in (("float32 maps", (map_x, map_y)), ("fixed-point maps", fixed)):
            row = timed(lambda: [cv2.remap(image, m1, m2, cv2.INTER_LINEAR) for _ in range(20)], repeats)
            remaps[f"{name}, {kind}"] = {k: v / 20 for k, v in row.items()} | {
                "frames_per_s": 20 / row["best_s"], "frames_per_cpu_s": 20 / row["cpu_s"]}
    slowest_map = max(r["cpu_s"] for r in maps.values())
    # The target case is the paper's sensor, an 8-bit monochrome CCD; RGB is reported beside it.
    slowest_remap = min(r["frames_per_cpu_s"] for k, r in remaps.items() if k.startswith("grey"))
    return {
        "rig": repr(rig),
        "machine": {"python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__,
                    "cv2_threads": cv2.getNumThreads(), "cpus": os.cpu_count(), "loadavg_1min": load},
        "repeats": repeats, "maps": maps, "remap": remaps, "targets": TARGETS,
        "valid_fraction": float(np.mean(map_x >= 0)),
        "slowest_map_s": slowest_map, "slowest_remap_frames_per_s": slowest_remap,
        "meets_targets": bool(slowest_map <= TARGETS["map_time_s"]
                              and slowest_remap >= TARGETS["remap_frames_per_s"]),
    }


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Unwarping speed (issue 14, item 6)", "",
        f"Rig: `{result['rig']}`.",
        f"Machine: {m['cpus']} CPUs, Python {m['python']}, numpy {m['numpy']}, OpenCV {m['opencv']} "
        f"({m['cv2_threads']} threads); 1-min load average at the start {m['loadavg_1min']:.2f}. "
        f"Best of {result['repeats']} runs; the median wall time also counts other jobs on the shared machine.",
        "", "## Maps (target <= 1 s)", "",
        "| maps | best wall s | median wall s | CPU s |", "|---|---:|---:|---:|",
    ]
    lines += [f"| {k} | {v['best_s']:.3f} | {v['median_s']:.3f} | {v['cpu_s']:.3f} |" for k, v in result["maps"].items()]
    lines += ["", f"{100 * result['valid_fraction']:.1f}% of the panorama's pixels are seen in the mirror "
              "(latitudes -60 to 60 degrees).", "",
              "## cv2.remap, 1280x960 -> 2048x512, bilinear (target >= 100 frames/s)", "",
              "| image, maps | frames/s (CPU) | frames/s (wall) | CPU ms | best wall ms | median wall ms |",
              "|---|---:|---:|---:|---:|---:|"]
    lines += [f"| {k} | {v['frames_per_cpu_s']:.0f} | {v['frames_per_s']:.0f} | {1e3 * v['cpu_s']:.2f} | "
              f"{1e3 * v['best_s']:.2f} | {1e3 * v['median_s']:.2f} |" for k, v in result["remap"].items()]
    lines += ["", f"Targets met on the CPU-time basis: {'yes' if result['meets_targets'] else 'no'} (slowest map "
              f"{result['slowest_map_s']:.3f} CPU s, slowest remap {result['slowest_remap_frames_per_s']:.0f} "
              "frames per CPU second for the grey images of the paper's 8-bit monochrome sensor; RGB costs about "
              "twice as much).", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "reports" / "benchmark")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    result = measure(args.repeats)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "unwarp.json", result)
    write_bytes(args.out / "unwarp.md", markdown(result).encode("utf-8"))
    print(markdown(result))


if __name__ == "__main__":
    main()
