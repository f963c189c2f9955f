"""Symmetric sub-pixel refinement of chessboard X-junctions (saddle points).

An X-junction (two straight edges crossing, at any angle) is point-symmetric about its
centre c: P(c + d) = P(c - d). So is its image after any symmetric blur (optics, pixel
area, the Gaussian smoothing here) and any monotone tone curve. The refinement finds
the point about which the smoothed image is most nearly point-symmetric.

Method. Around the current estimate c the smoothed image S is evaluated at a disc of
offsets d and at their mirror images -d, and split into its even part
E(d) = (S(c + d) + S(c - d)) / 2 and odd part O(d) = (S(c + d) - S(c - d)) / 2. For a
junction whose centre is at c + delta, seen under an illumination that varies linearly
across the window, I = (1 + gamma . d) P, to second order

    O(d) = -delta . grad E(d) - (|d|^2 / 2) k . grad E(d) + (gamma . d) E(d),

with grad E(d) = (grad S(c + d) - grad S(c - d)) / 2. The middle term (fitted with
``curved=True``) is the edges' curvature. An edge with unit normal n, tangent t and curvature kappa has the signed
distance n . d - kappa (t . d)^2 / 2; the quadratic term is even in d and makes the
pattern odd, by -(kappa (t . d)^2 / 2) times the derivative across the edge. That
derivative is nonzero only near the edge, where (t . d)^2 = |d|^2 and grad E is along
n, so one vector k with k . n_i = kappa_i describes both edges of any non-degenerate
junction. Without the term (a straight-edge model) the fit puts the centre where the
straight lines best matching the curved edges cross: each edge is moved by about its
mean sagitta over the window, towards its concave side (on the mirror's image, towards
the mirror's centre), which limits the window. Weighted linear least squares gives
delta, k and gamma; c moves by delta until the step is negligible. The illumination
term matters: without it a lamp's gradient across the board (0.5 % per px) biases the
centre by several hundredths of a pixel (0.028-0.046 px mean error on Mitsuba renders
of the paper rig, against 0.015-0.024 px with a gradient mapped over the board), and
so does a plain saddle-point fit of a quadratic surface. The fixed point, O explained
by the illumination and curvature terms alone, is the pattern's centre whatever the
junction's angles (perspective, the mirror's shear), because the offsets and the
weights are symmetric under d -> -d and S is evaluated at the offsets themselves (a
direct kernel sum centred on each, not an interpolation of a smoothed pixel grid).
Shading does move one thing: smoothing a pattern lit by (1 + gamma . x) gives, for a
kernel of variance s^2, (1 + gamma . x) times the smoothed pattern displaced by
-s^2 gamma, towards the dark side (since x G(x) = -s^2 G'(x)). The returned centre
is therefore the fixed point plus (sigma^2 + 1/12) gamma: the pre-smoothing and the
pixel's own area average (:data:`PIXEL_VARIANCE`). Uncorrected, a lamp close to the
board (irradiance falling 2-3 % per px) moves the corners by about 0.04 px, and on
Mitsuba renders of the paper scene it swells each board by 3.5e-5 of its size and
leaves a radial bias of -0.005 px (-0.001 px corrected).
Terms of the next odd order (fourth) and the smoothing's interplay with the curvature
(about kappa sigma^2 / 2) are left out. On exact ray-traced images of the paper scene
(squares 14-60 px, strongly bent edges) the curvature term takes the corners' mean
error from 0.017 to 0.008 px and their bias towards the mirror's centre from 0.005 to
0.0014 px, with windows up to half the local spacing. What remains is

- the aliasing of pixel-sampled sharp edges, which falls with the window;
- higher-order bending of the edges, which grows with it;
- other edges reaching into the window,

hence a window radius that the caller scales to the local corner spacing.

A corner is accepted only where the even part looks like a saddle: the Hessian of a
weighted quadratic fit to E has one eigenvalue of each sign, and the image gradients in
the window span both directions (an edge or a flat patch does not).

Pixel convention: OpenCV's, pixel centres at integer coordinates, (u, v) = (x right,
y down); image indexed image[v, u]. Windows and smoothing are in pixels.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

#: Default std of the Gaussian pre-smoothing, px.
DEFAULT_SIGMA = 1.25
#: Smallest ratio of the eigenvalues of the window's gradient structure tensor: below
#: it the gradients run (nearly) one way, an edge rather than a junction.
MIN_GRADIENT_RATIO = 0.02
#: Variance (px^2, per axis) of a pixel's footprint, the box of an area-sampling sensor.
PIXEL_VARIANCE = 1.0 / 12.0


class SaddleStatus(enum.IntEnum):
    """Outcome of refining one corner."""

    OK = 0
    NOT_SADDLE = 1  # no X-junction in the window (an edge, a flat area, a blob)
    NO_CONVERGENCE = 2  # the steps did not settle within max_iter
    LEFT_WINDOW = 3  # the estimate moved farther than max_shift from the start
    OUTSIDE_IMAGE = 4  # the window does not fit inside the image
    INVALID_INPUT = 5  # a non-finite start point or window


@dataclass(frozen=True)
class SaddleRefinement:
    """Result of :func:`refine_saddle` for N corners.

    points: (N, 2) refined pixels, NaN where status != OK.
    status: (N,) int8 SaddleStatus codes.
    iterations: (N,) steps taken.
    shift: (N,) distance from the start point, px (NaN where failed).
    gradient: (N, 2) illumination gradient gamma (relative change per px) at the last
        step; NaN where failed.
    """

    points: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    shift: np.ndarray
    gradient: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: refined successfully."""
        return self.status == SaddleStatus.OK


