"""Render a scene's views with Mitsuba 3: photoreal chessboards reflected in the mirror.

``spherecat render SCENE --out DIR`` renders every view of a scene file into DIR
(layout in :mod:`spherecat.render.truth`): per view a camera-model PNG, the linear EXR and a
record; then the contact sheet and truth.json. A killed run restarted with the same
command keeps the views whose record matches (the cache key :func:`view_hash`) and
whose files are intact (recorded size and SHA-256, and they decode), and renders the
rest, one line saying why for each view it renders again. Every file is written
atomically.

World frame and units
---------------------
Millimetres, with the axes of the OpenCV camera frame (x right, y down, z forward) and
the origin moved to the mirror's centre: ``world = camera - mirror.center``. Single
precision then spends its digits near the sphere, where the reflection happens.

Geometry (exact to well under 0.005 px)
--------------------------------------
- The sensor (plugin ``spherecat_opencv``, llvm variants) maps a film sample at
  OpenCV pixel (u, v) to the ray of ``Camera.unproject``: full K (fx != fy, skew) and
  OpenCV distortion, undistorted by Newton's method in float64 inside the kernel.
  Mitsuba's pixel i covers [i, i + 1], so u = x_film - 0.5.
- The integrator (plugin ``spherecat_mirror``) intersects camera rays with the mirror in
  float64 and continues the reflected ray on the exact reflected line, starting a
  little along it (Mitsuba's spawn_ray offsets along the normal, which shifts the line);
  the mirror's reflectance (aluminium: Mitsuba's conductor 'Al', about 0.9; or ideal)
  weighs what Mitsuba's ``direct`` integrator returns along that line (the board lit by
  one emitter sample, or the environment: no caustic paths, so no fireflies).
- Box reconstruction filter and a multijitter sampler: a pixel is the area average of
  the scene, with stratified samples. The scene's spp is rendered as passes of counts
  that multijitter keeps and that render the same bit for bit on every run (17 =
  16 + 1; see :func:`sample_passes`): exactly spp samples, and reproducible renders
  (multijitter alone turns 17 into 20, whose sums vary by an ulp between runs).
- scalar_rgb (no usable LLVM) cannot run Python plugins at speed; it renders with the
  built-in ``perspective`` sensor and ``path`` integrator (max depth 3). That needs
  fx = fy, no skew and no distortion (otherwise the Python sensor is used, very slowly)
  and keeps Mitsuba's spawn offset, about 0.001 px in this frame.

Measured (tests/test_render.py and the scenes in scenes/): rays through the true corner
pixels, traced and reflected by Mitsuba, pass within 3e-4 mm of the 3D corners (1.3e-4
px); corners located in ideal 256-spp renders from the rendered edges agree with the
forward projection to 0.003-0.004 px RMS (sampling noise; the mean offset is < 3e-4 px).

Scene content
-------------
The board is a rectangle covering the checkers and the white border, with a two-sided
diffuse BSDF and a nearest-neighbour bitmap (square edges on texel edges). The square
touching the board's origin corner, board (x, y) in [-square, 0]^2, is black; white
reflects ``WHITE``, black ``BLACK``. Light: a gradient environment (ceiling bright, floor
dark, so the mirror shows a plausible room) and a point lamp on the segment from the board
centre to its reflection point (``LAMP_AT`` of the way), on the mirror side, as bright
as puts the board's brightest point at ``LAMP_IRRADIANCE``; it leaves a gentle gradient.
``render.board_emitter = true`` replaces all that by a board that emits the same
pattern (facing the mirror) in a black world: the exact geometry reference.

Direct views
------------
``[direct]`` views (``scene.direct_poses``) are the board seen by the camera itself, for
the intrinsics: ``direct_000.png``, ``.exr`` and ``.json``, kept, verified and keyed like
the mirror views (:func:`view_hash` with kind ``direct``). The mirror is left out unless
``direct.mirror`` is "present", and so is the environment: the board, lit by its lamp
(beside the camera), hangs in a dark room. Each is one full-frame pass at ``direct.spp``
(:func:`render_direct`), since the board fills much of the frame.

Speed
-----
Only the board's footprint is rendered per view: the box holding the board's mirror
image (its forward projection) and its direct image (where the camera sees the board
itself), plus ``render.margin_px``, as a film crop window. Outside it a view is the
scene without the board (mirror and environment), rendered once per run. Both are
rendered at the scene's spp, so a crop never changes what a pixel shows, only which
random numbers it gets. (It used to: a directly seen board was rendered at 4 spp
outside the crop and at the scene's spp inside, a noisy checker next to a smooth
one.)
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

import spherecat
from spherecat.cli import command
from spherecat.io import atomic
from spherecat.io.images import read_exr, read_png, write_exr, write_png
from spherecat.io.outputs import output_dir
from spherecat.render import llvm, truth
from spherecat.render.sensor import apply_sensor, view_rng

#: Largest sample count of one render pass (a Dr.Jit LLVM block is 16384 lanes).
MAX_PASS_SPP = 4096
#: The board's direct image is taken from its part at least this far in front of the
#: camera, mm (the part behind images nowhere; nearer, it images off the frame).
DIRECT_NEAR_MM = 1e-3
#: Diffuse reflectance of the white and black squares.
WHITE = 0.8
BLACK = 0.04
#: Environment radiance straight up (camera -y) and straight down (+y).
ENV_UP, ENV_DOWN = 0.5, 0.08
#: Largest lamp irradiance on the board (radiance units times pi): white peaks near 0.95.
LAMP_IRRADIANCE = 2.8
#: The lamp sits this far along the segment from the board centre to its reflection point.
LAMP_AT = 0.8
#: Mirror rays continue from this far along the reflected line, in mirror radii.
CONTINUE_AT = 0.01
#: Newton steps of the sensor's undistortion (quadratic convergence from the distorted
#: point; pixels that have not converged get no ray).
NEWTON_ITERATIONS = 12
#: Board outline samples per side for the footprint.
FOOTPRINT_SAMPLES = 64
_TEXELS_MAX = 64


# ---------------------------------------------------------------------------- results


@dataclass(frozen=True)
class ViewRender:
    """One rendered view: its index, id, wall time (s), crop (x, y, width, height) in
    pixels or None (no board in the image, or a direct view: full frame), whether it
    was kept from an earlier run, and its kind (truth.VIEW or truth.DIRECT)."""

    index: int
    id: str
    time_s: float
    crop: tuple[int, int, int, int] | None
    resumed: bool
    kind: str = truth.VIEW


@dataclass(frozen=True)
class RenderResult:
    """What :func:`render_scene` produced. Times in seconds: ``background_time_s`` for
    the board-free frame (0 when every view was kept), ``time_s`` for the whole call."""

    out_dir: Path
    variant: str
    views: tuple[ViewRender, ...]
    truth_file: Path
    contact_sheet: Path
    background_time_s: float
    time_s: float
    direct_views: tuple[ViewRender, ...] = ()


# ------------------------------------------------------------------- variant, plugins

_registered: set[str] = set()


def use_variant(requested: str = "auto") -> str:
    """Choose (see :func:`spherecat.render.llvm.choose_variant`), set and return the variant,
    registering spherecat's plugins for it."""
    variant = llvm.choose_variant(requested)
    # mitsuba is imported in functions only: the libLLVM must be chosen before it runs
    import mitsuba as mi

    mi.set_variant(variant)
    if variant not in _registered:
        _register_plugins()
        _registered.add(variant)
    return variant


