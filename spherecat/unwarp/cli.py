"""``spherecat unwarp CALIB IMAGE... --mode panorama|perspective --out DIR``.

CALIB is a truth.json (the rig as rendered) or a calib.json (the calibrated rig, read
with :func:`spherecat.calib.calibfile.load_calibration`: calib.json holds its camera).
Each IMAGE is remapped with the maps of :mod:`spherecat.unwarp.maps`
(``cv2.remap``, bilinear, black where the map is -1) and written to DIR as
``<stem>_<mode>.png`` (``.exr`` for an EXR input, kept linear float). ``--save-maps
FILE.npz`` keeps the maps (``map_x``, ``map_y`` float32 and ``meta``, a JSON string
with the mode, its parameters and the rig), so that frames of a video are remapped
with ``cv2.remap(frame, map_x, map_y, cv2.INTER_LINEAR)`` without recomputing them.

Every output is checked before the work (:mod:`spherecat.io.outputs`); bad input is one
line ``spherecat unwarp: FILE: field: problem`` and exit status 2.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import cv2
import numpy as np

from spherecat.calib.calibfile import load_calibration
from spherecat.cli import command
from spherecat.io.atomic import write_bytes
from spherecat.io.images import read_exr, read_png, write_exr, write_png
from spherecat.io.outputs import output_dir, output_file
from spherecat.model.camera import Camera
from spherecat.model.rig import Rig
from spherecat.render.truth import load_truth
from spherecat.unwarp.maps import panorama_maps, perspective_maps

MODES = ("panorama", "perspective")


def add_arguments(parser) -> None:
    """Arguments of ``spherecat unwarp``."""
    parser.add_argument("calib", metavar="CALIB", help="calib.json (spherecat calibrate) or truth.json (spherecat render)")
    parser.add_argument("images", metavar="IMAGE", nargs="*", help="images of the rig to unwarp (PNG, EXR, ...)")
    parser.add_argument("--mode", choices=MODES, default="panorama", help="what to make (default panorama)")
    parser.add_argument("--out", metavar="DIR", default=None, help="output folder (needed with images)")
    parser.add_argument("--size", nargs=2, type=int, metavar=("W", "H"), default=None,
                        help="output pixels (default 2048 512 for a panorama, 640 480 for a view)")
    parser.add_argument("--depth", type=float, default=math.inf, metavar="MM",
                        help="radius of the depth surface about the mirror centre, mm, or inf (default)")
    parser.add_argument("--surface", choices=("sphere", "cylinder"), default="sphere",
                        help="depth surface: sphere about the mirror centre, or cylinder about its axis")
    parser.add_argument("--latitude", nargs=2, type=float, metavar=("LO", "HI"), default=(-60.0, 60.0),
                        help="panorama latitudes, degrees, > 0 towards the camera (default -60 60)")
    parser.add_argument("--fov", type=float, default=90.0, metavar="DEG", help="view: horizontal field of view")
    for angle, text in (("yaw", "longitude"), ("pitch", "latitude"), ("roll", "turn about the optical axis")):
        parser.add_argument(f"--{angle}", type=float, default=0.0, metavar="DEG",
                            help=f"view: {text}, degrees, in the panorama frame (default 0)")
    parser.add_argument("--save-maps", metavar="FILE.npz", default=None, help="also write the maps to this file")


def load_rig(path: str | Path) -> Rig:
    """The rig of a truth.json or a calib.json; ValueError ``FILE: field: problem``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{path}: (file): cannot read it: {exc}") from None
    if isinstance(data, dict) and "schema" in data:
        return load_calibration(path).rig
    return load_truth(path).rig


def compute_maps(rig: Rig, args) -> tuple[np.ndarray, np.ndarray, dict]:
    """(map_x, map_y, meta) for the command's arguments; meta records what made them."""
    if args.mode == "panorama":
        size = tuple(args.size or (2048, 512))
        params = {"size": size, "depth": args.depth, "surface": args.surface, "latitude_deg": list(args.latitude)}
        maps = panorama_maps(rig, size, args.depth, tuple(math.radians(a) for a in args.latitude), args.surface)
    else:
        size = tuple(args.size or (640, 480))
        params = {"size": size, "depth": args.depth, "surface": args.surface, "fov_deg": args.fov,
                  "yaw_deg": args.yaw, "pitch_deg": args.pitch, "roll_deg": args.roll}
        maps = perspective_maps(rig, size, args.fov, args.yaw, args.pitch, args.roll, args.depth, args.surface)
    meta = {"mode": args.mode, **params, "depth": None if math.isinf(args.depth) else args.depth,
            "camera": {"K": rig.camera.K.tolist(), "dist": rig.camera.dist.tolist(), "size": list(rig.camera.size)},
            "mirror": {"center": rig.mirror.center.tolist(), "radius": rig.mirror.radius}}
    return maps[0], maps[1], meta


def save_maps(path: Path, map_x: np.ndarray, map_y: np.ndarray, meta: dict) -> Path:
    """Write the maps as .npz atomically: map_x, map_y (float32) and meta (a JSON string)."""
    buffer = io.BytesIO()
    np.savez(buffer, map_x=map_x, map_y=map_y, meta=np.array(json.dumps(meta)))
    return write_bytes(path, buffer.getvalue())


def output_name(image: Path, mode: str) -> str:
    """``<stem>_<mode>.png``, or ``.exr`` for an EXR input."""
    return f"{image.stem}_{mode}{'.exr' if image.suffix.lower() == '.exr' else '.png'}"


def _check_arguments(args) -> tuple[list[Path], Path | None, Path | None]:
    """(images, output folder, maps file), checked before any work."""
    images = [Path(p) for p in args.images]
    if not images and args.save_maps is None:
        raise ValueError("nothing to do: give images (with --out) or --save-maps")
    names = [output_name(p, args.mode) for p in images]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"images: two inputs would both be written as {', '.join(twice)}; rename one")
    inputs = [args.calib, *images]
    out = None
    if images:
        if args.out is None:
            raise ValueError("--out: give the folder for the unwarped images")
        out = output_dir(args.out, files=names, inputs=inputs)
    maps_file = None if args.save_maps is None else output_file(args.save_maps, inputs=inputs, what="--save-maps")
    return images, out, maps_file


def _read(path: Path, camera: Camera) -> np.ndarray:
    image = read_exr(path) if path.suffix.lower() == ".exr" else read_png(path)
    if image.shape[1::-1] != tuple(camera.size):
        raise ValueError(f"{path}: size: {image.shape[1]} x {image.shape[0]} px, but the calibration's camera "
                         f"is {camera.size[0]} x {camera.size[1]} px")
    return image


@command("unwarp")
def run(args) -> int:
    """``spherecat unwarp``: 0 when every image was written, 2 for bad input or output."""
    images, out, maps_file = _check_arguments(args)
    rig = load_rig(args.calib)
    sources = [_read(p, rig.camera) for p in images]
    map_x, map_y, meta = compute_maps(rig, args)
    if maps_file is not None:
        save_maps(maps_file, map_x, map_y, meta)
        print(f"unwarp: wrote {maps_file}")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    for path, image in zip(images, sources):
        result = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        target = out / output_name(path, args.mode)
        (write_exr if target.suffix == ".exr" else write_png)(target, result)
        print(f"unwarp: wrote {target}")
    valid = float(np.mean(map_x >= 0))
    print(f"unwarp: {args.mode} {map_x.shape[1]} x {map_x.shape[0]}, {100 * valid:.1f}% of pixels seen in the mirror")
    return 0
