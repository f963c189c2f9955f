"""Pinhole camera with OpenCV's 5-term lens distortion.

Model
-----
A point ``P = (X, Y, Z)`` in the camera frame (OpenCV: x right, y down, z forward,
millimetres, camera centre at the origin) maps to a pixel ``(u, v)`` exactly as
``cv2.projectPoints`` with ``rvec = tvec = 0`` does, plus a skew term::

    x, y = X / Z, Y / Z                                  normalised coordinates
    r2   = x**2 + y**2
    xd   = x (1 + k1 r2 + k2 r2**2 + k3 r2**3) + 2 p1 x y + p2 (r2 + 2 x**2)
    yd   = y (1 + k1 r2 + k2 r2**2 + k3 r2**3) + p1 (r2 + 2 y**2) + 2 p2 x y
    u    = fx xd + skew yd + cx
    v    = fy yd + cy

``K = [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` (pixels). Pixel centres sit at integer
coordinates, so the image covers ``-0.5 <= u <= W - 0.5``, ``-0.5 <= v <= H - 0.5``.
``cv2.projectPoints`` itself ignores ``K[0, 1]``; here skew is honoured, as in
``cv2.omnidir``. The intrinsics vector is ordered as :data:`INTRINSICS`.

Shapes
------
Points are ``(..., 3)``, pixels ``(..., 2)``, directions ``(..., 3)``; leading
dimensions broadcast through. Jacobians are ``(..., out, in)``. Results are float64.

Failure modes (never exceptions, never silent numbers)
-----------------------------------------------------
- :meth:`Camera.project`: a point with ``Z <= 0`` or a non-finite coordinate gives a NaN
  pixel (and NaN Jacobians). Points in front of the camera project as OpenCV does, even
  beyond the fold of the distortion polynomial, where the map is no longer one-to-one;
  :meth:`Camera.in_domain` tells which points are imaged one-to-one.
- :meth:`Camera.unproject`: inverts the distortion by Newton's method on the 2x2 map
  ``(x, y) -> (xd, yd)``. Only the preimage on the lens's physical branch is returned:
  the one inside the radial fold, ``r < r_fold`` (:attr:`Camera.fold_radius`, the first
  radius at which ``d(r (1 + k1 r2 + k2 r2**2 + k3 r2**3)) / dr`` vanishes), where the
  2x2 Jacobian of the map has a positive determinant. A pixel is invalid (``valid``
  False, direction and Jacobians NaN) when it is non-finite, when it has no such
  preimage (it lies beyond the image of the fold, or where the map folds over), or when
  Newton's method does not reach the residual tolerance within :data:`MAX_ITERATIONS`.
  Valid pixels satisfy the distortion equation to 4 float64 roundings of its terms
  (16 where Newton stalls on the rounding floor): about 1e-12 px at f = 1000 px for an
  ordinary lens. Without distortion the inverse is closed-form.
  Unprojection does not test the image bounds; use :meth:`Camera.in_image`.
"""

import numpy as np

INTRINSICS = ("fx", "fy", "cx", "cy", "skew", "k1", "k2", "p1", "p2", "k3")

#: Newton iterations before a pixel is declared not converged.
MAX_ITERATIONS = 30
#: Step halvings that keep a Newton iterate inside the physical branch.
MAX_HALVINGS = 12
#: Points per internal block (keeps the working set in cache).
_BLOCK = 16384
_EPS = np.finfo(np.float64).eps


def _as_points(value, name, last):
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != last:
        raise ValueError(f"{name}: expected shape (..., {last}), got {arr.shape}")
    return arr


def _radial_fold(k1, k2, k3):
    """Smallest r2 > 0 where d(r R(r2))/dr = 1 + 3 k1 r2 + 5 k2 r2^2 + 7 k3 r2^3 vanishes.

    Solved for w = 1/r2, a monic cubic, so that a negligible k3 does not wreck the
    companion matrix. Nearly real roots count as real: a fold that only just fails to
    touch zero is treated as one, which errs on the safe side.
    """
    roots = np.roots([1.0, 3.0 * k1, 5.0 * k2, 7.0 * k3])
    w = roots[np.abs(roots.imag) <= 1e-6 * np.abs(roots)].real
    w = w[w > 0]
    return 1.0 / float(w.max()) if w.size else np.inf