def _register_plugins() -> None:
    import drjit as dr
    import mitsuba as mi

    class OpenCVSensor(mi.Sensor):
        """Rays of an OpenCV camera (K with skew, distortion k1 k2 p1 p2 k3).

        Properties: fx, fy, cx, cy, skew, k1, k2, p1, p2, k3 (pixels, OpenCV convention),
        fold_r2 (squared undistorted radius of the distortion fold: beyond it the model
        has no ray, as in Camera.unproject) and the centre ox, oy, oz (world, mm);
        directions are world = camera axes.
        """

        def __init__(self, props):
            super().__init__(props)
            names = ("fx", "fy", "cx", "cy", "skew", "k1", "k2", "p1", "p2", "k3")
            self.k = {n: float(props.get(n, 0.0)) for n in names}
            self.origin = [float(props.get(n)) for n in ("ox", "oy", "oz")]
            self.fold_r2 = float(props.get("fold_r2", 1e30))

        def _undistort(self, xd, yd):
            k = self.k
            x, y = mi.Float64(xd), mi.Float64(yd)
            for _ in range(NEWTON_ITERATIONS):
                x2, y2, xy = x * x, y * y, x * y
                r2 = x2 + y2
                radial = 1.0 + r2 * (k["k1"] + r2 * (k["k2"] + r2 * k["k3"]))
                slope = k["k1"] + r2 * (2.0 * k["k2"] + 3.0 * r2 * k["k3"])
                ex = x * radial + 2.0 * k["p1"] * xy + k["p2"] * (r2 + 2.0 * x2) - xd
                ey = y * radial + k["p1"] * (r2 + 2.0 * y2) + 2.0 * k["p2"] * xy - yd
                a = radial + 2.0 * slope * x2 + 2.0 * k["p1"] * y + 6.0 * k["p2"] * x
                b = 2.0 * slope * xy + 2.0 * k["p1"] * x + 2.0 * k["p2"] * y
                d = radial + 2.0 * slope * y2 + 6.0 * k["p1"] * y + 2.0 * k["p2"] * x
                det = a * d - b * b
                x, y = x - (d * ex - b * ey) / det, y - (a * ey - b * ex) / det
            ok = (det > 0) & (x * x + y * y < self.fold_r2) & (dr.abs(ex) < 1e-12) & (dr.abs(ey) < 1e-12)
            # beyond the distortion fold there is no ray: a finite dummy with weight 0
            return dr.select(ok, x, 0.0), dr.select(ok, y, 0.0), ok

        def sample_ray(self, time_, sample1, sample2, sample3, active=True):
            film = self.film()
            offset, size = film.crop_offset(), film.crop_size()
            k = self.k
            u = mi.Float64(sample2.x) * size[0] + (offset[0] - 0.5)
            v = mi.Float64(sample2.y) * size[1] + (offset[1] - 0.5)
            yd = (v - k["cy"]) / k["fy"]
            xd = (u - k["cx"] - k["skew"] * yd) / k["fx"]
            if any(k[n] != 0.0 for n in ("k1", "k2", "p1", "p2", "k3")):
                x, y, ok = self._undistort(xd, yd)
            else:
                x, y, ok = xd, yd, mi.Bool(True)
            direction = mi.Vector3f(dr.normalize(mi.Vector3d(x, y, 1.0)))
            wavelengths, weight = self.sample_wavelengths(dr.zeros(mi.SurfaceInteraction3f), sample1, active)
            ray = mi.Ray3f(mi.Point3f(*self.origin), direction, time_, wavelengths)
            return ray, dr.select(ok & active, weight, 0.0)

        def sample_ray_differential(self, time_, sample1, sample2, sample3, active=True):
            ray, weight = self.sample_ray(time_, sample1, sample2, sample3, active)
            return mi.RayDifferential3f(ray), weight

        def to_string(self):
            return f"OpenCVSensor[{self.k}, origin={self.origin}]"

    class MirrorIntegrator(mi.SamplingIntegrator):
        """Camera ray -> exact reflection on the sphere at the origin -> ``direct``.

        Properties: radius (mm) of the sphere centred at the world origin; shading, the
        child integrator (Mitsuba's direct, see :func:`scene_dict`) that shades what the
        reflected (or missed) ray sees: the emission it meets, plus direct light at the
        board from one emitter sample. The child comes from the scene dict, not from a
        ``mi.load_dict`` here: load_dict swaps Mitsuba's global file resolver and frees
        its copy on return, while the outer load instantiates other plugins in parallel;
        a conductor 'Al' reading its spectral file through the freed resolver failed
        with "basic_string::_M_create" (1 of 5 sweeps on 2 dask workers).
        """

        def __init__(self, props):
            super().__init__(props)
            self.radius = float(props.get("radius"))
            self.inner = props.get("shading")

        def sample(self, scene, sampler, ray, medium=None, active=True):
            si = scene.ray_intersect(mi.Ray3f(ray), active)
            bsdf = si.bsdf(ray)
            on_mirror = active & si.is_valid() & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Delta)
            _, weight = bsdf.sample(mi.BSDFContext(), si, sampler.next_1d(on_mirror),
                                    sampler.next_2d(on_mirror), on_mirror)
            o, d = mi.Vector3d(ray.o), mi.Vector3d(ray.d)
            b = dr.dot(o, d)
            t = -b - dr.sqrt(dr.maximum(b * b - (dr.dot(o, o) - self.radius * self.radius), 0.0))
            normal = (o + t * d) / self.radius
            reflected = d - 2.0 * dr.dot(d, normal) * normal
            start = o + t * d + reflected * (CONTINUE_AT * self.radius)
            next_ray = mi.Ray3f(dr.select(on_mirror, mi.Point3f(start), ray.o),
                                dr.select(on_mirror, mi.Vector3f(reflected), ray.d), ray.time, ray.wavelengths)
            radiance, valid, _ = self.inner.sample(scene, sampler, mi.RayDifferential3f(next_ray), medium, active)
            return dr.select(on_mirror, weight * radiance, radiance), valid, []

    mi.register_sensor("spherecat_opencv", lambda props: OpenCVSensor(props))
    mi.register_integrator("spherecat_mirror", lambda props: MirrorIntegrator(props))