def _window(half_window: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets (M, 2) on a disc, their weights (M,), and the quadratic-fit operator (6, M).

    The weights fall off as a Gaussian of standard deviation half_window / 2 and vanish
    outside the disc; offsets and weights are symmetric under d -> -d. The operator maps
    samples to (a, b, c, e, g, h) of f = a dx^2 + b dx dy + c dy^2 + e dx + g dy + h.
    """
    n = int(np.ceil(half_window))
    step = 0.5 if half_window < 4 else 1.0  # enough samples in small windows
    axis = np.arange(-n, n + step / 2, step)
    dx, dy = np.meshgrid(axis, axis)
    r2 = dx**2 + dy**2
    keep = r2 <= half_window**2
    dx, dy, r2 = dx[keep], dy[keep], r2[keep]
    w = np.exp(-0.5 * r2 / (half_window / 2) ** 2)
    design = np.stack([dx * dx, dx * dy, dy * dy, dx, dy, np.ones_like(dx)], axis=-1)
    sw = np.sqrt(w)[:, None]
    operator = np.linalg.pinv(design * sw) * sw.T
    return np.stack([dx, dy], axis=-1), w, operator


def _smoothed(patch: np.ndarray, grid: np.ndarray, positions: np.ndarray, sigma: float):
    """The Gaussian-smoothed patch and its gradient at arbitrary (M, 2) positions (u, v).

    A direct separable sum over the pixels with the kernel centred on each position,
    normalised by its weight: exactly equivariant under sub-pixel shifts of the
    positions. ``grid`` holds the pixel coordinates of the patch rows and columns in
    the positions' frame. Returns values (M,) and gradients (M, 2).
    """
    du = positions[:, 0:1] - grid
    dv = positions[:, 1:2] - grid
    ku, kv = np.exp(-0.5 * (du / sigma) ** 2), np.exp(-0.5 * (dv / sigma) ** 2)
    su, sv = ku.sum(axis=1, keepdims=True), kv.sum(axis=1, keepdims=True)
    wu, wv = ku / su, kv / sv
    # d/du of the normalised kernel ku / sum(ku).
    dku, dkv = -du / sigma**2 * ku, -dv / sigma**2 * kv
    wu_d = (dku - wu * dku.sum(axis=1, keepdims=True)) / su
    wv_d = (dkv - wv * dkv.sum(axis=1, keepdims=True)) / sv
    rows = wv @ patch  # (M, W): each position's vertically smoothed patch
    values = np.einsum("mu,mu->m", rows, wu)
    grad_u = np.einsum("mu,mu->m", rows, wu_d)
    grad_v = np.einsum("mu,mu->m", wv_d @ patch, wu)
    return values, np.stack([grad_u, grad_v], axis=-1)


def _per_corner(value, n: int, name: str) -> np.ndarray:
    """A scalar or (n,) argument as an (n,) float array; ValueError naming it otherwise."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        return np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected a scalar or shape ({n},), got {arr.shape}")
    return arr


def _is_saddle(even: np.ndarray, grad_even: np.ndarray, weights: np.ndarray, operator: np.ndarray) -> bool:
    a, b, c = (operator @ even)[:3]
    low, high = np.linalg.eigvalsh([[2.0 * a, b], [b, 2.0 * c]])
    if not low < 0.0 < high:
        return False
    tensor = np.einsum("m,mi,mj->ij", weights, grad_even, grad_even)
    small, large = np.linalg.eigvalsh(tensor)
    return bool(large > 0 and small > MIN_GRADIENT_RATIO * large)


