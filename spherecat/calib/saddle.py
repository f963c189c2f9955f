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

Choosing the curvature term per corner. Its two parameters cost precision, and under
heavy noise more than the bias they remove: on the paper scene with read noise 150 e-,
exposure 0.3, blur 1.5 px and 64 spp, fitting it everywhere gave a mean corner error of
0.096 px (max 0.95) against 0.079 px (max 0.65) without it, while on the clean renders
it removes a pull towards the mirror's centre. With ``curvature_level`` the fit settles
with the term, then an F-test of 'straight edges' (k = 0) on its residuals decides
(:func:`_curvature_p`); where the test does not reject at that level the fit goes on
without the term. The odd samples are correlated (pre-smoothing, O(-d) = -O(d)), so the
test uses their covariance under white pixel noise and Satterthwaite's degrees of
freedom; on straight junctions with white noise it keeps the term at its level
(0.05: 3 %, 0.2: 17-18 %, 0.37: 30-35 % of 60). The same covariance gives each corner's
standard error (:func:`_centre_cov`), and with ``curvature_max_bias`` the term is also
dropped where the variance it adds to the centre exceeds the square of the largest bias
it could remove (:func:`_keep_curvature`): a significance test alone keeps it, at its
level, on noisy corners where it cannot pay off.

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
from scipy import stats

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
    curved: (N,) bool, the curvature term is in the final fit (False where failed).
    std: (N,) standard error of the refined point along its least certain direction,
        px, from the final fit's residuals taken as white pixel noise
        (:func:`_centre_cov`); NaN where failed.
    """

    points: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    shift: np.ndarray
    gradient: np.ndarray
    curved: np.ndarray
    std: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(N,) bool: refined successfully."""
        return self.status == SaddleStatus.OK