def is_pinhole(camera) -> bool:
    """True when Mitsuba's perspective sensor reproduces ``camera`` exactly."""
    K = camera.K
    return bool(K[0, 0] == K[1, 1] and K[0, 1] == 0.0 and not np.any(camera.dist))


# -------------------------------------------------------------------------- footprint


def board_samples(board, n: int = FOOTPRINT_SAMPLES) -> np.ndarray:
    """(n*n, 3) board-frame points on a grid spanning the outline, edges included."""
    x0, y0 = board.outline[0, :2]
    x1, y1 = board.outline[2, :2]
    gx, gy = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=-1)


def _clip_in_front(polygon: np.ndarray, near: float) -> np.ndarray:
    """The part of a convex planar polygon (V, 3), camera frame, with z >= ``near``
    (Sutherland-Hodgman against one plane); (0, 3) when none of it is."""
    out = []
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0)):
        if a[2] >= near:
            out.append(a)
        if (a[2] >= near) != (b[2] >= near):
            out.append(a + (near - a[2]) / (b[2] - a[2]) * (b - a))
    return np.array(out).reshape(-1, 3)


def _frame_edge(camera) -> np.ndarray:
    """(M, 2) points every half pixel along the image's outer edge (u = -0.5 or
    W - 0.5, v = -0.5 or H - 0.5)."""
    w, h = camera.width, camera.height
    u = np.linspace(-0.5, w - 0.5, 2 * w + 1)
    v = np.linspace(-0.5, h - 0.5, 2 * h + 1)
    return np.concatenate([np.stack([u, np.full_like(u, e)], -1) for e in (-0.5, h - 0.5)]
                          + [np.stack([np.full_like(v, e), v], -1) for e in (-0.5, w - 0.5)])


def direct_pixels(camera, board, pose, n: int = 4 * FOOTPRINT_SAMPLES) -> np.ndarray:
    """(M, 2) in-image pixels whose bounding box holds the board's direct image (the
    camera looking at the board itself, not at its reflection) inside the frame.

    The in-frame part of that image is bounded by the images of the board's edges
    (outline, border included) and by the frame's edge, so its box is spanned by
    (a) the edges, clipped to z >= DIRECT_NEAR_MM, sampled ``n`` times each, kept
    where the lens images them one-to-one (``Camera.in_domain``) and inside the
    image, and (b) the points of the frame's edge whose rays meet the board. This
    assumes the frame lies inside the lens's fold (true of every scene in scenes/;
    beyond the fold the sensor has no rays, so no pixel there shows anything).
    Occlusion by the mirror is ignored: the box may be larger than the visible part,
    never smaller.
    """
    polygon = _clip_in_front(pose.transform(board.outline), DIRECT_NEAR_MM)
    s = np.linspace(0.0, 1.0, n, endpoint=False)[:, None, None]
    edges = (polygon + s * (np.roll(polygon, -1, axis=0) - polygon)).reshape(-1, 3)
    pixels = camera.project(edges[camera.in_domain(edges)]).pixels
    rim = _frame_edge(camera)
    back = camera.unproject(rim)
    d, valid = back.direction, back.valid
    normal, t = pose.R[:, 2], pose.tvec
    with np.errstate(divide="ignore", invalid="ignore"):
        hit = ((t @ normal) / (d @ normal))[:, None] * d
    local = (hit - t) @ pose.R
    lo, hi = board.outline.min(axis=0), board.outline.max(axis=0)
    with np.errstate(invalid="ignore"):
        meets = valid & (hit[:, 2] > 0) & np.all((local[:, :2] >= lo[:2]) & (local[:, :2] <= hi[:2]), axis=-1)
    pixels = np.concatenate([pixels[camera.in_image(pixels)], rim[meets]])
    return pixels