def refine_saddle(
    image,
    points,
    half_window,
    *,
    sigma=None,
    max_iter: int = 30,
    tol: float = 1e-4,
    max_shift=None,
    gradient=None,
    curved: bool = False,
) -> SaddleRefinement:
    """Refine chessboard corners to the centre of point symmetry of the smoothed image.

    image: (H, W) grey image, any real dtype (used as float64).
    points: (N, 2) start pixels (u, v).
    half_window: scalar or (N,) disc radius of the fit, px (> 0). About half the
        distance to the nearest other edge; :mod:`spherecat.calib.detect` scales it to the
        local corner spacing and clips it to 2-10 px.
    sigma: scalar or (N,) std of the Gaussian pre-smoothing, px (> 0); default
        :data:`DEFAULT_SIGMA`. It suppresses the aliasing of sharp pixel-sampled edges
        and the noise, at the price of reaching further out.
    max_iter: most steps per corner.
    tol: stop when a step is shorter than this, px.
    max_shift: scalar or (N,) largest allowed distance from the start, px; default
        half_window.
    gradient: (N, 2) illumination gradients gamma to hold fixed (relative change per
        px, e.g. a smooth fit over a whole board of a first pass's estimates); default
        None fits one per corner.
    curved: also fit the edges' curvature vector k per corner (a nuisance parameter,
        not returned). Removes the bias of bent edges, at some cost in precision where
        the edges are straight, most in small windows (the mean error on exact
        straight junctions with a 5 px window grows from below 0.01 to about 0.015 px).

    Returns a :class:`SaddleRefinement`. A corner that cannot be refined gets NaN and a
    status, never an exception. Raises ValueError for a non-2-D image or wrong shapes.
    """
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise ValueError(f"image: expected a 2-D grey image, got shape {img.shape}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points: expected shape (N, 2), got {pts.shape}")
    n = pts.shape[0]
    hw = _per_corner(half_window, n, "half_window")
    sig = _per_corner(DEFAULT_SIGMA if sigma is None else sigma, n, "sigma")
    limit = hw if max_shift is None else _per_corner(max_shift, n, "max_shift")
    fixed = None
    if gradient is not None:
        fixed = np.asarray(gradient, dtype=np.float64)
        if fixed.shape != (n, 2):
            raise ValueError(f"gradient: expected shape ({n}, 2), got {fixed.shape}")

    out = np.full((n, 2), np.nan)
    gamma = np.full((n, 2), np.nan)
    status = np.full(n, SaddleStatus.INVALID_INPUT, dtype=np.int8)
    iterations = np.zeros(n, dtype=np.int32)
    height, width = img.shape
    windows: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    for k in range(n):
        p0, h, s, lim = pts[k], hw[k], sig[k], limit[k]
        if not (np.all(np.isfinite(p0)) and np.isfinite(h) and h > 0 and np.isfinite(s) and s > 0 and lim >= 0):
            continue
        if h not in windows:
            windows[h] = _window(h)
        offsets, weights, operator = windows[h]
        sqrt_w = np.sqrt(weights)[:, None]
        half_r2 = 0.5 * np.sum(offsets**2, axis=1, keepdims=True)
        # The patch must hold the window anywhere within max_shift, plus the
        # smoothing kernel's reach (4 sigma) and a pixel of rounding.
        reach = int(np.ceil(lim + h + 4.0 * s + 1.0))
        u0, v0 = int(np.rint(p0[0])), int(np.rint(p0[1]))
        if u0 - reach < 0 or v0 - reach < 0 or u0 + reach >= width or v0 + reach >= height:
            status[k] = SaddleStatus.OUTSIDE_IMAGE
            continue
        patch = img[v0 - reach : v0 + reach + 1, u0 - reach : u0 + reach + 1]
        grid = np.arange(-reach, reach + 1, dtype=np.float64)
        centre = p0.copy()
        status[k] = SaddleStatus.NO_CONVERGENCE
        for it in range(1, max_iter + 1):
            iterations[k] = it
            rel = centre - (u0, v0)
            s_plus, g_plus = _smoothed(patch, grid, rel + offsets, s)
            s_minus, g_minus = _smoothed(patch, grid, rel - offsets, s)
            even, odd = 0.5 * (s_plus + s_minus), 0.5 * (s_plus - s_minus)
            grad_even = 0.5 * (g_plus - g_minus)
            columns = [-grad_even]
            if curved:
                columns.append(-half_r2 * grad_even)
            if fixed is None:
                columns.append(offsets * even[:, None])
                rhs = odd
            else:
                rhs = odd - (offsets @ fixed[k]) * even
            sol = np.linalg.lstsq(np.concatenate(columns, axis=1) * sqrt_w, rhs * sqrt_w[:, 0], rcond=None)[0]
            step = sol[:2]
            gamma[k] = sol[-2:] if fixed is None else fixed[k]
            # A step longer than the window leaves the linearisation's range.
            length = np.hypot(*step)
            if length > h:
                step *= h / length
            centre = centre + step
            if np.hypot(*(centre - p0)) > lim:
                status[k] = SaddleStatus.LEFT_WINDOW
                break
            if length < tol:
                # Judged where it settled: on the way the window may straddle less.
                ok = _is_saddle(even, grad_even, weights, operator)
                status[k] = SaddleStatus.OK if ok else SaddleStatus.NOT_SADDLE
                break
        if status[k] == SaddleStatus.OK:
            out[k] = centre + (s**2 + PIXEL_VARIANCE) * gamma[k]

    ok = status == SaddleStatus.OK
    gamma[~ok] = np.nan
    shift = np.where(ok, np.hypot(*(out - pts).T), np.nan)
    return SaddleRefinement(points=out, status=status, iterations=iterations, shift=shift, gradient=gamma)
