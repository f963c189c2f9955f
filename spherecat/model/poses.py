"""Rigid poses, the one pose toolkit (like mrcal's poseutils), built on scipy's Rotation only.

A :class:`Pose` maps board (or any source-frame) coordinates to camera coordinates,
``X = R P + t``, with ``R`` given as a Rodrigues vector ``rvec`` (rad) and ``t`` as
``tvec`` (mm), OpenCV's convention. The functions broadcast like numpy: rotation
vectors (..., 3), matrices (..., 3, 3), points (..., 3); Jacobians are (..., out, in).

- :func:`matrix`, :func:`rotvec`: Rodrigues vector <-> rotation matrix;
- :func:`transform`: ``R P + t`` and, on request, its Jacobian w.r.t. ``(rvec, tvec)``;
- :func:`compose`, :func:`invert`: pose algebra;
- :func:`rotation_error`: the angle of ``R_a R_b^T``;
- :func:`pose_from_rays`: a board pose from the rays its corners lie on (non-central).

This is the only module of :mod:`spherecat.model` that imports SciPy; the core model
(camera, mirror, project, backproject, rig) stays numpy-only and does not import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

#: Below this rotation angle (rad) the Jacobian's coefficients use their Taylor series:
#: (1 - cos t) / t^2 and (t - sin t) / t^3 to O(t^4), whose truncation error there is
#: below 1e-25; the closed forms divide by t^2 and t^3, which are 0 at t = 0.
_SERIES_ANGLE = 1e-4


def matrix(rvec: Any) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of Rodrigues vectors (..., 3), rad."""
    rvec = np.array(rvec, dtype=np.float64)  # a writable copy: scipy refuses read-only buffers
    flat = Rotation.from_rotvec(rvec.reshape(-1, 3)).as_matrix()
    return flat.reshape(rvec.shape[:-1] + (3, 3))