def board_footprint(rig, board, pose, margin_px: int) -> tuple[int, int, int, int] | None:
    """Crop window (x, y, width, height), whole pixels, holding every pixel where the
    board appears: its mirror image and its direct image.

    Mirror image: the board (border included) sampled on a grid and forward projected.
    Direct image: the bounding box of :func:`direct_pixels`. The bounding box of both,
    grown by ``margin_px`` and clipped to the image; None when the board appears
    nowhere. Outside this window a view is the scene without the board (see
    :func:`render_background`).
    """
    proj = rig.project(pose.transform(board_samples(board)))
    pixels = np.asarray(proj.pixels)[np.asarray(proj.valid, dtype=bool)]
    pixels = np.concatenate([pixels[np.all(np.isfinite(pixels), axis=-1)],
                             direct_pixels(rig.camera, board, pose)])
    width, height = rig.camera.width, rig.camera.height
    if pixels.size == 0:
        return None
    lo = np.floor(pixels.min(axis=0)).astype(int) - margin_px
    hi = np.ceil(pixels.max(axis=0)).astype(int) + margin_px
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [width - 1, height - 1])
    if np.any(hi < lo):
        return None
    return int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)


# ---------------------------------------------------------------------- scene content


def _texture_grid(board) -> tuple[int, int]:
    """(texels per square, border texels): square edges fall on texel edges, and a
    border that is not a multiple of 1/64 square is rounded to one."""
    for n in range(1, _TEXELS_MAX + 1):
        if abs(board.border * n - round(board.border * n)) < 1e-9:
            break
    return n, int(round(board.border * n))


def rendered_outline(board) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) board-frame extent of the rendered board, mm: the outline with
    the border as the texture has it (see :func:`board_texture`)."""
    n, b = _texture_grid(board)
    border = board.square * b / n
    s = board.square
    return -s - border, -s - border, board.cols * s + border, board.rows * s + border


def board_texture(board) -> np.ndarray:
    """(rows, cols) float32 reflectance map of the board, row 0 at board y = y0 of
    :func:`rendered_outline`, column 0 at its x0.

    Square (a, b) of the checker area is BLACK where ``board.is_dark(a, b)``
    (:class:`spherecat.scene.board.Board`), WHITE elsewhere; the border is WHITE.
    """
    n, b = _texture_grid(board)
    sq_x, sq_y = board.cols + 1, board.rows + 1
    iy, ix = np.mgrid[0:sq_y * n, 0:sq_x * n] // n
    checker = np.where(board.is_dark(ix - 1, iy - 1), BLACK, WHITE)
    tex = np.full((sq_y * n + 2 * b, sq_x * n + 2 * b), WHITE)
    tex[b:b + sq_y * n, b:b + sq_x * n] = checker
    return tex.astype(np.float32)


def _environment(height: int = 64, width: int = 128) -> np.ndarray:
    """Lat-long map for Mitsuba's envmap (row 0 looks along its local +y = world down)."""
    cos_down = np.cos((np.arange(height) + 0.5) / height * np.pi)
    radiance = 0.5 * (ENV_UP + ENV_DOWN) - 0.5 * (ENV_UP - ENV_DOWN) * cos_down
    return np.repeat(np.repeat(radiance[:, None, None], width, axis=1), 3, axis=2).astype(np.float32)


def _board_transform(board, pose, mirror_center: np.ndarray, facing: np.ndarray) -> np.ndarray:
    """4x4 rectangle local [-1, 1]^2 -> world, mm, with the rectangle's normal (the side
    an area emitter lights) facing the camera-frame point ``facing`` (the mirror's
    centre for a mirror view, the camera centre for a direct view)."""
    x0, y0, x1, y1 = rendered_outline(board)
    R, t = pose.R, np.asarray(pose.tvec, dtype=np.float64)
    centre_cam = R @ np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0]) + t
    face = 1.0 if np.dot(R[:, 2], facing - centre_cam) > 0 else -1.0
    local = np.diag([(x1 - x0) / 2, (y1 - y0) / 2, face, 1.0])
    local[:2, 3] = (x0 + x1) / 2, (y0 + y1) / 2
    to_cam = np.eye(4)
    to_cam[:3, :3], to_cam[:3, 3] = R, t - mirror_center
    return to_cam @ local


def _lamp(scene, pose, direct: bool = False) -> tuple[np.ndarray, float]:
    """World position and intensity of the lamp for one view: ``LAMP_AT`` of the way
    from the board centre to its reflection point (to the camera centre for a direct
    view, where the lamp stands beside the camera as it would for a calibration shot).

    The intensity puts the brightest lamp irradiance on the board at LAMP_IRRADIANCE,
    so that no view saturates near the lamp and none is left dim.
    """
    board, mirror = scene.board, scene.mirror
    centre = pose.transform(board.center)
    if direct:
        target = np.zeros(3)
    else:
        target = np.asarray(scene.rig.project(centre).reflection, dtype=np.float64)
        if not np.all(np.isfinite(target)):
            target = mirror.center + mirror.radius * (centre - mirror.center) / np.linalg.norm(centre - mirror.center)
    position = centre + LAMP_AT * (target - centre)
    points = pose.transform(board_samples(board, 9))
    to_lamp = position - points
    distance = np.linalg.norm(to_lamp, axis=-1)
    cosine = np.abs(to_lamp @ pose.R[:, 2]) / distance
    return position - mirror.center, LAMP_IRRADIANCE / float(np.max(cosine / distance**2))


