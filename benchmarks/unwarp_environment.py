"""Issue 14, item 5: a checker environment at infinity, rendered and unwarped, against the predicted grid.

The paper scene's rig (scenes/paper.toml) sees only the lon-lat checker of
:mod:`spherecat.unwarp.environment` (32 x 16 squares of 11.25 degrees, as Mitsuba's
envmap, no board). The render is unwarped at D = inf into a 2048 x 512 panorama of
latitudes -60 to 60 degrees, with the true rig and with the committed calibration of
the paper scene (reports/paper/calib.json, whose camera is the scene's). The checker's
corners are found by the saddle fit started on the predicted grid, and their deviation
from it is reported in panorama pixels and, mapped through the maps, in image pixels.

Then the non-central parallax, from the model alone: for a scene on a sphere of radius
D_true about the mirror centre unwarped as if at D = inf, the image-pixel distance
between the two forward projections of each panorama direction, against D_true.

Usage::

    .venv/bin/python benchmarks/unwarp_environment.py [--spp 64] [--out reports/unwarp]

Writes environment.json, environment.md, panorama.png and deviation.png into --out.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import spherecat as sc  # noqa: E402
from spherecat.io.atomic import write_bytes, write_json  # noqa: E402
from spherecat.io.images import write_png  # noqa: E402
from spherecat.render.render import scene_dict, use_variant  # noqa: E402
from spherecat.scene.scenefile import load_scene  # noqa: E402
from spherecat.unwarp.environment import checker_bitmap, corner_grid, envmap_emitter, grid_deviation  # noqa: E402
from spherecat.unwarp.maps import maps_for_points, surface_points  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SQUARES, SIZE, LATITUDE = (32, 16), (2048, 512), (-math.pi / 3, math.pi / 3)
BITMAP = (4096, 2049)
HALF_WINDOW = 8.0


def render_checker(scene, spp: int) -> np.ndarray:
    """(H, W) float32 grey render of the scene's mirror in the checker environment."""
    import mitsuba as mi

    variant = use_variant("auto")
    d = scene_dict(scene, None, variant=variant, spp=spp)
    d["environment"] = envmap_emitter(scene.rig, checker_bitmap(SQUARES, BITMAP))
    image = np.array(mi.render(mi.load_dict(d), spp=spp), dtype=np.float32)
    return image.mean(axis=2) if image.ndim == 3 else image


def image_deviation(rig, maps, grid, indices) -> np.ndarray:
    """Image-pixel distance (n,) between the found corners carried through the maps
    (bilinearly) and the exact FP of the corners' directions (NaN where not used)."""
    found = grid.found[grid.used].astype(np.float32)
    carried = np.stack([cv2.remap(m, found[:, :1], found[:, 1:], cv2.INTER_LINEAR)[:, 0] for m in maps], -1)
    a, b = indices[grid.used, 0], indices[grid.used, 1]
    theta, phi = -math.pi + 2 * math.pi * a / SQUARES[0], math.pi / 2 - math.pi * b / SQUARES[1]
    dirs = np.stack([np.cos(phi) * np.cos(theta), np.cos(phi) * np.sin(theta), np.sin(phi)], -1)
    exact = np.stack(maps_for_points(rig, surface_points(rig, dirs, math.inf, "sphere")), -1)
    out = np.full(len(grid.used), np.nan)
    out[grid.used] = np.linalg.norm(carried - exact, axis=1)
    return out


def check(rig, image: np.ndarray) -> tuple[dict, np.ndarray, object]:
    maps = sc.panorama_maps(rig, SIZE, math.inf, LATITUDE)
    panorama = cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR)
    predicted, indices = corner_grid(SQUARES, SIZE, LATITUDE)
    grid = grid_deviation(panorama, maps[0] >= 0, predicted, HALF_WINDOW)
    in_image = image_deviation(rig, maps, grid, indices)
    summary = {"corners": int(len(predicted)), "used": int(grid.used.sum()), "rms_px": grid.rms_px,
               "max_px": grid.max_px, "mean_px": np.mean(grid.deviation[grid.used], axis=0).tolist(),
               "image_rms_px": float(np.sqrt(np.nanmean(in_image**2))), "image_max_px": float(np.nanmax(in_image))}
    return summary, panorama, grid


