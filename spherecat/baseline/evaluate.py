"""The sphere model and the central baseline, scored side by side on the same corners.

:func:`evaluate` fits the central model of :mod:`spherecat.baseline.fit` (or takes one
already fitted) and scores both models with the same code, residual = observed -
predicted pixel. Inputs come through the shared loaders
(:func:`spherecat.render.truth.load_truth`, :func:`spherecat.calib.detect.load_detections`).
:func:`flatten_metrics` gives the ``central.*`` metrics of ``spherecat validate``; the
figure is :func:`spherecat.report.figures.central_baseline`.

Regions of the mirror image: a pixel's *radial fraction* is the angle between its
viewing ray and the direction to the (true) mirror centre over the limb angle
``asin(r/|c|)`` (0 at the mirror's image centre, 1 on its silhouette, the definition of
:mod:`spherecat.scene.posegen`); ``< RIM_FRACTION`` is "centre", the rest "rim".

Held-out points: the camera frame cannot be shared (the central model's frame is its
own), but the board frame is: each model predicts held-out board-frame points with its
own fitted pose of that board, and the true pixels come from the true rig and the true
pose (noise-free). Two sets per view: ``in_plane``, the square centres and edge
mid-points between the corners (interpolation on the calibration planes), and
``off_plane``, the corner grid lifted ``OFF_PLANE_SQUARES`` squares along the board
normal to both sides (3D points at other depths: there a central model must fail, since
it maps every point of a ray through its single viewpoint to one pixel). Points the true
rig does not see, or that fall outside the image, are left out.

On the paper scene (boards 40-100 mm from the mirror, 15 views, detections = true
pixels + 0.02 px noise) the central model misfits the corners themselves: RMS 0.68 px
(0.49 centre, 0.97 rim) against the sphere model's 0.028 px, the noise level. That
misfit is systematic, so it persists between the corners (in-plane held-out RMS
0.59 px, sphere 0.007 px); off the planes (24 mm) the parallax adds to it: 3.3 px RMS,
up to 48 px at the rim (sphere 0.016 px). The central model's figures are model error:
at 0.05 px noise they are the same to 0.01 px. With the boards far from the mirror
(150-450 mm, 45 degrees tilt) the viewpoint spread is small: central RMS 0.044 px,
in-plane 0.030 px, off-plane 0.29 px.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spherecat.baseline.fit import CentralFit, calibrate_central
from spherecat.calib.detect import DETECTIONS_FILE, Detections, load_detections
from spherecat.model.camera import Camera
from spherecat.model.mirror import SphericalMirror
from spherecat.model.project import Status
from spherecat.model.rig import Rig
from spherecat.render.truth import TRUTH_FILE, Truth, load_truth
from spherecat.model.poses import Pose

#: Radial fraction (of the limb angle) that splits "centre" from "rim".
RIM_FRACTION = 0.5
#: Off-plane held-out points: the corner grid lifted this many squares to each side.
OFF_PLANE_SQUARES = 2.0


def radial_fraction(rig, pixels):
    """Radial fraction (...) of pixels (..., 2) in the mirror's image.

    The angle between each pixel's viewing ray and the direction to the mirror centre,
    over the limb angle ``asin(r/|c|)``: 0 at the mirror's image centre, 1 on its
    silhouette. NaN where the pixel cannot be unprojected.
    """
    back = rig.camera.unproject(np.asarray(pixels, dtype=np.float64))
    rays, valid = back.direction, back.valid
    c = rig.mirror.center
    axis = c / np.linalg.norm(c)
    limb = math.asin(rig.mirror.radius / float(np.linalg.norm(c)))
    angle = np.arccos(np.clip(rays @ axis, -1.0, 1.0))
    return np.where(valid, angle / limb, np.nan)


def heldout_points(board):
    """The held-out board-frame points (mm): {"in_plane": (M, 3), "off_plane": (2 N, 3)}.

    in_plane: the square centres, then the mid-points of the square sides along x and
    along y, between the inner corners. off_plane: the corners lifted
    ``OFF_PLANE_SQUARES * square`` to the -z side (printed face, towards the mirror),
    then to the +z side.
    """
    s = board.square
    i, j = np.meshgrid(np.arange(board.cols - 1), np.arange(board.rows - 1))
    centres = np.stack([(i + 0.5) * s, (j + 0.5) * s], axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(board.cols - 1), np.arange(board.rows))
    along_x = np.stack([(i + 0.5) * s, j * s], axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(board.cols), np.arange(board.rows - 1))
    along_y = np.stack([i * s, (j + 0.5) * s], axis=-1).reshape(-1, 2)
    flat = np.concatenate([centres, along_x, along_y])
    in_plane = np.concatenate([flat, np.zeros((flat.shape[0], 1))], axis=-1)
    lift = np.array([0.0, 0.0, OFF_PLANE_SQUARES * s])
    off_plane = np.concatenate([board.points - lift, board.points + lift])
    return {"in_plane": in_plane, "off_plane": off_plane}


def mirror_outline(rig):
    """(the mirror's image centre (2,), [the centre/rim boundary (181, 2), the mirror's
    silhouette (181, 2)]) in px: where the radial fraction is 0, RIM_FRACTION and 1."""
    c = rig.mirror.center
    axis = c / np.linalg.norm(c)
    limb = math.asin(rig.mirror.radius / float(np.linalg.norm(c)))
    u = np.cross(axis, [0.0, 0.0, 1.0]) if abs(axis[2]) < 0.999 else np.array([1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    phi = np.linspace(0.0, 2 * np.pi, 181)
    outlines = []
    for frac in (RIM_FRACTION, 1.0):
        a = frac * limb
        rays = (math.cos(a) * axis + math.sin(a) * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w))
        outlines.append(rig.camera.project(rays).pixels)
    return rig.camera.project(axis).pixels, outlines




@dataclass(frozen=True, eq=False)
class BaselineEvaluation:
    """Both models scored on the same data (see :func:`evaluate`).

    view_ids: the V views compared (detected, calibrated by the sphere model, and kept by
    the central fit). observed (V, N, 2): detected corners, px. residuals: {"sphere",
    "central"} -> (V, N, 2) observed - predicted px, NaN where not scored (a corner is
    scored when both models predict it). radial (V, N): radial fraction of each detected
    corner. heldout: {set: {"sphere": (V, M), "central": (V, M), "true_px": (V, M, 2),
    "radial": (V, M)}}: prediction distances (px), the true pixels and their radial
    fraction, NaN where not scored. central: the :class:`CentralFit`. image_size: (width,
    height). metrics: the JSON-ready dict of :func:`metrics_dict`. limb: the
    :func:`mirror_outline` of the true rig, for the figure.
    """

    view_ids: tuple
    observed: np.ndarray
    residuals: dict
    radial: np.ndarray
    heldout: dict
    central: CentralFit
    image_size: tuple
    metrics: dict
    limb: tuple


def evaluate(truth, detections, sphere, *, central=None, center_px=None) -> BaselineEvaluation:
    """Score the sphere model and the central model side by side.

    truth: a :class:`~spherecat.render.truth.Truth` or the path of truth.json (or of its
    folder). detections: a :class:`~spherecat.calib.detect.Detections` or the path of
    detections.json (or of its folder). sphere: the sphere model's calibration, a
    ``CalibrationResult`` (fields ``mirror``, ``poses`` [(id, Pose)], optionally
    ``intrinsics``), a calib.json dict or its path. central: a :class:`CentralFit`
    already fitted on these detections (views in detections order), or None to fit one
    with :func:`calibrate_central` (``center_px`` passed on). Bad input raises
    ValueError naming the file or argument.
    """
    truth = truth if isinstance(truth, Truth) else load_truth(truth)
    rig, board = truth.rig, truth.board
    true_poses = {v.id: v.pose for v in truth.views}
    detected = _detected_pixels(detections, board)
    s_rig, s_poses = _sphere_model(sphere, rig.camera)

    ids = [i for i in detected if i in true_poses]
    observed = np.stack([detected[i] for i in ids]) if ids else np.zeros((0, board.n, 2))
    if central is None:
        central = calibrate_central(board, observed, rig.camera.size, center_px=center_px)
    elif central.used.size != len(ids):
        raise ValueError(f"central: fitted on {central.used.size} views, but {len(ids)} views have detections "
                         "and truth")

    keep = [k for k, i in enumerate(ids) if i in s_poses and central.used[k]]
    view_ids = tuple(ids[k] for k in keep)
    obs = observed[keep]
    res_s = np.stack([obs[n] - s_rig.project(s_poses[ids[k]].transform(board.points)).pixels
                      for n, k in enumerate(keep)]) if keep else np.zeros((0, board.n, 2))
    res_c = central.residuals_px[keep]
    scored = np.isfinite(res_s).all(axis=-1) & np.isfinite(res_c).all(axis=-1)
    res_s = np.where(scored[..., None], res_s, np.nan)
    res_c = np.where(scored[..., None], res_c, np.nan)
    radial = radial_fraction(rig, obs) if keep else np.zeros((0, board.n))
    views = [(k, true_poses[ids[k]], s_poses[ids[k]]) for k in keep]
    heldout = {name: _score_heldout(rig, s_rig, central, pts, views) for name, pts in heldout_points(board).items()}
    metrics = metrics_dict(res_s, res_c, radial, heldout, central, view_ids, len(ids),
                           OFF_PLANE_SQUARES * board.square)
    return BaselineEvaluation(view_ids, obs, {"sphere": res_s, "central": res_c}, radial, heldout, central,
                              rig.camera.size, metrics, mirror_outline(rig))


def _score_heldout(rig, s_rig, central, pts, views):
    """Prediction errors (px) of both models at board-frame points ``pts`` (M, 3), mm, on
    ``views`` [(central view index, true Pose, sphere Pose)]: {"radial", "sphere",
    "central"} (V, M) and "true_px" (V, M, 2), NaN where either model or the truth has
    no pixel."""
    rad, err_s, err_c, where = [], [], [], []
    for k, true_pose, s_pose in views:
        true_proj = rig.project(true_pose.transform(pts))
        seen = (np.asarray(true_proj.status) == Status.VISIBLE) & np.asarray(true_proj.in_image, dtype=bool)
        true_px = np.where(seen[:, None], true_proj.pixels, np.nan)
        e_s = np.linalg.norm(s_rig.project(s_pose.transform(pts)).pixels - true_px, axis=-1)
        e_c = np.linalg.norm(central.project(pts, k) - true_px, axis=-1)
        ok = np.isfinite(e_s) & np.isfinite(e_c)
        rad.append(np.where(ok, radial_fraction(rig, np.where(ok[:, None], true_px, 0.0)), np.nan))
        err_s.append(np.where(ok, e_s, np.nan))
        err_c.append(np.where(ok, e_c, np.nan))
        where.append(np.where(ok[:, None], true_px, np.nan))
    if not views:
        empty = np.zeros((0, pts.shape[0]))
        return {"radial": empty, "sphere": empty, "central": empty, "true_px": np.zeros((0, pts.shape[0], 2))}
    return {"radial": np.array(rad), "sphere": np.array(err_s), "central": np.array(err_c),
            "true_px": np.array(where)}


def _stats(d):
    d = np.asarray(d, dtype=np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"n": 0, "mean_px": None, "max_px": None, "rms_px": None}
    return {"n": int(d.size), "mean_px": float(d.mean()), "max_px": float(d.max()),
            "rms_px": float(np.sqrt(np.mean(d * d)))}


def _by_region(d, radial):
    d = np.asarray(d, dtype=np.float64)
    centre = radial < RIM_FRACTION
    rim = radial >= RIM_FRACTION
    return {"all": _stats(d), "centre": _stats(d[centre]), "rim": _stats(d[rim])}


def metrics_dict(res_s, res_c, radial, heldout, central, view_ids, n_total, off_plane_mm) -> dict:
    """The side-by-side metrics as a JSON-ready dict (arguments as :func:`evaluate` builds them).

    Layout: {"sphere": {...}, "central": {...}, "sphere_ahead": bool, "rms_ratio":
    central RMS / sphere RMS, "views_compared", "views_total", "rim_fraction",
    "off_plane_mm"}, each model with "reprojection" {"all", "centre", "rim"} and
    "heldout" {"in_plane", "off_plane"} -> {"all", "centre", "rim"}, each leaf
    {"n", "mean_px", "max_px", "rms_px"} (floats; None where there are no points). The
    central model adds its fit: status, solver, message, K, xi, dist, views_used,
    attempts. :func:`flatten_metrics` turns it into {dotted name: number}.
    """
    out = {}
    for name, res in (("sphere", res_s), ("central", res_c)):
        d = np.linalg.norm(res, axis=-1)
        out[name] = {"reprojection": _by_region(d, radial),
                     "heldout": {h: _by_region(v[name], v["radial"]) for h, v in heldout.items()}}
    out["central"].update(central.summary())
    rms_s = out["sphere"]["reprojection"]["all"]["rms_px"]
    rms_c = out["central"]["reprojection"]["all"]["rms_px"]
    both = rms_s is not None and rms_c is not None
    out["sphere_ahead"] = bool(both and rms_s < rms_c)
    out["rms_ratio"] = float(rms_c / rms_s) if both and rms_s > 0 else None
    out["views_compared"] = list(view_ids)
    out["views_total"] = int(n_total)
    out["rim_fraction"] = RIM_FRACTION
    out["off_plane_mm"] = float(off_plane_mm)
    return out


def flatten_metrics(metrics: dict, prefix: str = "central") -> dict:
    """{dotted name: float} of every number in :func:`metrics_dict`'s dict (booleans as 0/1).

    E.g. "central.sphere.reprojection.all.rms_px", "central.rms_ratio",
    "central.sphere_ahead". Lists (attempts, K, views) and strings are left out.
    """
    flat = {}

    def walk(node, name):
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, f"{name}.{key}")
        elif isinstance(node, bool):
            flat[name] = float(node)
        elif isinstance(node, (int, float)) and not isinstance(node, bool):
            flat[name] = float(node)

    walk(metrics, prefix)
    return flat




# --------------------------------------------------------------------------- inputs


def _detected_pixels(detections, board):
    """{view id: (N, 2) px, NaN where not detected}, in file order, from a Detections or
    the path of detections.json (or its folder)."""
    if not isinstance(detections, Detections):
        detections = load_detections(detections)
    if detections.board.n != board.n:
        raise ValueError(f"{detections.path or 'detections'}: board: {detections.board.n} corners, but the truth's "
                         f"board has {board.n}")
    return {v.id: (v.corners_px if v.found else np.full((board.n, 2), np.nan)) for v in detections.views}


def _sphere_model(sphere, camera):
    """(the calibrated Rig, {view id: Pose}) from a CalibrationResult or calib.json.

    The camera is ``camera`` unless the calibration refined the intrinsics."""
    if hasattr(sphere, "mirror") and hasattr(sphere, "poses"):
        if sphere.mirror is None:
            raise ValueError("sphere: the calibration has no mirror (it failed: "
                             f"{getattr(sphere, 'status', '?')})")
        poses = {str(i): p for i, p in sphere.poses}
        intr = getattr(sphere, "intrinsics", None)
        intr = intr if intr is not None and getattr(sphere, "refined_intrinsics", ()) else None
        mirror = sphere.mirror
    else:
        mirror, poses, intr = _read_calibration(sphere)
    if intr is not None:
        camera = Camera.from_intrinsics(np.asarray(intr, dtype=np.float64), camera.size)
    return Rig(camera, mirror), poses


def _read_calibration(source):
    """(mirror, {view id: Pose}, intrinsics or None) from a calib.json dict or path."""
    where = "calib" if isinstance(source, dict) else str(source)
    if isinstance(source, dict):
        data = source
    else:
        try:
            data = json.loads(Path(source).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{where}: cannot read the calibration: {exc}") from None
    try:
        mir = data["mirror"]
        mirror = SphericalMirror(mir["center"], mir["radius"])
        poses = {str(v["id"]): Pose(v["rvec"], v["tvec"]) for v in data["views"]}
    except KeyError as exc:
        raise ValueError(f"{where}: missing field {exc.args[0]!r}") from None
    except TypeError as exc:
        raise ValueError(f"{where}: malformed calibration: {exc}") from None
    intr = data.get("intrinsics")
    return mirror, poses, (intr.get("values") if isinstance(intr, dict) else intr)


def run_baseline(directory, calibration=None, *, center_px=None) -> BaselineEvaluation:
    """:func:`evaluate` on a detected set: DIR/truth.json, DIR/detections.json and the
    sphere calibration (a CalibrationResult, a calib.json dict or path; None reads
    DIR/calib.json)."""
    directory = Path(directory)
    calibration = directory / "calib.json" if calibration is None else calibration
    return evaluate(directory / TRUTH_FILE, directory / DETECTIONS_FILE, calibration, center_px=center_px)