def scene_dict(scene, pose, *, variant: str, spp: int, crop: tuple[int, int, int, int] | None = None,
               integrator: bool = True, direct: bool = False) -> dict:
    """The Mitsuba scene dictionary of one view (see the module docstring).

    ``crop`` is the film crop window (x, y, width, height) or None for the full frame.
    ``pose`` None leaves the board (and its lamp) out: the background of every view.
    With ``integrator=False`` the scene is only geometry and sensor, for ray queries.
    ``direct`` makes it a direct view: the board faces (and its lamp stands towards)
    the camera, and the mirror is left out unless ``scene.direct.mirror`` is "present".
    A direct view has no environment: the board is lit by its lamp alone, in a dark
    room. With both emitters, ``direct``'s one emitter sample picks the lamp or the
    environment at random, and that choice was nearly all of a view's noise (paper
    scene, pixel noise over the board: 78 DN at 1 spp, 5.5 at 16, 1.4 at 64, against
    0.29 DN of 8-bit quantisation); a point lamp alone is sampled exactly.
    """
    import mitsuba as mi

    cam, mirror, board = scene.camera, scene.mirror, scene.board
    settings = scene.render
    center = np.asarray(mirror.center, dtype=np.float64)
    film = {"type": "hdrfilm", "width": cam.width, "height": cam.height, "rfilter": {"type": "box"},
            "pixel_format": "luminance" if "_mono" in variant else "rgb", "component_format": "float32",
            "sample_border": False}
    if crop is not None:
        film.update(crop_offset_x=crop[0], crop_offset_y=crop[1], crop_width=crop[2], crop_height=crop[3])
    sampler = {"type": "multijitter", "sample_count": sample_passes(spp)[0]}
    llvm_variant = variant.startswith("llvm")
    K, dist = cam.K, cam.dist
    if llvm_variant or not is_pinhole(cam):
        sensor = {"type": "spherecat_opencv", "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                  "skew": K[0, 1], "k1": dist[0], "k2": dist[1], "p1": dist[2], "p2": dist[3], "k3": dist[4],
                  "fold_r2": min(cam.fold_radius**2, 1e30), "ox": -center[0], "oy": -center[1], "oz": -center[2]}
    else:
        # Mitsuba's camera frame is x left, y up: flip both against OpenCV's.
        to_world = np.diag([-1.0, -1.0, 1.0, 1.0])
        to_world[:3, 3] = -center
        sensor = {"type": "perspective", "fov_axis": "x",
                  "fov": math.degrees(2.0 * math.atan(cam.width / (2.0 * K[0, 0]))),
                  "principal_point_offset_x": 0.5 - (K[0, 2] + 0.5) / cam.width,
                  "principal_point_offset_y": 0.5 - (K[1, 2] + 0.5) / cam.height,
                  "near_clip": 1.0, "far_clip": 1e7, "to_world": mi.ScalarTransform4f(to_world.tolist())}
    sensor.update(film=film, sampler=sampler)

    mirror_bsdf = {"type": "conductor", "material": "Al" if settings.mirror == "aluminium" else "none"}
    out = {"type": "scene", "sensor": sensor}
    if not direct or scene.direct.mirror == "present":
        out["mirror"] = {"type": "sphere", "radius": float(mirror.radius), "bsdf": mirror_bsdf}
    if not settings.board_emitter and not direct:
        out["environment"] = {"type": "envmap", "bitmap": mi.Bitmap(_environment())}
    if pose is not None:
        texture = {"type": "bitmap", "bitmap": mi.Bitmap(board_texture(board)), "filter_type": "nearest",
                   "raw": True, "wrap_mode": "clamp"}
        board_shape = {"type": "rectangle",
                       "to_world": mi.ScalarTransform4f(
                           _board_transform(board, pose, center, np.zeros(3) if direct else center).tolist())}
        if settings.board_emitter:
            board_shape["bsdf"] = {"type": "diffuse", "reflectance": 0.0}
            board_shape["emitter"] = {"type": "area", "radiance": texture}
        else:
            board_shape["bsdf"] = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": texture}}
            lamp_position, intensity = _lamp(scene, pose, direct)
            out["lamp"] = {"type": "point", "position": lamp_position.tolist(),
                           "intensity": {"type": "rgb", "value": [intensity] * 3}}
        out["board"] = board_shape
    if integrator:
        if llvm_variant:
            out["integrator"] = {"type": "spherecat_mirror", "radius": float(mirror.radius),
                                 "shading": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0}}
        else:
            out["integrator"] = {"type": "path", "max_depth": 3}
    return out


# -------------------------------------------------------------------------- rendering


def _seed(scene, stream: int, part: int = 0) -> int:
    """Mitsuba's seed for one render pass: ``stream`` numbers the frames of a run
    (0 background, 2 i + 2 view i), ``part`` the pass (see :func:`sample_passes`)."""
    if part == 0:
        return (int(scene.seed) * 1_000_003 + int(stream)) % 2**31
    return int(np.random.SeedSequence([int(scene.seed), int(stream), int(part)]).generate_state(1)[0])


def _is_reproducible(count: int) -> bool:
    """True for a sample count that renders bit for bit the same on every run.

    Mitsuba's multijitter sampler lays ``n`` samples on a grid of ``floor(sqrt(n))``
    rows by ``ceil(n / rows)`` columns and takes that many (17 -> 20, 32 -> 35, 128 ->
    132). The LLVM backend runs a kernel in blocks of 16384 lanes on several threads,
    and a pixel's samples are consecutive lanes added into the pixel with atomic adds:
    when a pixel's samples straddle two blocks, two threads add their partial sums in
    either order, and the float32 result differs by an ulp from run to run (measured
    at spp 17: 2-9 pixels of a 164 x 175 crop; none with one thread). A count that is
    a power of two up to ``MAX_PASS_SPP`` and a full multijitter grid keeps every
    pixel inside one block: 1, 2, 4, 8, 16, 64, 256, 1024, 4096.
    """
    rows = math.isqrt(count)
    full_grid = rows * math.ceil(count / rows) == count
    return 0 < count <= MAX_PASS_SPP and count & (count - 1) == 0 and full_grid


def sample_passes(spp: int) -> tuple[int, ...]:
    """``spp`` split into reproducible sample counts (see :func:`_is_reproducible`),
    largest first: 17 -> (16, 1), 20 -> (16, 4), 256 -> (256,). Their sum is spp."""
    counts = [2**k for k in range(MAX_PASS_SPP.bit_length(), -1, -1) if _is_reproducible(2**k)]
    passes, left = [], int(spp)
    for count in counts:
        while left >= count:
            passes.append(count)
            left -= count
    return tuple(passes)


