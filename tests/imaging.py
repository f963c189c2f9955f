"""Exact synthetic images of a chessboard seen in the spherical mirror, without Mitsuba.

Each pixel is the area average (box filter) of the scene over the pixel's square,
estimated by supersampling: every sample is back-projected with ``rig.backproject``
(camera and mirror model), its reflected ray is intersected with the board plane and
the board's colour is looked up there. Pixels whose coarse samples all agree with
their neighbours' keep the coarse average (they see one colour); the others, the
pixels an edge crosses or passes next to, get ``fine`` samples on a Fibonacci lattice. Corners refined on
such images move by 0.0013 px on average (0.01 px at most) against images made with
1597 samples per edge pixel, so they are a reference the detector can be measured
against (the truth is the model's forward projection of the corners).

Colours (linear, 0..1): checker squares ``dark`` and ``light``, the white border
``light``, the back of the board ``back``, everything else (the environment seen in the
mirror or around it) ``background``. Square (a, b) of the checker area,
a = floor(x / square), b = floor(y / square) in the board frame, is dark where
:meth:`spherecat.scene.board.Board.is_dark` says so, the renderer's convention. The board's printed face
is its -z side (see :mod:`spherecat.scene.board`). The camera's view of the mirror is assumed
unobstructed (the pose generator guarantees it).

Pixel convention: OpenCV's, centres at integer (u, v); the image is (H, W), row v.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def _grid(n: int) -> np.ndarray:
    """(n*n, 2) sample offsets on a regular grid covering the pixel [-0.5, 0.5]^2."""
    axis = (np.arange(n) + 0.5) / n - 0.5
    du, dv = np.meshgrid(axis, axis)
    return np.stack([du.ravel(), dv.ravel()], axis=-1)


def _fibonacci(n: int) -> np.ndarray:
    """(F, 2) offsets of the Fibonacci lattice with the largest F <= n points on the pixel.

    Unlike a square grid, its points are spread evenly along every direction, so the
    area cut off by a straight edge of any orientation is estimated to about 1/F.
    """
    a, b = 1, 2
    while a + b <= n:
        a, b = b, a + b
    k = np.arange(b)
    return np.stack([(k + 0.5) / b - 0.5, np.mod(k * a / b + 0.5 / b, 1.0) - 0.5], axis=-1)


def board_colour(rig, board, pose, pixels, *, dark=0.1, light=0.9, background=0.6, back=0.3):
    """Scene colour seen along the rays of sub-pixel positions ``pixels`` (..., 2)."""
    rays = rig.backproject(pixels)
    return ray_colour(board, pose, rays.origin, rays.direction, rays.valid,
                      dark=dark, light=light, background=background, back=back)


class DirectView:
    """The camera alone, no mirror: rays from the pinhole through each pixel, undistorted
    by OpenCV (cv2.undistortPoints iterated to 1e-14), independently of spherecat's model.
    ``project`` and ``backproject`` are what :func:`render_view` needs of a rig."""

    def __init__(self, K, dist, size):
        self.K, self.dist = np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64)
        self.size = tuple(size)
        self.camera = self

    def project(self, points):
        import cv2
        from types import SimpleNamespace

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        px = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)[0].reshape(-1, 2)
        return SimpleNamespace(pixels=np.where(pts[:, 2:] > 0, px, np.nan))

    def backproject(self, pixels):
        import cv2
        from types import SimpleNamespace

        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        xy = cv2.undistortPoints(px, self.K, self.dist, None, None, None, criteria).reshape(-1, 2)
        d = np.c_[xy, np.ones(len(xy))]
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return SimpleNamespace(origin=np.zeros_like(d), direction=d, valid=np.ones(len(d), dtype=bool))


def ray_colour(board, pose, o, d, valid, *, dark=0.1, light=0.9, background=0.6, back=0.3):
    """Scene colour seen along rays (origin ``o``, direction ``d``, (..., 3); ``valid`` (...))."""
    R, t = pose.R, np.asarray(pose.tvec, dtype=np.float64)
    normal = R[:, 2]
    denom = d @ normal
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = ((t - o) @ normal) / denom
    hit = valid & np.isfinite(lam) & (lam > 0)
    p_board = np.einsum("...a,ab->...b", o + lam[..., None] * d - t, R)
    s = board.square
    x, y = p_board[..., 0], p_board[..., 1]
    outline = board.outline
    on_board = hit & (x >= outline[0, 0]) & (x <= outline[1, 0]) & (y >= outline[0, 1]) & (y <= outline[2, 1])
    a, b = np.floor(x / s), np.floor(y / s)
    checker = (a >= -1) & (a <= board.cols - 1) & (b >= -1) & (b <= board.rows - 1)
    is_dark = checker & board.is_dark(a, b)
    front = denom > 0  # the printed -z face looks at the incoming ray (R[:, 2] points along it)
    colour = np.where(is_dark, dark, light)
    colour = np.where(front, colour, back)
    return np.where(on_board, colour, background)


def render_view(
    rig,
    board,
    pose,
    *,
    coarse: int = 4,
    fine: int = 233,
    blur_sigma: float = 0.0,
    noise_sigma: float = 0.0,
    seed: int = 0,
    dark: float = 0.1,
    light: float = 0.9,
    background: float = 0.6,
    back: float = 0.3,
    chunk: int = 1 << 18,
) -> np.ndarray:
    """(H, W) float64 image of ``board`` at ``pose`` seen through ``rig``.

    coarse: samples per pixel side (a square grid) that decide whether a pixel is
    uniform; fine: samples (a Fibonacci lattice) for pixels near an edge.
    blur_sigma: Gaussian blur (px) of the exact image; noise_sigma: std of added
    Gaussian noise (image units), seeded by ``seed``. Outside the bounding box of the
    board outline's image nothing but the background can be seen (the image of the
    board is bounded by the image of its outline).
    """
    width, height = rig.camera.size
    colours = dict(dark=dark, light=light, background=background, back=back)
    image = np.full((height, width), float(background))

    # The board's bounding box in the image, from its densely sampled outline.
    corners = board.outline[:, :2]
    edge = np.linspace(0.0, 1.0, 200)[:, None]
    loop = np.concatenate([corners[i] + edge * (corners[(i + 1) % 4] - corners[i]) for i in range(4)])
    loop = np.concatenate([loop, np.zeros((loop.shape[0], 1))], axis=-1)
    px = rig.project(pose.transform(loop)).pixels
    px = px[np.isfinite(px).all(axis=-1)]
    if px.size == 0:
        return image
    u0, v0 = np.maximum(np.floor(px.min(axis=0)).astype(int) - 3, 0)
    u1, v1 = np.minimum(np.ceil(px.max(axis=0)).astype(int) + 3, [width - 1, height - 1])

    bu, bv = np.meshgrid(np.arange(u0, u1 + 1, dtype=np.float64), np.arange(v0, v1 + 1, dtype=np.float64))
    centres = np.stack([bu.ravel(), bv.ravel()], axis=-1)
    off = _grid(coarse)
    samples = _evaluate(rig, board, pose, (centres[:, None, :] + off).reshape(-1, 2), colours, chunk)
    samples = samples.reshape(centres.shape[0], off.shape[0])
    box = samples.mean(axis=1)
    # An edge between two pixels' sample grids leaves each pixel uniform but the two
    # different: a pixel is refined when the samples of its 3x3 neighbourhood differ.
    high = ndimage.maximum_filter(samples.max(axis=1).reshape(bu.shape), size=3, mode="nearest")
    low = ndimage.minimum_filter(samples.min(axis=1).reshape(bu.shape), size=3, mode="nearest")
    mixed = high > low
    sel = np.flatnonzero(mixed.ravel())
    off = _fibonacci(fine)
    fine_samples = _evaluate(rig, board, pose, (centres[sel, None, :] + off).reshape(-1, 2), colours, chunk)
    box[sel] = fine_samples.reshape(sel.size, -1).mean(axis=1)
    image[v0 : v1 + 1, u0 : u1 + 1] = box.reshape(bu.shape)
    return degrade(image, blur_sigma, noise_sigma, seed)


def degrade(image: np.ndarray, blur_sigma: float = 0.0, noise_sigma: float = 0.0, seed: int = 0) -> np.ndarray:
    """Gaussian blur (std blur_sigma px), then additive Gaussian noise (std noise_sigma)."""
    if blur_sigma > 0:
        image = ndimage.gaussian_filter(image, blur_sigma, mode="nearest")
    if noise_sigma > 0:
        image = image + np.random.default_rng(seed).normal(0.0, noise_sigma, image.shape)
    return image


def _evaluate(rig, board, pose, pixels, colours, chunk):
    out = np.empty(pixels.shape[0])
    for start in range(0, pixels.shape[0], chunk):
        out[start : start + chunk] = board_colour(rig, board, pose, pixels[start : start + chunk], **colours)
    return out


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Quantise a 0..1 image to 8 bits (round to nearest, clipped)."""
    return np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)
