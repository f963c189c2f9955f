"""The convex spherical mirror: a ball of radius ``radius`` centred at ``center``.

Millimetres, in the camera frame (OpenCV: x right, y down, z forward, camera centre
at the origin). The camera centre must lie outside the ball, otherwise nothing the
camera sees is a reflection in a convex mirror.
"""

from __future__ import annotations

import math

import numpy as np

from spherecat.model.arrays import as_array, as_float64, as_number

#: Range of |center| and radius, mm. The projection squares lengths and multiplies
#: them by 1e40 (points beyond 1e20 |c| are directions, see
#: :mod:`spherecat.model.project`), so lengths beyond 1e100 mm would overflow float64
#: (1.8e308) and below 1e-100 mm their squares would lose precision to underflow.
MIN_LENGTH = 1e-100
MAX_LENGTH = 1e100

# Order of the mirror parameters in ``params`` and in every ``d_mirror`` Jacobian.
PARAMS = ("cx", "cy", "cz", "r")


class SphericalMirror:
    """A spherical mirror, immutable.

    Parameters
    ----------
    center : array-like (3,)
        Sphere centre in the camera frame, mm.
    radius : float
        Sphere radius, mm, > 0.

    Raises
    ------
    ValueError
        If ``center`` is not three finite numbers, ``radius`` is not a finite number
        > 0, the camera centre (the origin) lies inside or on the sphere
        (``|center| <= radius``), a length is outside [MIN_LENGTH, MAX_LENGTH], or a
        value is a boolean, text or complex (no silent coercion).
    """

    __slots__ = ("_center", "_radius")

    def __init__(self, center, radius):
        c = as_float64(center, "center", items=True)
        if c.shape != (3,):
            raise ValueError(f"center: expected 3 numbers (x, y, z) in mm, got shape {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError(f"center: must be finite, got {c.tolist()}")
        c = c.copy()
        r = as_number(radius, "radius")
        if not np.isfinite(r) or r <= 0.0:
            raise ValueError(f"radius: must be a finite number > 0 mm, got {r}")
        dist = math.hypot(*c.tolist())          # no overflow of |c|^2 for huge centres
        if dist <= r:
            raise ValueError(
                f"center, radius: the camera centre lies inside or on the mirror "
                f"(|center| = {dist:.6g} mm <= radius = {r:.6g} mm)"
            )
        if not (MIN_LENGTH <= r and dist <= MAX_LENGTH):
            raise ValueError(
                f"center, radius: |center| = {dist:.6g} mm and radius = {r:.6g} mm must lie "
                f"within [{MIN_LENGTH:g}, {MAX_LENGTH:g}] mm, where products of lengths "
                "stay within float64's range")
        c.setflags(write=False)
        object.__setattr__(self, "_center", c)
        object.__setattr__(self, "_radius", r)

    def __setattr__(self, name, value):
        raise AttributeError("SphericalMirror is immutable; build a new one")

    def __delattr__(self, name):
        raise AttributeError("SphericalMirror is immutable; build a new one")

    def __reduce__(self):
        return (SphericalMirror, (self._center, self._radius))

    @classmethod
    def from_params(cls, params) -> "SphericalMirror":
        """Build a mirror from ``(cx, cy, cz, r)``, the order of ``PARAMS``."""
        p = as_array(params, "params", 4)
        if p.shape != (4,):
            raise ValueError(f"params: expected 4 numbers (cx, cy, cz, r), got shape {p.shape}")
        return cls(p[:3], p[3])

    @property
    def center(self) -> np.ndarray:
        """Sphere centre, (3,) mm, read-only."""
        return self._center

    @property
    def radius(self) -> float:
        """Sphere radius, mm."""
        return self._radius

    @property
    def params(self) -> np.ndarray:
        """``(cx, cy, cz, r)``, (4,) mm; a fresh array."""
        return np.append(self._center, self._radius)

    def __eq__(self, other):
        if not isinstance(other, SphericalMirror):
            return NotImplemented
        return bool(np.array_equal(self._center, other._center) and self._radius == other._radius)

    def __hash__(self):
        return hash((tuple(self._center.tolist()), self._radius))

    def __repr__(self):
        cx, cy, cz = self._center.tolist()
        return f"SphericalMirror(center=({cx!r}, {cy!r}, {cz!r}), radius={self._radius!r})"