def _render(mi_scene, scene, spp: int, stream: int) -> np.ndarray:
    """(H, W, C) float32: the mean of :func:`sample_passes` renders of ``mi_scene``,
    weighted by their counts and summed in float64 in a fixed order, so that the
    result is the same bit for bit on every run. One pass (a reproducible spp) is
    Mitsuba's image exactly."""
    import mitsuba as mi

    total = None
    for part, count in enumerate(sample_passes(spp)):
        image = count * np.array(mi.render(mi_scene, spp=count, seed=_seed(scene, stream, part)), dtype=np.float64)
        total = image if total is None else total + image
    return (total / spp).astype(np.float32)


def render_background(scene, *, variant: str) -> np.ndarray:
    """(H, W, C) float32 linear frame without the board: the mirror and the environment
    (black for an emissive board), at the scene's spp. Outside a view's
    :func:`board_footprint` the board neither appears nor changes what a pixel sees
    (the lamp lights only the board; the mirror is a delta BSDF), so there this is the
    view's image, with the same sampling as inside the crop."""
    import mitsuba as mi

    spp = scene.render.spp
    return _render(mi.load_dict(scene_dict(scene, None, variant=variant, spp=spp)), scene, spp, 0)


def render_view(scene, index: int, *, variant: str,
                background: np.ndarray | None = None) -> tuple[np.ndarray, tuple[int, int, int, int] | None]:
    """Render view ``index``: (H, W, C) float32 linear image (C = 3 for RGB variants,
    1 for mono), and the crop window used.

    The board's footprint (:func:`board_footprint`) is rendered at the scene's spp and
    pasted into ``background`` (from :func:`render_background`); without one the whole
    frame is rendered with the board. Either way every pixel has the same scene and
    sampling: a crop changes only which random numbers a pixel gets. The result is
    the same bit for bit on every run, at any spp (see :func:`sample_passes`).
    """
    import mitsuba as mi

    spp = scene.render.spp
    pose = scene.poses[index]
    if background is None:
        full = mi.load_dict(scene_dict(scene, pose, variant=variant, spp=spp))
        return _render(full, scene, spp, 2 * index + 2), None
    crop = board_footprint(scene.rig, scene.board, pose, scene.render.margin_px)
    image = np.array(background, dtype=np.float32, copy=True)
    if crop is not None:
        part = mi.load_dict(scene_dict(scene, pose, variant=variant, spp=spp, crop=crop))
        x, y, w, h = crop
        image[y:y + h, x:x + w] = _render(part, scene, spp, 2 * index + 2)
    return image, crop


def render_direct(scene, index: int, *, variant: str) -> np.ndarray:
    """Render direct view ``index`` (``scene.direct_poses``): (H, W, C) float32 linear
    image of the whole frame at ``scene.direct.spp``, the board facing the camera (see
    :func:`scene_dict` with ``direct``). The board fills much of the frame, so it is
    not cropped; Mitsuba's random stream is 2 index + 1 (the odd streams, unused by the
    mirror views). Bit-reproducible as :func:`render_view`."""
    import mitsuba as mi

    spp = scene.direct.spp
    mi_scene = mi.load_dict(scene_dict(scene, scene.direct_poses[index], variant=variant, spp=spp, direct=True))
    return _render(mi_scene, scene, spp, 2 * index + 1)


#: Sensor-noise stream of direct view i: view index DIRECT_NOISE_STREAM + i, beyond
#: any mirror view's (at most MAX_VIEWS).
DIRECT_NOISE_STREAM = 2**32


#: The source files whose code decides a view's pixels (scene content, plugins,
#: sampling, the camera's sensor model); their bytes enter every view's cache key.
SOURCES = (Path(__file__), Path(__file__).with_name("sensor.py"))


def _source_digest() -> str:
    digest = hashlib.sha256()
    for path in SOURCES:
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _versions(variant: str) -> dict:
    """The versions of the code that renders: spherecat, Mitsuba, Dr.Jit, and the
    libLLVM that Dr.Jit compiles with (llvm variants)."""
    import drjit as dr
    import mitsuba as mi

    versions = {"spherecat": spherecat.__version__, "mitsuba": mi.__version__, "drjit": dr.__version__}
    if variant.startswith("llvm"):
        versions["llvm"] = list(dr.detail.llvm_version())
    return versions


def view_hash(scene, index: int, variant: str, kind: str = truth.VIEW) -> str:
    """The render cache key of view ``index``: a hash of everything that decides its
    pixels, so a finished view is kept exactly when rendering it again would give the
    same files.

    - the scene's fields: camera (K, distortion, size), mirror, board, the view's pose,
      seed and index, the ``[render]`` and ``[camera.sensor]`` settings;
    - what the model derives from them and the renderer takes as input: the crop
      window and the lamp (so a change in the model that moves them counts too);
    - the variant and the versions of spherecat, Mitsuba, Dr.Jit and libLLVM;
    - the bytes of the renderer's and the sensor model's source (:data:`SOURCES`).

    A direct view (``kind`` truth.DIRECT) is keyed on the same, with its own pose,
    ``[direct]``'s spp and mirror instead of ``render.spp``, no crop, and its lamp.
    """
    direct = kind == truth.DIRECT
    cam, mirror, board = scene.camera, scene.mirror, scene.board
    pose = scene.direct_poses[index] if direct else scene.poses[index]
    lamp = None if scene.render.board_emitter else _lamp(scene, pose, direct)
    content = {"kind": kind} if direct else {}
    content.update({
        "camera": [cam.K.tolist(), cam.dist.tolist(), cam.width, cam.height],
        "mirror": [mirror.center.tolist(), mirror.radius],
        "board": [board.cols, board.rows, board.square, board.border],
        "pose": [pose.rvec.tolist(), pose.tvec.tolist()], "seed": scene.seed, "index": index,
        "render": dataclasses.asdict(scene.render), "sensor": dataclasses.asdict(scene.sensor),
        "crop": None if direct else board_footprint(scene.rig, board, pose, scene.render.margin_px),
        "lamp": None if lamp is None else [lamp[0].tolist(), lamp[1]],
        "variant": variant, "versions": _versions(variant), "source": _source_digest(),
    })
    if direct:
        content["render"] = {k: v for k, v in content["render"].items() if k not in ("spp", "margin_px")}
        content["direct"] = {"spp": scene.direct.spp, "mirror": scene.direct.mirror}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