def _window(half_window: float, sigma: float) -> tuple[np.ndarray, ...]:
    """Offsets (M, 2) on a disc, their weights (M,), the quadratic-fit operator (6, M)
    and the noise covariance of the weighted odd samples, (V, tr V, |V|_F^2).

    The weights fall off as a Gaussian of standard deviation half_window / 2 and vanish
    outside the disc; offsets and weights are symmetric under d -> -d. The operator maps
    samples to (a, b, c, e, g, h) of f = a dx^2 + b dx dy + c dy^2 + e dx + g dy + h.
    V is the covariance of sqrt(w) O(d) for white pixel noise of unit variance, up to a
    constant factor: the image smoothed with a Gaussian of std sigma has the
    autocorrelation exp(-|x - y|^2 / (4 sigma^2)) (the kernel's self-convolution;
    exact for a continuous image, within 1e-3 relative on the pixel grid for
    sigma >= 1 px), so cov(O(d_m), O(d_n)) = (C(d_m - d_n) - C(d_m + d_n)) / 2.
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
    offsets = np.stack([dx, dy], axis=-1)

    def autocorrelation(diff):
        return np.exp(-np.sum(diff**2, axis=-1) / (4.0 * sigma**2))

    odd = 0.5 * (autocorrelation(offsets[:, None] - offsets[None]) - autocorrelation(offsets[:, None] + offsets[None]))
    noise = sw * odd * sw.T
    return offsets, w, operator, (noise, float(np.trace(noise)), float(np.sum(noise**2)))


def _curvature_p(design: np.ndarray, target: np.ndarray, noise) -> float:
    """p-value of the F-test of 'no curvature' (the last two columns of ``design`` zero).

    design: (M, p) weighted columns, the curvature's two last; target: (M,) weighted
    odd part; noise: (V, tr V, |V|_F^2) of :func:`_window`. The samples are correlated
    (the pre-smoothing, and O(-d) = -O(d)), so the two residual sums of squares are
    scaled by their expectations under white pixel noise, tr(P V) and tr(M V), and
    their degrees of freedom are Satterthwaite's, tr(A V)^2 / tr((A V)^2), with P the
    projection onto the curvature columns orthogonal to the others and M = I - H the
    full model's residual projection. p is small where the curvature explains more
    of the odd part than noise would.
    """
    V, trace_v, frob_v = noise
    q = np.linalg.qr(design)[0]
    a = q.T @ target
    rss_full = max(float(target @ target - a @ a), 0.0)
    gain = float(a[-2:] @ a[-2:])
    vq = V @ q
    qvq = q.T @ vq
    t_p, t_m = float(np.trace(qvq[-2:, -2:])), trace_v - float(np.trace(qvq))
    if not (rss_full > 0 and t_p > 0 and t_m > 0):  # an exact fit, or no noise reaches the columns
        return 0.0 if gain > 0 else 1.0
    nu1 = t_p**2 / float(np.sum(qvq[-2:, -2:] ** 2))
    nu2 = t_m**2 / (frob_v - 2.0 * float(np.sum(vq**2)) + float(np.sum(qvq**2)))
    return float(stats.f.sf((gain / t_p) / (rss_full / t_m), nu1, nu2))


def _noise_variance(design: np.ndarray, target: np.ndarray, noise) -> float:
    """Pixel noise variance, in the units of V, from the fit's residuals: RSS / tr(M V)
    (see :func:`_curvature_p`); NaN where no noise reaches the residuals."""
    V, trace_v, _ = noise
    q = np.linalg.qr(design)[0]
    a = q.T @ target
    t_m = trace_v - float(np.trace(q.T @ V @ q))
    return max(float(target @ target - a @ a), 0.0) / t_m if t_m > 0 else float("nan")


def _centre_cov(design: np.ndarray, noise, shading: float, variance: float) -> np.ndarray:
    """(2, 2) covariance, px^2, of the returned centre: variance x L V L^T for the linear
    estimator L = pinv(design), the step's two columns first and, when ``shading`` > 0,
    the free illumination gradient's next (the returned centre adds shading x gamma).
    Where model error (aliasing, other edges) rather than noise makes the residuals,
    the variance from them overstates the noise."""
    q, r = np.linalg.qr(design)
    estimator = np.linalg.solve(r, q.T)
    rows = estimator[:2] + shading * estimator[2:4] if shading > 0 else estimator[:2]
    return variance * rows @ noise[0] @ rows.T


def _keep_curvature(design, target, noise, shading: float, level: float, max_bias: float | None) -> bool:
    """Whether the curvature term (the last two columns of ``design``) stays in the fit.

    It stays where the F-test rejects straight edges at ``level`` (:func:`_curvature_p`)
    and, with ``max_bias`` (px), where the variance it adds to the centre, the trace of
    cov(with) - cov(without) under the full fit's noise, is below max_bias^2: a term
    that can remove a bias of at most max_bias cannot pay for more.
    """
    if _curvature_p(design, target, noise) > level:
        return False
    if max_bias is None:
        return True
    variance = _noise_variance(design, target, noise)
    cost = np.trace(_centre_cov(design, noise, shading, variance)) - np.trace(
        _centre_cov(design[:, :-2], noise, shading, variance))
    return bool(cost <= max_bias**2)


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
    curvature_level: float | None = None,
    curvature_max_bias: float | None = None,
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
    curvature_level: with ``curved``, keep the curvature term for a corner only where
        an F-test on the fit's residuals (:func:`_curvature_p`), made where the fit
        with it settles, rejects straight edges at this level (a probability in
        (0, 1)); elsewhere the fit goes on without it. None keeps it everywhere.
    curvature_max_bias: with ``curvature_level``, the largest bias (px) the term can
        remove, e.g. the edges' largest sagitta in the window: it is also dropped
        where it adds more variance than that squared (:func:`_keep_curvature`).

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
    if curvature_level is not None and not 0.0 < curvature_level < 1.0:
        raise ValueError(f"curvature_level: expected a probability in (0, 1) or None, got {curvature_level!r}")
    fixed = None
    if gradient is not None:
        fixed = np.asarray(gradient, dtype=np.float64)
        if fixed.shape != (n, 2):
            raise ValueError(f"gradient: expected shape ({n}, 2), got {fixed.shape}")

    out = np.full((n, 2), np.nan)
    gamma = np.full((n, 2), np.nan)
    status = np.full(n, SaddleStatus.INVALID_INPUT, dtype=np.int8)
    iterations = np.zeros(n, dtype=np.int32)
    used_k = np.zeros(n, dtype=bool)
    std = np.full(n, np.nan)
    height, width = img.shape
    windows: dict[tuple[float, float], tuple[np.ndarray, ...]] = {}

    for k in range(n):
        p0, h, s, lim = pts[k], hw[k], sig[k], limit[k]
        if not (np.all(np.isfinite(p0)) and np.isfinite(h) and h > 0 and np.isfinite(s) and s > 0 and lim >= 0):
            continue
        if (h, s) not in windows:
            windows[h, s] = _window(h, s)
        offsets, weights, operator, noise = windows[h, s]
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
        with_k, tested = curved, not curved or curvature_level is None
        shading = 0.0 if fixed is not None else s**2 + PIXEL_VARIANCE
        for it in range(1, max_iter + 1):
            iterations[k] = it
            rel = centre - (u0, v0)
            s_plus, g_plus = _smoothed(patch, grid, rel + offsets, s)
            s_minus, g_minus = _smoothed(patch, grid, rel - offsets, s)
            even, odd = 0.5 * (s_plus + s_minus), 0.5 * (s_plus - s_minus)
            grad_even = 0.5 * (g_plus - g_minus)
            # Columns: the step, the free illumination gradient, then the curvature
            # (last, for the nested test of :func:`_curvature_p`).
            columns = [-grad_even]
            if fixed is None:
                columns.append(offsets * even[:, None])
                rhs = odd
            else:
                rhs = odd - (offsets @ fixed[k]) * even
            if with_k:
                columns.append(-half_r2 * grad_even)
            design, target = np.concatenate(columns, axis=1) * sqrt_w, rhs * sqrt_w[:, 0]
            sol = np.linalg.lstsq(design, target, rcond=None)[0]
            step = sol[:2]
            gamma[k] = sol[2:4] if fixed is None else fixed[k]
            # A step longer than the window leaves the linearisation's range.
            length = np.hypot(*step)
            if length > h:
                step *= h / length
            centre = centre + step
            if np.hypot(*(centre - p0)) > lim:
                status[k] = SaddleStatus.LEFT_WINDOW
                break
            if length < tol and not tested:
                # Settled with the curvature term: keep it only if the test says so,
                # else go on from here with straight edges.
                tested = True
                with_k = _keep_curvature(design, target, noise, shading, curvature_level, curvature_max_bias)
                if not with_k:
                    continue
            if length < tol:
                # Judged where it settled: on the way the window may straddle less.
                ok = _is_saddle(even, grad_even, weights, operator)
                status[k] = SaddleStatus.OK if ok else SaddleStatus.NOT_SADDLE
                break
        used_k[k] = with_k
        if status[k] == SaddleStatus.OK:
            out[k] = centre + (s**2 + PIXEL_VARIANCE) * gamma[k]
            cov = _centre_cov(design, noise, shading, _noise_variance(design, target, noise))
            std[k] = np.sqrt(np.linalg.eigvalsh(cov)[-1]) if np.isfinite(cov).all() else np.nan

    ok = status == SaddleStatus.OK
    gamma[~ok] = np.nan
    shift = np.where(ok, np.hypot(*(out - pts).T), np.nan)
    return SaddleRefinement(points=out, status=status, iterations=iterations, shift=shift, gradient=gamma,
                            curved=used_k & ok, std=std)
