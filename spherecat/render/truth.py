"""Ground truth of a rendered set, and the layout of its folder.

A rendered set DIR holds, per view i (id ``view_{i:03d}``)::

    view_000.png    the camera-model image (8- or 16-bit grey)
    view_000.exr    the linear render (float32 RGB)
    view_000.json   the view's record, written last: the cache key (hash of
                    everything that determines its pixels), each image's size in
                    bytes and SHA-256, render time, crop, spp and its passes; a
                    view is finished when the key matches and both images have the
                    recorded size and hash and decode

and, for the whole set, ``contact_sheet.png`` and ``truth.json``, written after all
views. truth.json::

    {"scene": name, "scene_file": path or null, "seed": int,
     "camera": {"K": 3x3, "dist": [k1, k2, p1, p2, k3], "width": W, "height": H},
     "mirror": {"center": [x, y, z], "radius": r},
     "board": {"cols": c, "rows": r, "square": s, "border": b},
     "render": {...}, "sensor": {...}, "variant": "llvm_ad_rgb",
     "views": [{"id": "view_000", "image": "view_000.png", "exr": "view_000.exr",
                "rvec": [..], "tvec": [..], "corners_cam": [[x, y, z], ..],
                "corners_px": [[u, v] or null, ..], "visible": [bool, ..],
                "render_time_s": t}, ..]}

Units: mm, camera frame (OpenCV); pixels in OpenCV's convention (centres at integers).
``corners_cam`` are the board's inner corners in the camera frame, in board order
(k = j*cols + i); ``corners_px`` is the model's forward projection of them (null where
it has none); ``visible`` is status VISIBLE, inside the image and not hidden by the
board itself (see :func:`view_truth`); a hidden corner keeps its pixel.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import spherecat as sc
from spherecat.io import atomic
from spherecat.scene.board import Board
from spherecat.scene.posegen import Pose, board_blocks_reflection

TRUTH_FILE = "truth.json"
CONTACT_SHEET = "contact_sheet.png"


def view_id(index: int) -> str:
    """``view_000`` for index 0."""
    return f"view_{int(index):03d}"


def image_name(index: int) -> str:
    """File name of view ``index``'s camera-model PNG."""
    return f"{view_id(index)}.png"


def exr_name(index: int) -> str:
    """File name of view ``index``'s linear EXR."""
    return f"{view_id(index)}.exr"


def record_name(index: int) -> str:
    """File name of view ``index``'s record (the resume sidecar), written last."""
    return f"{view_id(index)}.json"


@dataclass(frozen=True)
class ViewTruth:
    """One view's ground truth. Arrays: corners_cam (N, 3) mm, corners_px (N, 2) px
    (NaN where the model has no projection), visible (N,) bool."""

    id: str
    image: str
    rvec: np.ndarray
    tvec: np.ndarray
    corners_cam: np.ndarray
    corners_px: np.ndarray
    visible: np.ndarray
    render_time_s: float | None = None

    @property
    def pose(self) -> Pose:
        return Pose(self.rvec, self.tvec)


@dataclass(frozen=True)
class Truth:
    """truth.json, read back: the rig as rendered, the board and every view.

    ``data`` is the parsed JSON, for the fields not lifted into attributes.
    """

    scene: str
    scene_file: str | None
    camera: Any
    mirror: Any
    board: Board
    views: tuple[ViewTruth, ...]
    data: dict

    @property
    def rig(self):
        return sc.Rig(self.camera, self.mirror)


def view_truth(rig, board: Board, pose: Pose, index: int) -> ViewTruth:
    """Ground truth of one view, from the whole scene: the corners through the model's
    forward projection, visible where the reflection exists (status VISIBLE: the
    mirror hides nothing on the path), images inside the image, and the board itself
    does not stand between the camera and the reflection point
    (:func:`spherecat.scene.posegen.board_blocks_reflection`)."""
    corners_cam = pose.transform(board.points)
    proj = rig.project(corners_cam)
    blocked = board_blocks_reflection(board, pose, proj.reflection)
    visible = (np.asarray(proj.status) == sc.Status.VISIBLE) & np.asarray(proj.in_image, dtype=bool) & ~blocked
    return ViewTruth(
        id=view_id(index),
        image=image_name(index),
        rvec=np.asarray(pose.rvec, dtype=np.float64),
        tvec=np.asarray(pose.tvec, dtype=np.float64),
        corners_cam=np.asarray(corners_cam, dtype=np.float64),
        corners_px=np.asarray(proj.pixels, dtype=np.float64),
        visible=visible,
    )


