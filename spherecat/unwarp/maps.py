"""Remap tables for panoramas and virtual perspective views of a calibrated rig.

A spherical mirror is not a central camera: the pixel where a direction is seen depends
on how far along it the scene is. Every map here is therefore the exact forward
projection (:meth:`spherecat.Rig.project`) of points on an assumed *depth surface*;
an image remapped with it is exact for a scene on that surface, and shows the
non-central parallax elsewhere.

The panorama frame (issue 14, to the letter)
--------------------------------------------
In the camera frame (mm, OpenCV axes) with the mirror centre ``c``:

- ``a = c / |c|``, the axis from the camera centre to the mirror centre;
- ``z_p = -a`` (back towards the camera); ``x_p`` = the camera's +x axis made
  orthogonal to ``a``, normalised; ``y_p = z_p x x_p``. (x_p, y_p, z_p) is right-handed.
- longitude of column j in [0, W): ``theta_j = -pi + (j + 0.5) 2 pi / W``; latitude of
  row i in [0, H): ``phi_i = hi - (i + 0.5) (hi - lo) / H`` (rad, phi > 0 towards the
  camera, so row 0 is the latitude nearest the camera);
- direction ``d = cos(phi) (cos(theta) x_p + sin(theta) y_p) + sin(phi) z_p``.

Seen from the mirror centre looking out with z_p up, theta grows towards the viewer's
left (forward x up = -y_p): the panorama is the mirror image of the scene, like the raw
image of the mirror.

Depth surfaces
--------------
``"sphere"``: ``P = c + D d`` (the sphere of radius D about the mirror centre);
``"cylinder"``: P on the cylinder of radius D about the axis through c along a, i.e.
``P = c + D d / |d_perp|`` with d_perp the part of d orthogonal to a (height
``D tan(phi)`` for a panorama row). ``D = inf`` is a direction at infinity: the point is
placed at :data:`FAR` |c| along d, where it is a direction to float64 precision (its
reflection point moves by about |c| r / |P| = 1e-20 r).

Maps
----
``(map_x, map_y)``, float32 (H, W), source-image pixels with centres at integers (what
``cv2.remap`` reads), and -1 in both where the point has no visible reflection or its
pixel lies outside the image (:meth:`Camera.in_image`). float32 rounds a pixel below
1280 by at most 6e-5 px.

numpy and the core model only (plus scipy's Rotation for the virtual view): computing
maps loads neither OpenCV nor Mitsuba.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
from scipy.spatial.transform import Rotation

from spherecat.model.rig import Rig

#: D = inf: a point at FAR |c| along the direction stands for the direction. Its
#: reflection point differs from the direction's by about |c| r / (FAR |c|) = 1e-20 r,
#: below float64 rounding; the squares the FP forms stay near 1e45 mm^2, far from
#: overflow (measured: the pixel of a point at 1e15 mm and at 1e100 mm agree to 1e-8 px).
FAR = 1e20
#: Map sizes above this many pixels are refused before anything is allocated: the
#: FP's float64 working set is about 150 bytes a pixel (2.5 GB at this size).
MAX_PIXELS = 1 << 24
SURFACES = ("sphere", "cylinder")
#: The invalid marker of a map: cv2.remap reads it as outside the source image.
INVALID = -1.0


def panorama_frame(rig: Rig) -> np.ndarray:
    """The panorama frame as rows (x_p, y_p, z_p), (3, 3), unit vectors in the camera frame.

    Raises ValueError when the mirror centre lies on the camera's x axis (x_p undefined).
    """
    axis = rig.mirror.center / np.linalg.norm(rig.mirror.center)
    x = np.array([1.0, 0.0, 0.0]) - axis[0] * axis
    norm = np.linalg.norm(x)
    if norm < 1e-9:
        raise ValueError("rig: mirror.center lies on the camera's x axis: the panorama frame's x_p is undefined")
    z = -axis
    x = x / norm
    return np.stack([x, np.cross(z, x), z])


def panorama_directions(size, latitude) -> np.ndarray:
    """Unit directions (H, W, 3) of the panorama's pixels in the panorama frame (see the module)."""
    (W, H), (lo, hi) = size, latitude
    theta = -math.pi + (np.arange(W) + 0.5) * (2.0 * math.pi / W)
    phi = hi - (np.arange(H) + 0.5) * ((hi - lo) / H)
    horizontal = np.cos(phi)[:, None]
    return np.stack(np.broadcast_arrays(horizontal * np.cos(theta), horizontal * np.sin(theta),
                                        np.sin(phi)[:, None]), axis=-1)