def rotvec(R: Any) -> np.ndarray:
    """Rodrigues vectors (..., 3), rad, of rotation matrices (..., 3, 3) (the nearest
    rotation when ``R`` is not exactly orthonormal, as scipy's ``from_matrix`` does)."""
    R = np.array(R, dtype=np.float64)
    flat = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
    return flat.reshape(R.shape[:-2] + (3,))


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]_x (..., 3, 3), so that [v]_x w = v x w."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def _left_jacobian(rvec: np.ndarray) -> np.ndarray:
    """SO(3)'s left Jacobian J_l(r) (..., 3, 3): d(R(r) P)/dr = -[R(r) P]_x J_l(r).

    J_l = I + (1 - cos t)/t^2 [r]_x + (t - sin t)/t^3 [r]_x^2, t = |r|; 1 - cos t is
    evaluated as 2 sin^2(t/2) (no cancellation), and small angles use the series.
    """
    t = np.linalg.norm(rvec, axis=-1)
    small = t < _SERIES_ANGLE
    ts = np.where(small, 1.0, t)
    t2 = t * t
    a = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * np.sin(ts / 2) ** 2 / ts**2)
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (ts - np.sin(ts)) / ts**3)
    K = _skew(rvec)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def transform(rvec: Any, tvec: Any, points: Any, jacobian: bool = False):
    """``R(rvec) P + tvec`` for points (..., 3), mm, and optionally its Jacobian.

    rvec, tvec: (3,) or broadcasting (..., 3): Rodrigues vector (rad), translation (mm).
    Returns the transformed points (..., 3), or with ``jacobian=True`` the pair
    (points, d points / d(rvec, tvec) (..., 3, 6)). The rotation block is
    ``-[R P]_x J_l(rvec)`` (:func:`_left_jacobian`), exact for every angle.
    """
    rvec = np.asarray(rvec, dtype=np.float64)
    tvec = np.asarray(tvec, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    R = matrix(rvec)
    rotated = points @ R.T if R.ndim == 2 else np.einsum("...ij,...j->...i", R, points)
    out = rotated + tvec
    if not jacobian:
        return out
    d_rot = -_skew(rotated) @ _left_jacobian(rvec)
    jac = np.concatenate([d_rot, np.broadcast_to(np.eye(3), d_rot.shape)], axis=-1)
    return out, jac


def rotation_error(R_a: Any, R_b: Any) -> np.ndarray:
    """The angle (rad, in [0, pi]) of the rotation ``R_a R_b^T`` between (..., 3, 3) matrices."""
    R_a, R_b = np.broadcast_arrays(np.asarray(R_a, dtype=np.float64), np.asarray(R_b, dtype=np.float64))
    rel = np.array(R_a @ np.swapaxes(R_b, -1, -2))
    return Rotation.from_matrix(rel.reshape(-1, 3, 3)).magnitude().reshape(rel.shape[:-2])


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid pose: Rodrigues ``rvec`` (rad) and ``tvec`` (mm), source -> camera
    (for a board pose, board -> camera: ``X_cam = R P_board + t``).

    Raises ValueError naming the argument when either is not 3 finite numbers.
    """

    rvec: np.ndarray
    tvec: np.ndarray

    def __post_init__(self) -> None:
        for name in ("rvec", "tvec"):
            value = np.array(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise ValueError(f"{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def from_matrix(cls, R: Any, t: Any) -> Pose:
        """The pose with rotation matrix ``R`` (3, 3) and translation ``t`` (3,), mm."""
        R = np.asarray(R, dtype=np.float64)
        if R.shape != (3, 3):
            raise ValueError(f"R: expected shape (3, 3), got {R.shape}")
        return cls(rotvec(R), t)

    @cached_property
    def R(self) -> np.ndarray:
        """(3, 3) rotation matrix, source -> camera."""
        R = matrix(self.rvec)
        R.setflags(write=False)
        return R

    def transform(self, points: Any, jacobian: bool = False):
        """Source-frame points (..., 3) -> camera-frame points (..., 3), mm; with
        ``jacobian=True`` also d points / d(rvec, tvec) (..., 3, 6), see :func:`transform`."""
        points = np.asarray(points, dtype=np.float64)
        if points.ndim == 0 or points.shape[-1] != 3:
            raise ValueError(f"points: expected shape (..., 3), got {points.shape}")
        if jacobian:
            return transform(self.rvec, self.tvec, points, jacobian=True)
        return points @ self.R.T + self.tvec

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Pose):
            return NotImplemented
        return bool(np.array_equal(self.rvec, other.rvec) and np.array_equal(self.tvec, other.tvec))

    def __hash__(self) -> int:
        return hash((self.rvec.tobytes(), self.tvec.tobytes()))

    def __repr__(self) -> str:
        return f"Pose(rvec={self.rvec.tolist()}, tvec={self.tvec.tolist()})"


def compose(a: Pose, b: Pose) -> Pose:
    """The pose ``a o b``: first ``b``, then ``a`` (``X = R_a (R_b P + t_b) + t_a``)."""
    return Pose.from_matrix(a.R @ b.R, a.R @ b.tvec + a.tvec)


def invert(pose: Pose) -> Pose:
    """The inverse pose, camera -> source: ``P = R^T (X - t)``."""
    return Pose(-pose.rvec, -(pose.R.T @ pose.tvec))


def pose_from_rays(points: Any, origins: Any, directions: Any) -> Pose | None:
    """The pose that puts planar source points (N, 3) (z = 0) on rays (N, 3) + (N, 3).

    Rays: ``origins`` (mm) and unit ``directions``; a central camera has all origins at
    its centre, a non-central one (the mirror) on a small patch. A point
    ``P = (X, Y, 0)`` lies on its ray when ``(I - d d^T)(r1 X + r2 Y + t - o) = 0``,
    linear in the 9 unknowns ``(r1, r2, t)``. The rays of one view nearly meet in a
    point, so that system's inhomogeneous part is weak: the origin moves to the point
    ``v`` closest to all rays, the remaining offsets ``o - v`` are dropped, the
    homogeneous system is solved by SVD, its scale and sign fixed by
    ``|r1| = |r2| = 1`` and "the points lie ahead along their rays", and the nearest
    rotation taken. ``t`` is then re-solved from the full non-central equation, which
    is linear and well conditioned in ``t`` alone. Needs >= 4 points not on a line;
    a linear start, to be refined. None for fewer than 4 points, non-finite rays, or
    rays that give no finite pose.
    """
    P = np.asarray(points, dtype=np.float64)
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    if P.shape[0] < 4 or not (np.isfinite(origins).all() and np.isfinite(directions).all()):
        return None
    proj = np.eye(3) - directions[:, :, None] * directions[:, None, :]  # (n, 3, 3)
    # Point closest to all rays: sum_k A_k v = sum_k A_k o_k.
    v = np.linalg.lstsq(proj.sum(axis=0), np.einsum("nab,nb->a", proj, origins), rcond=None)[0]
    blocks = np.concatenate([proj * P[:, 0, None, None], proj * P[:, 1, None, None], proj], axis=2)
    h = np.linalg.svd(blocks.reshape(-1, 9), full_matrices=False)[2][-1]
    h *= 2.0 / (np.linalg.norm(h[:3]) + np.linalg.norm(h[3:6]))
    X = np.outer(P[:, 0], h[:3]) + np.outer(P[:, 1], h[3:6]) + h[6:]
    if np.einsum("na,na->", directions, X - (origins - v)) < 0:
        h = -h
    r1, r2 = h[:3], h[3:6]
    frame = np.column_stack([r1, r2, np.cross(r1, r2)])
    if not np.isfinite(frame).all():
        return None
    rot = Rotation.from_matrix(frame)
    R = rot.as_matrix()
    rhs = np.einsum("nab,nb->a", proj, origins - P @ R.T)
    t = np.linalg.lstsq(proj.sum(axis=0), rhs, rcond=None)[0]
    return Pose(rot.as_rotvec(), t) if np.isfinite(t).all() else None