def _file_record(path: Path) -> dict:
    """What a view's record keeps of one of its files: size (bytes) and SHA-256."""
    data = path.read_bytes()
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _decodes(path: Path, shape: tuple[int, int]) -> bool:
    """True when the PNG or EXR at ``path`` decodes to an image of ``shape`` (H, W)."""
    try:
        image = read_exr(path) if path.suffix == ".exr" else read_png(path)
    except ValueError:
        return False
    return image.shape[:2] == shape


def _kept_record(out_dir: Path, index: int, digest: str, shape: tuple[int, int],
                 kind: str = truth.VIEW) -> tuple[dict | None, str | None]:
    """(record, None) when view ``index`` is finished and intact in ``out_dir``: its
    record matches ``digest`` and each of its files has the recorded size and
    SHA-256 and decodes to an image of ``shape``. Otherwise (None, why), where why is
    None when there is nothing of the view yet."""
    try:
        record = json.loads((out_dir / truth.record_name(index, kind)).read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None, None
    except (OSError, ValueError):
        return None, "its record is unreadable"
    if not isinstance(record, dict) or record.get("hash") != digest:
        return None, "its record is from other settings or other code"
    files = record.get("files")
    for name in (truth.image_name(index, kind), truth.exr_name(index, kind)):
        problem = _file_problem(out_dir / name, files.get(name) if isinstance(files, dict) else None, shape)
        if problem is not None:
            return None, f"{name} {problem}"
    return record, None


def _file_problem(path: Path, expected, shape: tuple[int, int]) -> str | None:
    """What is wrong with a view's file against its record entry ``expected``
    (:func:`_file_record`), or None when it has the recorded size and SHA-256 and
    decodes to an image of ``shape`` (H, W)."""
    if not isinstance(expected, dict):
        return "has no recorded size and hash"
    if not path.is_file():
        return "is missing"
    if path.stat().st_size != expected.get("bytes"):
        return f"has {path.stat().st_size} bytes, the record says {expected.get('bytes')}"
    if _file_record(path)["sha256"] != expected.get("sha256"):
        return "does not match the recorded SHA-256"
    if not _decodes(path, shape):
        return f"does not decode to a {shape[1]}x{shape[0]} image"
    return None


def contact_sheet(images: list[np.ndarray], labels: list[str], tile_width: int = 320) -> np.ndarray:
    """All views tiled in one 8-bit grey image, each labelled in its top-left corner."""
    if not images:
        return np.zeros((1, 1), np.uint8)
    h, w = images[0].shape[:2]
    tile_w = min(tile_width, w)
    tile_h = max(1, round(h * tile_w / w))
    cols = max(1, math.ceil(math.sqrt(len(images) * tile_h / tile_w)))
    rows = math.ceil(len(images) / cols)
    gap = 4
    sheet = np.full((rows * (tile_h + gap) + gap, cols * (tile_w + gap) + gap), 32, np.uint8)
    for k, (img, label) in enumerate(zip(images, labels)):
        grey = (img >> 8).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
        tile = cv2.resize(grey, (tile_w, tile_h), interpolation=cv2.INTER_AREA)
        cv2.putText(tile, label, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, 0, 3, cv2.LINE_AA)
        cv2.putText(tile, label, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, 255, 1, cv2.LINE_AA)
        r, c = divmod(k, cols)
        y, x = gap + r * (tile_h + gap), gap + c * (tile_w + gap)
        sheet[y:y + tile_h, x:x + tile_w] = tile
    return sheet


def _keep_or_render(scene, out_dir: Path, kind: str, i: int, variant: str, background, progress: bool) -> ViewRender:
    """View ``i`` of ``kind``: kept when its record matches its cache key and its files
    are intact (one line on stderr saying why when something of it was there but is
    not kept), rendered otherwise. ``background()`` gives the board-free frame of the
    mirror views (rendered once, on first call)."""
    vid, shape = truth.view_id(i, kind), (scene.camera.height, scene.camera.width)
    digest = view_hash(scene, i, variant, kind)
    record, why = _kept_record(out_dir, i, digest, shape, kind)
    if why is not None:
        tqdm.write(f"{vid}: rendering again: {why}", file=sys.stderr)
    if record is not None:
        if progress:
            tqdm.write(f"{vid}: kept from an earlier run", file=sys.stderr)
        crop = tuple(record["crop"]) if record.get("crop") else None
        return ViewRender(i, vid, float(record["time_s"]), crop, True, kind)
    direct = kind == truth.DIRECT
    frame = None if direct else background()
    t0 = time.perf_counter()
    if direct:
        image, crop, spp = render_direct(scene, i, variant=variant), None, scene.direct.spp
        noise = view_rng(scene.seed, DIRECT_NOISE_STREAM + i)
    else:
        image, crop = render_view(scene, i, variant=variant, background=frame)
        spp, noise = scene.render.spp, view_rng(scene.seed, i)
    dn = apply_sensor(image, scene.sensor, noise)
    files = {path.name: _file_record(path) for path in (write_exr(out_dir / truth.exr_name(i, kind), image),
                                                        write_png(out_dir / truth.image_name(i, kind), dn))}
    elapsed = time.perf_counter() - t0
    atomic.write_json(out_dir / truth.record_name(i, kind), {
        "id": vid, "hash": digest, "files": files, "time_s": elapsed, "crop": crop,
        "spp": spp, "passes": sample_passes(spp), "variant": variant})
    if progress:
        where = ("full frame" if direct else "no board in the image" if crop is None
                 else f"crop {crop[2]}x{crop[3]} at ({crop[0]}, {crop[1]})")
        tqdm.write(f"{vid}: {elapsed:.1f} s, {where}, {spp} spp", file=sys.stderr)
    return ViewRender(i, vid, elapsed, crop, False, kind)


def _selected(selection, n: int, what: str) -> list[int]:
    indices = list(range(n)) if selection is None else [int(i) for i in selection]
    for i in indices:
        if not 0 <= i < n:
            raise ValueError(f"{what}: index {i} is out of range for {n} {what.replace('_', ' ')}")
    return indices


def render_scene(scene, out_dir, progress: bool = True, views=None, direct_views=None) -> RenderResult:
    """Render ``scene``'s views and direct views into ``out_dir`` (created if needed),
    resuming.

    ``views`` and ``direct_views`` select indices (default: all); truth.json and the
    contact sheet then cover the selected ones. A view whose record matches its cache
    key (:func:`view_hash`) and whose PNG and EXR are intact is kept; any other view is
    rendered, with one line on stderr saying why when something of it was there
    (progress or not). Temporary files left by a killed run are removed. With
    ``progress``, a tqdm bar and one line per view (time, crop) go to stderr. One run
    per folder at a time.
    """
    start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = ([(truth.VIEW, i) for i in _selected(views, len(scene.poses), "views")]
            + [(truth.DIRECT, i) for i in _selected(direct_views, len(scene.direct_poses), "direct_views")])
    variant = use_variant(scene.render.variant)
    # temporary files of a killed run (see spherecat.io.atomic); one run per folder at a time
    for pattern in (".view_*.tmp", ".direct_*.tmp", f".{truth.TRUTH_FILE}.*.tmp", f".{truth.CONTACT_SHEET}.*.tmp"):
        for stale in out_dir.glob(pattern):
            stale.unlink(missing_ok=True)

    frame: dict[str, object] = {}

    def background() -> np.ndarray:
        if "image" not in frame:
            t0 = time.perf_counter()
            frame["image"] = render_background(scene, variant=variant)
            frame["time"] = time.perf_counter() - t0
            if progress:
                tqdm.write(f"background (the scene without the board): {frame['time']:.1f} s, "
                           f"{scene.render.spp} spp", file=sys.stderr)
        return frame["image"]

    bar = tqdm(jobs, desc=f"render {scene.name}", unit="view", disable=not progress, file=sys.stderr)
    done = [_keep_or_render(scene, out_dir, kind, i, variant, background, progress) for kind, i in bar]
    bar.close()

    images = [read_png(out_dir / truth.image_name(v.index, v.kind)) for v in done]
    sheet_path = write_png(out_dir / truth.CONTACT_SHEET, contact_sheet(images, [v.id for v in done]))
    mirror_views = [v for v in done if v.kind == truth.VIEW]
    direct = [v for v in done if v.kind == truth.DIRECT]
    view_truths = [dataclasses.replace(truth.view_truth(scene.rig, scene.board, scene.poses[v.index], v.index),
                                       render_time_s=v.time_s) for v in mirror_views]
    hiding = scene.mirror if scene.direct.mirror == "present" else None
    direct_truths = [dataclasses.replace(truth.direct_truth(scene.camera, scene.board, scene.direct_poses[v.index],
                                                            v.index, hiding), render_time_s=v.time_s) for v in direct]
    truth_path = truth.write_truth(out_dir, scene, view_truths, variant=variant, direct_views=direct_truths)
    total = time.perf_counter() - start
    if progress:
        print(f"rendered {len(mirror_views)} views and {len(direct)} direct views of {scene.name} into {out_dir}"
              f" in {total:.1f} s ({variant})", file=sys.stderr)
    return RenderResult(out_dir, variant, tuple(mirror_views), truth_path, sheet_path, float(frame.get("time", 0.0)),
                        total, tuple(direct))


# -------------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``spherecat render``."""
    parser.add_argument("scene", metavar="SCENE", help="scene file (TOML), e.g. scenes/paper.toml")
    parser.add_argument("--out", metavar="DIR", required=True, help="output folder (created; resumed if it exists)")
    parser.add_argument("--spp", type=int, default=None, help="samples per pixel (overrides render.spp)")
    parser.add_argument("--variant", default=None,
                        help='Mitsuba variant (overrides render.variant; "auto" picks llvm_ad_rgb when it can)')
    parser.add_argument("--views", type=int, nargs="+", default=None, metavar="I",
                        help="render only these mirror views (and no direct views)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar or per-view lines")


@command("render")
def run(args: argparse.Namespace) -> int:
    """``spherecat render``: 0 on success, 2 for a bad scene, argument or output folder
    (nothing rendered)."""
    from spherecat.scene.scenefile import load_scene

    overrides = {}
    if args.spp is not None:
        overrides["render.spp"] = args.spp
    if args.variant is not None:
        overrides["render.variant"] = args.variant
    scene = load_scene(args.scene, overrides=overrides)
    if args.views is not None:
        bad = [i for i in args.views if not 0 <= i < len(scene.poses)]
        if bad:
            raise ValueError(f"--views: {bad[0]} is not a view of {args.scene} (0..{len(scene.poses) - 1})")
    names = (truth.image_name, truth.exr_name, truth.record_name)
    per_view = [name(i, kind) for kind, n in ((truth.VIEW, len(scene.poses)), (truth.DIRECT, len(scene.direct_poses)))
                for i in range(n) for name in names]
    output_dir(args.out, files=[truth.TRUTH_FILE, truth.CONTACT_SHEET, *per_view], inputs=[args.scene])
    try:
        use_variant(scene.render.variant)
    except ImportError as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"{args.scene}: render.variant: cannot use {scene.render.variant!r}: {reason}") from None
    render_scene(scene, args.out, progress=not args.quiet, views=args.views,
                 direct_views=None if args.views is None else [])
    return 0