def parallax(rig, depths=(100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0, 10000.0)) -> list[dict]:
    """Image-pixel parallax of a scene at D_true unwarped at D = inf (model only)."""
    far = np.stack(sc.panorama_maps(rig, (512, 128), math.inf, LATITUDE), -1)
    rows = []
    for depth in depths:
        near = np.stack(sc.panorama_maps(rig, (512, 128), depth, LATITUDE), -1)
        ok = (far[..., 0] >= 0) & (near[..., 0] >= 0)
        shift = np.linalg.norm(near - far, axis=-1)[ok]
        rows.append({"depth_mm": depth, "mean_px": float(shift.mean()), "p95_px": float(np.percentile(shift, 95)),
                     "max_px": float(shift.max())})
    return rows


def figure(path: Path, results: dict, grids: dict, rows: list[dict]) -> None:
    fig, axes = plt.subplots(3, 1, figsize=(11, 11), gridspec_kw={"height_ratios": [1, 1, 1.1]})
    for ax, (name, grid) in zip(axes[:2], grids.items()):
        used = grid.used
        ax.quiver(grid.predicted[used, 0], grid.predicted[used, 1], grid.deviation[used, 0],
                  -grid.deviation[used, 1], angles="xy", scale_units="xy", scale=1 / 200, width=0.002)
        ax.set_xlim(0, SIZE[0])
        ax.set_ylim(SIZE[1], 0)
        ax.set_aspect("equal")
        r = results[name]
        ax.set_title(f"{name} rig: corner deviation x200, RMS {r['rms_px']:.3f} px, max {r['max_px']:.3f} px "
                     f"({r['used']} corners)")
    depth = [r["depth_mm"] for r in rows]
    for key in ("mean_px", "p95_px", "max_px"):
        axes[2].loglog(depth, [r[key] for r in rows], marker="o", label=key.replace("_px", ""))
    axes[2].set_xlabel("true depth D (mm), unwarped at D = inf")
    axes[2].set_ylabel("parallax in the image (px)")
    axes[2].set_title("non-central parallax of the paper rig (model)")
    axes[2].grid(True, which="both", alpha=0.3)
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def markdown(doc: dict) -> str:
    lines = ["# Panorama of a checker environment at infinity (issue 14, item 5)", "",
             f"Paper scene, {doc['spp']} spp ({doc['variant']}), render {doc['render_s']:.1f} s; panorama "
             f"{SIZE[0]} x {SIZE[1]}, latitudes -60..60 deg, D = inf; checker {SQUARES[0]} x {SQUARES[1]} squares; "
             f"saddle window {HALF_WINDOW:g} px.", "",
             "| rig | corners used | RMS px | max px | mean (x, y) px | image RMS px | image max px |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for name, r in doc["results"].items():
        lines.append(f"| {name} | {r['used']}/{r['corners']} | {r['rms_px']:.4f} | {r['max_px']:.4f} | "
                     f"({r['mean_px'][0]:+.4f}, {r['mean_px'][1]:+.4f}) | {r['image_rms_px']:.4f} | "
                     f"{r['image_max_px']:.4f} |")
    lines += ["", "Target (true rig): RMS <= 0.3 px in the panorama.", "",
              "Non-central parallax (model): a scene at D unwarped at D = inf, image pixels.", "",
              "| D mm | mean px | 95% px | max px |", "|---:|---:|---:|---:|"]
    lines += [f"| {r['depth_mm']:g} | {r['mean_px']:.3f} | {r['p95_px']:.3f} | {r['max_px']:.3f} |"
              for r in doc["parallax"]]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--scene", type=Path, default=REPO / "scenes" / "paper.toml")
    parser.add_argument("--calib", type=Path, default=REPO / "reports" / "paper" / "calib.json")
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "unwarp")
    args = parser.parse_args()
    scene = load_scene(args.scene)
    calib = json.loads(args.calib.read_text())["mirror"]
    rigs = {"true": scene.rig, "calibrated": scene.rig.with_mirror(sc.SphericalMirror(calib["center"],
                                                                                       calib["radius"]))}
    start = time.perf_counter()
    image = render_checker(scene, args.spp)
    render_s = time.perf_counter() - start
    results, grids, panoramas = {}, {}, {}
    for name, rig in rigs.items():
        results[name], panoramas[name], grids[name] = check(rig, image)
    rows = parallax(scene.rig)
    doc = {"spp": args.spp, "variant": use_variant("auto"), "render_s": render_s, "results": results,
           "parallax": rows, "calibration": str(args.calib.relative_to(REPO) if args.calib.is_relative_to(REPO)
                                                 else args.calib)}
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "environment.json", doc)
    write_bytes(args.out / "environment.md", markdown(doc).encode("utf-8"))
    write_png(args.out / "panorama.png", np.clip(panoramas["true"] * 255 + 0.5, 0, 255).astype(np.uint8))
    figure(args.out / "deviation.png", results, grids, rows)
    print(markdown(doc))


if __name__ == "__main__":
    main()