def _settings(obj) -> dict:
    return dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else dict(vars(obj))


def truth_dict(scene, views: list[ViewTruth], *, variant: str) -> dict:
    """The truth.json content for ``scene`` and its rendered ``views``."""
    cam = scene.camera
    return {
        "scene": scene.name,
        "scene_file": None if scene.path is None else str(scene.path),
        "seed": scene.seed,
        "camera": {"K": cam.K, "dist": cam.dist, "width": cam.width, "height": cam.height},
        "mirror": {"center": scene.mirror.center, "radius": scene.mirror.radius},
        "board": {"cols": scene.board.cols, "rows": scene.board.rows, "square": scene.board.square,
                  "border": scene.board.border},
        "render": _settings(scene.render),
        "sensor": _settings(scene.sensor),
        "variant": variant,
        "views": [
            {
                "id": v.id, "image": v.image, "exr": f"{v.id}.exr",
                "rvec": v.rvec, "tvec": v.tvec,
                "corners_cam": v.corners_cam, "corners_px": [None if not np.all(np.isfinite(p)) else p
                                                             for p in v.corners_px],
                "visible": v.visible, "render_time_s": v.render_time_s,
            }
            for v in views
        ],
    }


def write_truth(out_dir: str | Path, scene, views: list[ViewTruth], *, variant: str) -> Path:
    """Write ``out_dir/truth.json`` atomically; returns its path."""
    return atomic.write_json(Path(out_dir) / TRUTH_FILE, truth_dict(scene, views, variant=variant))


def _rows(value, width: int) -> np.ndarray:
    """(N, width) float64 from a list of rows, null rows -> NaN."""
    arr = np.array([[np.nan] * width if row is None else row for row in value], dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"expected rows of {width} numbers")
    return arr


def _vector(value, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"expected {n} numbers")
    return arr


def load_truth(path: str | Path) -> Truth:
    """Read truth.json (``path`` is the file or the folder holding it).

    Raises ValueError naming the file and the field when it is unreadable or malformed.
    """
    path = Path(path)
    if path.is_dir():
        path = path / TRUTH_FILE
    source = str(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{source}: cannot read ground truth: {exc}") from None
    def parse(field, build):
        try:
            return build()
        except KeyError as exc:
            raise ValueError(f"{source}: {field}: missing field {exc.args[0]!r}") from None
        except (TypeError, AttributeError, ValueError) as exc:
            raise ValueError(f"{source}: {field}: malformed: {exc}") from None

    def camera_of(c):
        return sc.Camera(np.asarray(c["K"], dtype=np.float64), dist=np.asarray(c["dist"], dtype=np.float64),
                         size=(int(c["width"]), int(c["height"])))

    def view_of(v):
        return ViewTruth(
            id=str(v["id"]), image=str(v["image"]),
            rvec=_vector(v["rvec"], 3), tvec=_vector(v["tvec"], 3),
            corners_cam=_rows(v["corners_cam"], 3), corners_px=_rows(v["corners_px"], 2),
            visible=np.asarray(v["visible"], dtype=bool), render_time_s=v.get("render_time_s"),
        )

    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a JSON object")
    camera = parse("camera", lambda: camera_of(data["camera"]))
    mirror = parse("mirror", lambda: sc.SphericalMirror(center=np.asarray(data["mirror"]["center"], dtype=np.float64),
                                                        radius=float(data["mirror"]["radius"])))
    board = parse("board", lambda: Board(cols=int(data["board"]["cols"]), rows=int(data["board"]["rows"]),
                                         square=float(data["board"]["square"]),
                                         border=float(data["board"].get("border", 1.0))))
    raw_views = parse("views", lambda: list(data["views"]))
    views = [parse(f"views[{i}]", lambda v=v: view_of(v)) for i, v in enumerate(raw_views)]
    return Truth(scene=str(data.get("scene", "")), scene_file=data.get("scene_file"), camera=camera,
                 mirror=mirror, board=board, views=tuple(views), data=data)