class Camera:
    """A pinhole camera with intrinsics ``K``, OpenCV distortion and an image size.

    Parameters
    ----------
    K : array_like, (3, 3)
        ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]`` in pixels; ``fx, fy > 0``.
    dist : array_like of 4 or 5 numbers, or None
        OpenCV ``(k1, k2, p1, p2[, k3])``; None means no distortion. OpenCV's 8, 12
        and 14-term models are not supported.
    size : (int, int)
        ``(width, height)`` in pixels.

    Instances are immutable; the arrays they return are read-only.
    """

    __slots__ = ("_K", "_dist", "_size", "_intrinsics", "_coef", "_distorted", "_reach",
                 "_fold_r2")

    def __init__(self, K, dist=None, size=None):
        K = np.array(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K: expected a 3x3 matrix, got shape {K.shape}")
        if not np.all(np.isfinite(K)):
            raise ValueError("K: entries must be finite")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"K: fx and fy must be positive, got {K[0, 0]!r}, {K[1, 1]!r}")
        if K[1, 0] != 0 or np.any(K[2] != (0.0, 0.0, 1.0)):
            raise ValueError("K: must have the form [[fx, skew, cx], [0, fy, cy], [0, 0, 1]]")

        if dist is None:
            d = np.zeros(5)
        else:
            d = np.array(dist, dtype=np.float64)
            if d.ndim > 2 or (d.ndim == 2 and 1 not in d.shape):
                raise ValueError(f"dist: expected a vector, got shape {d.shape}")
            d = d.ravel()
            if d.size in (8, 12, 14):
                raise ValueError(
                    f"dist: {d.size} terms is OpenCV's rational/thin-prism/tilted model, "
                    "which is not supported; give (k1, k2, p1, p2, k3)")
            if d.size not in (4, 5):
                raise ValueError(f"dist: expected (k1, k2, p1, p2[, k3]), got {d.size} values")
            if not np.all(np.isfinite(d)):
                raise ValueError("dist: entries must be finite")
            d = np.concatenate([d, np.zeros(5 - d.size)])

        if size is None:
            raise ValueError("size: required, (width, height) in pixels")
        try:
            width, height = size
        except (TypeError, ValueError):
            raise ValueError(f"size: expected (width, height), got {size!r}") from None
        for value in (width, height):
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) \
                    or value <= 0:
                raise ValueError(f"size: expected two positive integers, got {size!r}")

        K.setflags(write=False)
        d.setflags(write=False)
        intrinsics = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1], *d])
        intrinsics.setflags(write=False)
        self._K = K
        self._dist = d
        self._size = (int(width), int(height))
        self._intrinsics = intrinsics
        self._coef = _coefficients(d)
        self._distorted = bool(np.any(d != 0))
        fold_r2 = _radial_fold(d[0], d[1], d[4])
        # On the branch r < r_fold, |D(x, y)| <= r_fold R(r_fold^2) + 3 (|p1| + |p2|) r_fold^2:
        # r R(r^2) increases there, and the tangential vector has norm <= 3 (|p1| + |p2|) r^2.
        self._reach = np.inf if fold_r2 == np.inf else float(
            fold_r2 ** 0.5 * (1.0 + fold_r2 * (d[0] + fold_r2 * (d[1] + fold_r2 * d[4])))
            + 3.0 * (abs(d[2]) + abs(d[3])) * fold_r2)
        self._fold_r2 = fold_r2

    @classmethod
    def from_intrinsics(cls, intrinsics, size):
        """Build a camera from the (10,) vector ordered as :data:`INTRINSICS`."""
        vec = np.asarray(intrinsics, dtype=np.float64)
        if vec.shape != (len(INTRINSICS),):
            raise ValueError(f"intrinsics: expected shape (10,), got {vec.shape}")
        fx, fy, cx, cy, skew = vec[:5]
        K = [[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
        return cls(K, vec[5:], size)

    def __reduce__(self):
        return (Camera, (self._K, self._dist, self._size))

    def __setattr__(self, name, value):
        if hasattr(self, "_fold_r2"):
            raise AttributeError("Camera is immutable")
        object.__setattr__(self, name, value)

    K = property(lambda self: self._K, doc="(3, 3) intrinsic matrix, pixels.")
    dist = property(lambda self: self._dist, doc="(5,) distortion (k1, k2, p1, p2, k3).")
    size = property(lambda self: self._size, doc="(width, height) in pixels.")
    width = property(lambda self: self._size[0], doc="Image width, pixels.")
    height = property(lambda self: self._size[1], doc="Image height, pixels.")
    intrinsics = property(lambda self: self._intrinsics,
                          doc="(10,) intrinsics in the order of INTRINSICS.")
    fold_radius = property(lambda self: float(np.sqrt(self._fold_r2)),
                           doc="Normalised radius of the radial fold (inf if none).")

    def __repr__(self):
        fx, fy, cx, cy, skew = self._intrinsics[:5]
        text = f"Camera(fx={fx:.10g}, fy={fy:.10g}, cx={cx:.10g}, cy={cy:.10g}"
        if skew:
            text += f", skew={skew:.10g}"
        if self._distorted:
            text += ", dist=(" + ", ".join(f"{v:.6g}" for v in self._dist) + ")"
        return text + f", size={self._size})"

    def __eq__(self, other):
        if not isinstance(other, Camera):
            return NotImplemented
        return self._size == other._size and np.array_equal(self._intrinsics, other._intrinsics)

    def __hash__(self):
        return hash((self._size, (self._intrinsics + 0.0).tobytes()))  # -0.0 == 0.0

    # ------------------------------------------------------------------ projection

    def project(self, points_cam, jacobian=False):
        """Project camera-frame points to pixels.

        Parameters
        ----------
        points_cam : array_like, (..., 3)
            Points in the camera frame, mm (any unit works: only ratios matter).
        jacobian : bool
            Also return the analytic derivatives.

        Returns
        -------
        pixels : (..., 2)
            NaN where ``Z <= 0`` or the point is not finite.
        d_points : (..., 2, 3)
            d pixels / d points (only with ``jacobian=True``).
        d_intrinsics : (..., 2, 10)
            d pixels / d intrinsics, columns ordered as :data:`INTRINSICS`.
        """
        pts = _as_points(points_cam, "points_cam", 3)
        shape = pts.shape[:-1]
        pts = pts.reshape(-1, 3)
        n = pts.shape[0]
        pix = np.empty((n, 2))
        d_pts = np.empty((n, 2, 3)) if jacobian else None
        d_int = np.zeros((n, 2, 10)) if jacobian else None
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for lo in range(0, n, _BLOCK):
                hi = min(lo + _BLOCK, n)
                self._project_block(pts[lo:hi], pix[lo:hi],
                                    d_pts[lo:hi] if jacobian else None,
                                    d_int[lo:hi] if jacobian else None)
        if not jacobian:
            return pix.reshape(shape + (2,))
        return pix.reshape(shape + (2,)), d_pts.reshape(shape + (2, 3)), \
            d_int.reshape(shape + (2, 10))

    def _project_block(self, pts, pix, d_pts, d_int):
        """Project one block (m, 3) into the output views (d_int arrives zeroed)."""
        fx, fy, cx, cy, s = self._intrinsics[:5]
        X, Y, Z = pts[:, 0], pts[:, 1], pts[:, 2]
        iz = 1.0 / Z
        x = X * iz
        y = Y * iz
        if self._distorted and d_pts is not None:
            xd, yd, j00, j01, j11 = _distort(x, y, self._coef)
        elif self._distorted:
            xd, yd = _distort_only(x, y, self._coef)
        else:
            xd, yd = x, y
            j00, j01, j11 = 1.0, 0.0, 1.0
        pix[:, 0] = fx * xd + s * yd + cx
        pix[:, 1] = fy * yd + cy
        bad = np.flatnonzero(~((Z > 0) & (Z < np.inf) & np.isfinite(pix[:, 0])
                               & np.isfinite(pix[:, 1])))
        pix[bad] = np.nan
        if d_pts is None:
            return
        # d(u, v)/d(x, y) = [[fx, s], [0, fy]] @ d(xd, yd)/d(x, y)
        a00 = fx * j00 + s * j01
        a01 = fx * j01 + s * j11
        a10 = fy * j01
        a11 = fy * j11
        d_pts[:, 0, 0] = a00 * iz
        d_pts[:, 0, 1] = a01 * iz
        d_pts[:, 0, 2] = -(a00 * x + a01 * y) * iz
        d_pts[:, 1, 0] = a10 * iz
        d_pts[:, 1, 1] = a11 * iz
        d_pts[:, 1, 2] = -(a10 * x + a11 * y) * iz
        d_int[:, 0, 0] = xd
        d_int[:, 0, 2] = 1.0
        d_int[:, 0, 4] = yd
        d_int[:, 1, 1] = yd
        d_int[:, 1, 3] = 1.0
        for col, gx, gy in _distortion_gradients(x, y):
            d_int[:, 0, col] = fx * gx + s * gy
            d_int[:, 1, col] = fy * gy
        d_pts[bad] = np.nan
        d_int[bad] = np.nan

    def in_domain(self, points_cam):
        """True where a point is imaged one-to-one: in front of the camera, finite, and
        on the lens's physical branch (normalised radius below :attr:`fold_radius` and a
        positive determinant of the distortion Jacobian). These are the points whose
        pixels :meth:`unproject` maps back to them; a cheap test on the forward side.

        points_cam : array_like (..., 3) -> bool (...)
        """
        pts = _as_points(points_cam, "points_cam", 3)
        X, Y, Z = pts[..., 0], pts[..., 1], pts[..., 2]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            x, y = X / Z, Y / Z
            ok = (Z > 0) & (Z < np.inf) & np.isfinite(x) & np.isfinite(y)
            if self._distorted:
                j00, j01, j11 = _distort(x, y, self._coef)[2:]
                ok &= (x * x + y * y < self._fold_r2) & (j00 * j11 - j01 * j01 > 0)
        return ok

    def in_image(self, pixels):
        """True where a pixel lies in the image: ``-0.5 <= u <= W - 0.5`` and
        ``-0.5 <= v <= H - 0.5`` (pixel centres at integers). NaN gives False.

        pixels : array_like (..., 2) -> bool (...)
        """
        pix = _as_points(pixels, "pixels", 2)
        u, v = pix[..., 0], pix[..., 1]
        return (u >= -0.5) & (u <= self._size[0] - 0.5) & (v >= -0.5) & (v <= self._size[1] - 0.5)

    # ---------------------------------------------------------------- unprojection

    def unproject(self, pixels, jacobian=False):
        """Unit viewing directions of pixels: the inverse of :meth:`project`.

        Parameters
        ----------
        pixels : array_like, (..., 2)
            Pixel coordinates (integer = pixel centre).
        jacobian : bool
            Also return the analytic derivatives.

        Returns
        -------
        directions : (..., 3)
            Unit vectors with ``z > 0``; NaN where invalid.
        valid : (...) bool
            False for non-finite pixels, pixels beyond the image of the distortion fold
            and pixels where Newton's method did not converge (see the module docstring).
        d_pixels : (..., 3, 2)
            d directions / d pixels (only with ``jacobian=True``).
        d_intrinsics : (..., 3, 10)
            d directions / d intrinsics, columns ordered as :data:`INTRINSICS`.
        """
        pix = _as_points(pixels, "pixels", 2)
        shape = pix.shape[:-1]
        pix = pix.reshape(-1, 2)
        n = pix.shape[0]
        dirs = np.empty((n, 3))
        valid = np.empty(n, dtype=bool)
        d_pix = np.empty((n, 3, 2)) if jacobian else None
        d_int = np.empty((n, 3, 10)) if jacobian else None
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for lo in range(0, n, _BLOCK):
                hi = min(lo + _BLOCK, n)
                self._unproject_block(pix[lo:hi], dirs[lo:hi], valid[lo:hi],
                                      d_pix[lo:hi] if jacobian else None,
                                      d_int[lo:hi] if jacobian else None)
        if not jacobian:
            return dirs.reshape(shape + (3,)), valid.reshape(shape)
        return dirs.reshape(shape + (3,)), valid.reshape(shape), \
            d_pix.reshape(shape + (3, 2)), d_int.reshape(shape + (3, 10))

    def _unproject_block(self, pix, dirs, valid, d_pix, d_int):
        """Unproject one block (m, 2) into the output views."""
        fx, fy, cx, cy, s = self._intrinsics[:5]
        yd = (pix[:, 1] - cy) / fy
        xd = (pix[:, 0] - cx - s * yd) / fx
        valid[:] = np.isfinite(xd) & np.isfinite(yd)
        if self._distorted:
            x, y = np.full(xd.shape, np.nan), np.full(xd.shape, np.nan)
            # Pixels farther out than any image of the branch have no preimage on it.
            valid &= xd * xd + yd * yd < self._reach * self._reach
            idx = np.flatnonzero(valid)
            x[idx], y[idx], valid[idx] = self._newton(xd[idx], yd[idx])
        else:
            x, y = xd, yd
        inv_norm = 1.0 / np.sqrt(x * x + y * y + 1.0)
        valid &= inv_norm > 0
        inv_norm[np.flatnonzero(~valid)] = np.nan
        dx = x * inv_norm
        dy = y * inv_norm
        dirs[:, 0] = dx
        dirs[:, 1] = dy
        dirs[:, 2] = inv_norm
        if d_pix is None:
            return

        # Implicit function theorem on D(x, y; k) = (xd, yd):
        # d(x, y) = J^-1 (d(xd, yd) - dD/dk dk), J = dD/d(x, y).
        if self._distorted:
            j00, j01, j11 = _distort(x, y, self._coef)[2:]
            idet = 1.0 / (j00 * j11 - j01 * j01)
            i00, i01, i11 = j11 * idet, -j01 * idet, j00 * idet
        else:
            i00, i01, i11 = 1.0, 0.0, 1.0
        # g = d direction / d(x, y): the first two columns of (I - d d^T) / |(x, y, 1)|;
        # h = g J^-1 = d direction / d(xd, yd).
        g = ((1.0 - dx * dx) * inv_norm, -dx * dy * inv_norm,
             -dx * dy * inv_norm, (1.0 - dy * dy) * inv_norm,
             -inv_norm * dx * inv_norm, -inv_norm * dy * inv_norm)
        dk = _distortion_gradients(x, y)
        for row in range(3):
            g0, g1 = g[2 * row], g[2 * row + 1]
            h0 = g0 * i00 + g1 * i01
            h1 = g0 * i01 + g1 * i11
            # d(xd, yd)/d(u, v) = [[1/fx, -s/(fx fy)], [0, 1/fy]]
            d_pix[:, row, 0] = h0 / fx
            d_pix[:, row, 1] = h1 / fy - h0 * (s / (fx * fy))
            d_int[:, row, 0] = -h0 * xd / fx
            d_int[:, row, 1] = (h0 * (s / fx) - h1) * yd / fy
            d_int[:, row, 2] = -h0 / fx
            d_int[:, row, 3] = h0 * (s / (fx * fy)) - h1 / fy
            d_int[:, row, 4] = -h0 * yd / fx
            for col, gx, gy in dk:
                d_int[:, row, col] = -(h0 * gx + h1 * gy)

    def _newton(self, xd, yd):
        """Newton's method on the 2x2 distortion map, restricted to the physical branch.

        Stop test: converged when the residual is within a few roundings of the terms
        of the map. Not converged when a point leaves the branch, stalls (its step falls
        below the rounding of the iterate while the residual stays above the rounding
        floor there) or runs out of iterations. Finished points are retired in batches,
        once a quarter of the active set is finished: compacting every iteration costs
        more than the few extra steps it saves.
        """
        coef = self._coef
        fold_r2 = self._fold_r2
        k1, k2 = coef[0], coef[1]
        m = xd.shape[0]
        out_x, out_y = np.full(m, np.nan), np.full(m, np.nan)
        ok = np.zeros(m, dtype=bool)
        r2 = xd * xd + yd * yd
        # Initial guess: the series inverse of the radial factor to second order in r2,
        # kept within a factor 2 and inside the fold.
        factor = 1.0 + r2 * (-k1 + r2 * (3.0 * k1 * k1 - k2))
        np.clip(factor, 0.5, 2.0, out=factor)
        r2 *= factor * factor
        outside = np.flatnonzero(r2 > 0.81 * fold_r2)
        if outside.size:
            factor[outside] *= np.sqrt(0.81 * fold_r2 / r2[outside])
            r2[outside] = 0.81 * fold_r2
        x, y = xd * factor, yd * factor
        tol = 4.0 * _EPS * (1.0 + _term_size(x, y, self._dist))
        act, txd, tyd = np.arange(m), xd, yd
        ex, ey, j00, j01, j11 = _distort(x, y, coef)
        ex -= txd
        ey -= tyd
        det = j00 * j11 - j01 * j01
        on_branch = (det > 0) & (r2 < fold_r2)
        moving = np.ones(m, dtype=bool)
        for iteration in range(MAX_ITERATIONS + 1):
            done = np.maximum(np.abs(ex), np.abs(ey)) <= tol
            stop = done | ~on_branch | ~moving
            n_stop = np.count_nonzero(stop)
            last = iteration == MAX_ITERATIONS or n_stop == act.size
            if last or 4 * n_stop >= act.size:
                # Retire: judge the residual against the rounding floor where the
                # iterates are now (tol, from the start, only decides when to retire).
                size = 1.0 + _term_size(x, y, self._dist)
                res = np.maximum(np.abs(ex), np.abs(ey))
                tol = 4.0 * _EPS * size
                done = res <= tol
                stalled = ~done & ~moving
                done |= stalled & (res <= 16.0 * _EPS * size)
                stop = done | ~on_branch | ~moving
                # Integer indices: boolean masks with scattered True are slow to apply.
                accept = np.flatnonzero(done & on_branch)
                out_x[act[accept]] = x[accept]
                out_y[act[accept]] = y[accept]
                ok[act[accept]] = True
                if last:
                    break
                keep = np.flatnonzero(~stop)
                act, txd, tyd = act[keep], txd[keep], tyd[keep]
                x, y, ex, ey, tol = x[keep], y[keep], ex[keep], ey[keep], tol[keep]
                j00, j01, j11, det = j00[keep], j01[keep], j11[keep], det[keep]
                on_branch = on_branch[keep]
            sx = (j11 * ex - j01 * ey) / det
            sy = (j00 * ey - j01 * ex) / det
            moving = np.maximum(np.abs(sx), np.abs(sy)) \
                > 2.0 * _EPS * np.maximum(np.abs(x), np.abs(y))
            was_on_branch = on_branch
            nx, ny = x - sx, y - sy
            ex, ey, j00, j01, j11 = _distort(nx, ny, coef)
            det = j00 * j11 - j01 * j01
            on_branch = (det > 0) & (nx * nx + ny * ny < fold_r2)
            # Halve steps that left the physical branch (overshoot past the fold).
            for _ in range(MAX_HALVINGS):
                bad = np.flatnonzero(was_on_branch & ~on_branch)
                if not bad.size:
                    break
                sx[bad] *= 0.5
                sy[bad] *= 0.5
                bx, by = x[bad] - sx[bad], y[bad] - sy[bad]
                nx[bad], ny[bad] = bx, by
                bex, bey, b00, b01, b11 = _distort(bx, by, coef)
                ex[bad], ey[bad], j00[bad], j01[bad], j11[bad] = bex, bey, b00, b01, b11
                det[bad] = b00 * b11 - b01 * b01
                on_branch[bad] = (det[bad] > 0) & (bx * bx + by * by < fold_r2)
            x, y = nx, ny
            ex -= txd
            ey -= tyd
        return out_x, out_y, ok


def _coefficients(dist):
    """Constants of :func:`_distort`, folded once per camera."""
    k1, k2, p1, p2, k3 = (float(v) for v in dist)
    return (k1, k2, k3, 2.0 * k1, 4.0 * k2, 6.0 * k3, p1, p2, 2.0 * p1, 2.0 * p2,
            4.0 * p1, 4.0 * p2)


def _distort(x, y, coef):
    """OpenCV distortion of normalised coordinates and its Jacobian.

    Returns xd, yd and the entries (j00, j01, j11) of the symmetric d(xd, yd)/d(x, y).
    Uses xd = x (R + 2 p1 y + 2 p2 x) + p2 r2, the OpenCV formula regrouped.
    """
    k1, k2, k3, c1, c2, c3, p1, p2, q1, q2, f1, f2 = coef
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    g = c1 + r2 * (c2 + r2 * c3)          # 2 dR/dr2
    b = radial + (q1 * y + q2 * x)
    xd = x * b + p2 * r2
    yd = y * b + p1 * r2
    j00 = b + xx * g + f2 * x
    j11 = b + yy * g + f1 * y
    j01 = xy * g + q1 * x + q2 * y
    return xd, yd, j00, j01, j11


def _distort_only(x, y, coef):
    """xd, yd of :func:`_distort` without the Jacobian."""
    k1, k2, k3, _, _, _, p1, p2, q1, q2, _, _ = coef
    r2 = x * x + y * y
    b = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)) + (q1 * y + q2 * x)
    return x * b + p2 * r2, y * b + p1 * r2


def _term_size(x, y, dist):
    """Size of the terms summed in D(x, y): the scale of its rounding error."""
    k1, k2, p1, p2, k3 = np.abs(dist)
    r2 = x * x + y * y
    return (np.abs(x) + np.abs(y)) * (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) \
        + 3.0 * (p1 + p2) * r2


def _distortion_gradients(x, y):
    """Columns of d(xd, yd)/d(k1, k2, p1, p2, k3): (intrinsics index, d xd, d yd)."""
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    r4 = r2 * r2
    return (
        (5, x * r2, y * r2),
        (6, x * r4, y * r4),
        (7, 2.0 * xy, r2 + 2.0 * yy),
        (8, r2 + 2.0 * xx, 2.0 * xy),
        (9, x * r4 * r2, y * r4 * r2),
    )