def view_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rotation (3, 3) from the virtual camera's frame to the panorama frame; angles in degrees.

    The virtual camera has OpenCV axes (x right, y down, z forward). Its optical axis is
    the panorama direction of longitude ``yaw`` and latitude ``pitch``; the image's up
    is the direction of growing latitude (towards the camera, z_p); ``roll`` then turns
    the camera about its optical axis, from its x axis towards its y axis (the scene
    turns the other way in the image). yaw = pitch = roll = 0 looks along x_p with z_p
    up, and the image's right is -y_p: a true pinhole view, not mirrored.
    """
    # Columns: the virtual camera's x, y, z at yaw = pitch = roll = 0 in (x_p, y_p, z_p).
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    turn = Rotation.from_euler("ZY", [yaw, -pitch], degrees=True)
    return (turn * Rotation.from_matrix(base) * Rotation.from_euler("z", roll, degrees=True)).as_matrix()


def view_directions(size, fov_deg: float, rotation: np.ndarray) -> np.ndarray:
    """Unit directions (H, W, 3), panorama frame, of a virtual pinhole's pixels.

    Pixel centres at integers, principal point at the image centre ((W-1)/2, (H-1)/2),
    square pixels, ``fov_deg`` the horizontal field of view between the outer pixel
    edges: f = W / (2 tan(fov/2)).
    """
    W, H = size
    f = W / (2.0 * math.tan(math.radians(fov_deg) / 2.0))
    u = (np.arange(W) - (W - 1) / 2.0) / f
    v = (np.arange(H) - (H - 1) / 2.0) / f
    rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], 1.0), axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return rays @ rotation.T


def surface_points(rig: Rig, directions: np.ndarray, depth: float, surface: str) -> np.ndarray:
    """Camera-frame points (..., 3), mm, on the depth surface along panorama-frame directions (..., 3).

    A direction along the axis never meets the cylinder: its point is NaN (no answer).
    """
    # einsum's loop: a stacked (H, W, 3) @ (3, 3) is several times slower.
    dirs = np.einsum("...i,ij->...j", directions, panorama_frame(rig))
    if math.isinf(depth):
        reach = FAR * float(np.linalg.norm(rig.mirror.center))
    else:
        reach = depth
    if surface == "sphere":
        scale = reach
    else:
        across = np.hypot(directions[..., 0], directions[..., 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(across > 0, reach / across, np.nan)[..., None]
    return rig.mirror.center + scale * dirs


def maps_for_points(rig: Rig, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap tables (map_x, map_y), float32, of camera-frame points (H, W, 3): the FP's
    pixels, -1 where a point has no visible reflection or its pixel is outside the image."""
    proj = rig.project(points)
    pixels = np.where(proj.in_image[..., None], proj.pixels, INVALID).astype(np.float32)
    return pixels[..., 0], pixels[..., 1]


def panorama_maps(rig: Rig, size=(2048, 512), depth: float = math.inf,
                  latitude=(-math.pi / 3.0, math.pi / 3.0), surface: str = "sphere"):
    """Remap tables (map_x, map_y), float32 (H, W), of a W x H panorama of ``rig``'s image.

    size: (W, H) panorama pixels. depth: D, mm, or inf for directions at infinity.
    latitude: (lo, hi), rad, lo < hi within [-pi/2, pi/2]. surface: "sphere" or
    "cylinder". Frame, parametrisation and surfaces: see the module. The default
    latitudes, +-60 degrees, span the paper rig's image from near the mirror's limb to
    near its vertex.
    """
    size = _size(size)
    lo, hi = (_number(f"latitude[{k}]", v) for k, v in enumerate(_pair("latitude", latitude)))
    if not -math.pi / 2 <= lo < hi <= math.pi / 2:
        raise ValueError(f"latitude: expected lo < hi within [-pi/2, pi/2] rad, got ({lo}, {hi})")
    points = surface_points(rig, panorama_directions(size, (lo, hi)), _depth(depth), _surface(surface))
    return maps_for_points(rig, points)


def perspective_maps(rig: Rig, size=(640, 480), fov_deg: float = 90.0, yaw: float = 0.0, pitch: float = 0.0,
                     roll: float = 0.0, depth: float = math.inf, surface: str = "sphere"):
    """Remap tables (map_x, map_y), float32 (H, W), of a virtual pinhole view at the mirror centre.

    size: (W, H) pixels. fov_deg: horizontal field of view, degrees, in (0, 180).
    yaw, pitch, roll: degrees, in the panorama frame (:func:`view_rotation`): the view
    looks along the panorama direction of longitude ``yaw`` and latitude ``pitch``.
    depth, surface: as for :func:`panorama_maps`; the pixel's ray from the mirror centre
    meets the depth surface at the point that is projected.
    """
    size = _size(size)
    fov = _number("fov_deg", fov_deg)
    if not 0.0 < fov < 180.0:
        raise ValueError(f"fov_deg: expected a field of view in (0, 180) degrees, got {fov}")
    rotation = view_rotation(_number("yaw", yaw), _number("pitch", pitch), _number("roll", roll))
    points = surface_points(rig, view_directions(size, fov, rotation), _depth(depth), _surface(surface))
    return maps_for_points(rig, points)


# ----------------------------------------------------------------------- arguments

def _number(name: str, value) -> float:
    """A finite real number (bool and text refused, not coerced)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


def _pair(name: str, value) -> tuple:
    try:
        first, second = value
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected two values, got {value!r}") from None
    return first, second


def _size(size) -> tuple[int, int]:
    W, H = _pair("size", size)
    for k, (name, v) in enumerate((("width", W), ("height", H))):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
            raise ValueError(f"size[{k}]: expected the {name} as a whole number of pixels >= 1, got {v!r}")
    if W * H > MAX_PIXELS:
        raise ValueError(f"size: {W} x {H} is more than {MAX_PIXELS} pixels (about 150 bytes each while computed)")
    return int(W), int(H)


def _depth(depth) -> float:
    if isinstance(depth, bool) or not isinstance(depth, numbers.Real) or not depth > 0 or math.isnan(depth):
        raise ValueError(f"depth: expected a distance > 0 mm or inf, got {depth!r}")
    return float(depth)


def _surface(surface) -> str:
    if surface not in SURFACES:
        raise ValueError(f"surface: expected one of {', '.join(SURFACES)}, got {surface!r}")
    return surface
