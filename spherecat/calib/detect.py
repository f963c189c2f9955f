"""Chessboard corners in images of a board reflected in the spherical mirror.

``detect_corners(image, board, rig)`` finds one board's inner corners in one image;
``detect_direct(image, board)`` does it for a direct view (the board seen by the camera
itself, for the intrinsics); ``detect_dataset(DIR)`` does it for every view of a
rendered set, or of a folder of photos (with a scene file, or with the board and
optionally a camera file and an initial mirror), and writes ``DIR/detections.json``;
``spherecat detect DIR`` is its command line (:func:`add_arguments`, :func:`run`).

Method
------
1. *Find.* :func:`cv2.findChessboardCornersSB` (flags EXHAUSTIVE on the image, then on
   a local-contrast version of it for unevenly lit boards, then NORMALIZE_IMAGE and
   ACCURACY: :data:`SB_ATTEMPTS`) on the horizontally flipped image: the mirror flips
   handedness, and the flipped image shows the board as a direct view would. The
   corners' x is un-flipped, u -> W - 1 - u (pixel centres at integers).
2. *Refine.* SB's own sub-pixel positions are biased under perspective and the
   mirror's shear (0.1-2.6 px). Every corner is re-refined on the original image with
   the symmetric method of :mod:`spherecat.calib.saddle`, with the edges' curvature fitted
   per corner where an F-test on the fit says the edges are bent
   (``curvature_level``: the mirror bends the board's lines, and a straight-edge
   model pulls the corners towards the mirror's image centre; where noise dominates,
   the term costs more precision than the bias it removes). Its
   window radius is ``window_scale`` x the local corner spacing (the smallest height
   of the grid cells around the corner), reduced where the mirror bends the edges so that their sagitta
   in the window stays below ``max_sagitta_px``, and clipped to [2, 10] px
   (:func:`window_radii`). Two passes: the first fits an illumination gradient per
   corner, which a quadratic map over the board smooths (:func:`illumination_field`);
   the second refines every corner with that map held fixed.
3. *Reject.* A corner is rejected when its refinement fails (REJECTED_REFINEMENT), when
   it moves more than ``max_move_px`` from SB's estimate (REJECTED_MOVED), or when it
   disagrees with its grid neighbours (REJECTED_GRID): a quadratic map from grid
   indices, fitted to the neighbours within two steps (the corner itself left out),
   must predict it within a tolerance widened by the prediction's leverage where the
   map extrapolates (:func:`grid_outliers`). With a rig the map is fitted to the
   residuals from a rigid board pose seen through the nominal rig, which are smooth
   (noise with an exact rig, a few px of slow drift with a nominal one); without one,
   to the pixels themselves, which the mirror bends more than a quadratic follows on
   boards close to it (up to 8 % of the spacing on the paper scene). Full-board
   detectors sometimes return a complete board with a corner cut by the mirror's edge
   6-11 px off; this catches it. The worst offender is removed first and the test
   repeated, so one bad corner does not condemn its neighbours.
4. *Recover.* A rejected corner is refined again from its neighbours' prediction and
   kept (flag PREDICTED) when it lands within the grid tolerance of it; repeated while
   corners come back. Where the mirror bends the board strongly, SB misplaces corners
   at the board's edge by 5-15 px; a corner the mirror's edge cuts stays rejected.

Ordering
--------
Corners are returned in board order, k = j*cols + i (:mod:`spherecat.scene.board`). SB's
order on the flipped image is one of the grid's symmetries away from it: the
candidates are the identity, the 180-degree turn, the two mirror-image orders (the
unflipped handedness) and, for square boards, their transposes. Each candidate is
judged by, in turn:

- *geometry* (needs a rig): :func:`spherecat.calib.resection.estimate_pose` with the nominal
  rig must fit (ok, RMS <= ``max_fit_rms_px``), and the fitted board must show its
  printed face (-z, see :mod:`spherecat.scene.board`) to every corner's reflected ray. A
  mirror-image order fits as well as the right one, with the board's back towards the
  mirror: that is what rejects it;
- *colour*: the squares' brightness must match the board's checker pattern, square
  (a, b) (a = floor(x/square), b = floor(y/square)) dark where
  :meth:`spherecat.scene.board.Board.is_dark` says so, the renderer's pattern. This
  separates the 180-degree turn of boards whose corner counts have an odd sum (9x6);
  for 8x6 it cannot;
- *canonical orientation* (needs a rig): the project's convention, R[1, 1] > 0 for the
  fitted pose (board y axis down in the camera frame), with a margin
  ``canonical_margin``. This separates the 180-degree turn of 8x6 boards.

``BoardDetection.ordering`` records the rules that decided: "flip" (the flip plus
geometry left one candidate), "flip+colour", "flip+canonical", or, without a rig,
"flip+colour" or "flip+unresolved" (the SB order after the flip, 180-degree turn not
resolved). When the rules leave no candidate, or more than one, the view is reported
not found ("ambiguous orientation", "no rigid board pose explains the corners", ...).

Photo folders. No truth is needed by any rule above: with a camera file and an initial
mirror (--camera, --init-center, --init-radius) they run as written, the initial mirror
being the nominal one. Without them the order is "flip+colour" or "flip+unresolved":
handedness from the flip, the 180-degree turn of an 8x6 board left as SB gives it.
The mirror calibration does not need it resolved (the turn is a rotation about the
board's normal: the same rigid board seen from the same side, with its origin at the
opposite corner); only poses compared with a truth would differ.

Direct views (:func:`detect_direct`). No flip (a direct view keeps the board's
handedness) and no rig; the candidates are judged by, in turn:

- *handedness*: the printed face looks at the camera, so the board's x and y axes,
  averaged over the grid, turn like the image's u and v (cross product > 0, v down);
  this removes the mirror-image orders;
- *colour*, as above (decides the 180-degree turn of 9x6 boards);
- *canonical orientation*: the board's y axis points down the image, its unit image
  direction's v component > ``canonical_margin``: the image counterpart of the mirror
  views' R[1, 1] > 0, decided without a pose. An 8x6 board held upside down is
  therefore reported in its 180-degree turn. For intrinsics this is harmless: every
  view has its own pose, and the turn is the same rigid board.

``ordering`` is then "direct", "direct+colour" or "direct+canonical".

Failure modes
-------------
Nothing about an image raises: a view without a usable board is a ``BoardDetection``
with ``found=False`` and a ``reason``. Wrong argument types or shapes raise ValueError.
Pixels follow OpenCV (centres at integer coordinates), in the camera's full image.
"""

from __future__ import annotations

import dataclasses
import enum
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from spherecat.cli import add_rig_arguments, camera_argument, command, mirror_argument
from spherecat.io import atomic
from spherecat.io.outputs import output_dir
from spherecat.scene.board import Board
from spherecat.calib.resection import estimate_pose
from spherecat.calib.saddle import SaddleStatus, refine_saddle
from spherecat.model.poses import Pose

DETECTIONS_FILE = "detections.json"
FORMAT = "spherecat.detections/1"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm")

#: findChessboardCornersSB attempts, in turn until one finds the board: (on the
#: local-contrast image?, flags). Plain EXHAUSTIVE is fast (0.1 s on a 1280x960 view)
#: and its corners are re-refined anyway; the lamp lights close boards so unevenly that
#: half the paper scene's views need the local-contrast image (:func:`_local_contrast`)
#: or NORMALIZE_IMAGE. ACCURACY (SB's up-sampled search, about 0.5 s) comes last.
SB_ATTEMPTS = (
    (False, cv2.CALIB_CB_EXHAUSTIVE),
    (True, cv2.CALIB_CB_EXHAUSTIVE),
    (False, cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE),
    (False, cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY | cv2.CALIB_CB_NORMALIZE_IMAGE),
)

#: Std of the windows (px) of the local-contrast image for SB.
LOCAL_CONTRAST_SIGMA = 8.0

#: Fewest usable corners for a quadratic illumination map (:func:`illumination_field`).
MIN_QUADRATIC_FIELD = 18

#: Window radius limits of the refinement, px.
MIN_HALF_WINDOW, MAX_HALF_WINDOW = 2.0, 10.0


class CornerFlag(enum.IntFlag):
    """Per-corner bits in ``BoardDetection.flags`` (uint8)."""

    DETECTED = 1  # findChessboardCornersSB returned it
    REFINED = 2  # the refinement converged; corners_px holds its result unless rejected
    REJECTED_REFINEMENT = 4  # the refinement failed (no X-junction, no convergence, window off the image)
    REJECTED_MOVED = 8  # refinement moved it more than max_move_px from SB's estimate
    REJECTED_GRID = 16  # inconsistent with its grid neighbours
    PREDICTED = 32  # SB's estimate was rejected; refined from its neighbours' prediction instead

    @classmethod
    def rejected(cls) -> "CornerFlag":
        """All REJECTED_* bits."""
        return cls.REJECTED_REFINEMENT | cls.REJECTED_MOVED | cls.REJECTED_GRID


@dataclass(frozen=True)
class DetectorSettings:
    """Tuning of :func:`detect_corners` (pixels unless stated).

    window_scale: refinement window radius / local corner spacing. max_sagitta_px:
        largest sagitta of the (curved) edges within the window, which caps the
        radius (the radius is then clipped to [2, 10] px). The refinement models the
        edges' curvature to second order (:mod:`spherecat.calib.saddle`), so the cap only
        guards against higher-order bending: on exact ray-traced images of the paper
        scene a cap of 0.1 px leaves a bias towards the mirror's centre of 0.0014 px
        and a mean error of 0.008 px, against 0.0035 and 0.024 px with a cap of
        0.005 px (small windows cost precision and gain nothing once the curvature
        is fitted), and recovers the mirror's radius and centre to 0.001 mm.
    max_move_px: largest accepted move from SB's estimate.
    grid_tol_px, grid_tol, grid_tol_fit: grid-consistency tolerance: with a rig,
        max(grid_tol_px, grid_tol_fit x the pose fit's RMS) on the residuals from the
        fitted pose (a nominal mirror that is off leaves smooth residuals of a few px);
        without one, max(grid_tol_px, grid_tol x local spacing) on the pixels.
    max_fit_rms_px: largest pose-fit RMS for an ordering to count as explained by a
        rigid board: a guard against garbage, generous because the rig is only
        nominal (with the paper mirror off by 13 mm and 0.8 %, the right order of the
        paper scene's close boards fits to 16 px).
    canonical_margin: |R[1, 1]| below this leaves the 180-degree turn ambiguous.
    colour_min: smallest checker-pattern score (-1..1) that decides by colour.
    curvature_level: level of the per-corner F-test that keeps the refinement's
        curvature term (:func:`spherecat.calib.saddle.refine_saddle`); None keeps it
        everywhere. Where the test keeps it, it is still dropped if it adds more
        variance to the corner than max_sagitta_px^2, the square of the largest bias
        it can remove (``curvature_max_bias``). The paper scene's Mitsuba renders need
        the term at most corners, where its effect (a few thousandths of a px) is small
        against the residuals of aliasing and render noise, so the test has little
        power there. Corner error mean / max / radial bias towards the mirror centre,
        px, clean renders (heavy noise: read noise 150 e-, exposure 0.3, blur 1.5 px,
        64 spp): kept everywhere 0.0188 / 0.102 / -0.0014 (0.096 / 0.95 / -0.015);
        test alone at 0.37: 0.0189 / 0.102 / -0.0020 (0.091 / 0.95 / -0.021);
        at 0.16: 0.0194 / 0.102 / -0.0033 (0.085 / 0.95 / -0.026);
        at 0.01: 0.0218 / 0.074 / -0.0095 (0.076 / 0.68 / -0.035);
        never (0.079 / 0.65 / -0.041); the default, 0.37 with the variance bound:
        0.0189 / 0.102 / -0.0020 (0.084 / 0.68). 0.37 (about e^-1: the term's mean
        square beats the noise's, F > 1) is the lowest of the levels measured that leaves
        the clean scene's corners and calibration as they were.
    """

    window_scale: float = 0.5
    max_sagitta_px: float = 0.1
    max_move_px: float = 3.0
    grid_tol: float = 0.1
    grid_tol_px: float = 0.75
    grid_tol_fit: float = 0.25
    max_fit_rms_px: float = 50.0
    canonical_margin: float = 0.1
    colour_min: float = 0.5
    curvature_level: float | None = 0.37

    def __post_init__(self) -> None:
        for name in ("window_scale", "max_sagitta_px", "max_move_px", "grid_tol", "grid_tol_px", "grid_tol_fit",
                     "max_fit_rms_px"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {value!r}")
        if not 0 <= self.canonical_margin < 1:
            raise ValueError(f"canonical_margin: must be in [0, 1), got {self.canonical_margin!r}")
        if not 0 < self.colour_min <= 1:
            raise ValueError(f"colour_min: must be in (0, 1], got {self.colour_min!r}")
        if self.curvature_level is not None and not 0 < self.curvature_level < 1:
            raise ValueError(f"curvature_level: must be in (0, 1) or None, got {self.curvature_level!r}")


@dataclass(frozen=True)
class BoardDetection:
    """One board in one image.

    found: the board was found and its corner order resolved.
    corners_px: (N, 2) float64 refined corners in board order (k = j*cols + i); NaN
        where rejected or not found.
    flags: (N,) uint8 :class:`CornerFlag` bits.
    reason: why the board was not found ('' when found).
    ordering: the rules that resolved the order (see the module docstring); '' when
        not found.
    n_found: number of usable corners (finite in corners_px).
    initial_px: (N, 2) SB's estimates in board order (NaN when not found).
    pose: the board pose fitted with the nominal rig for the chosen order (None
        without a rig or when not found); fit_rms_px its RMS (NaN then).
    """

    found: bool
    corners_px: np.ndarray
    flags: np.ndarray
    reason: str = ""
    ordering: str = ""
    n_found: int = 0
    initial_px: np.ndarray | None = None
    pose: Pose | None = None
    fit_rms_px: float = float("nan")

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: usable corners."""
        return np.isfinite(self.corners_px).all(axis=-1)


def _not_found(board: Board, reason: str) -> BoardDetection:
    return BoardDetection(
        found=False,
        corners_px=np.full((board.n, 2), np.nan),
        flags=np.zeros(board.n, dtype=np.uint8),
        reason=reason,
        initial_px=np.full((board.n, 2), np.nan),
    )


def _grey(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        # OpenCV's BGR(A) order, as cv2.imread gives it.
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        img = cv2.cvtColor(img if img.dtype in (np.uint8, np.uint16) else img.astype(np.float32), code)
    if img.ndim != 2:
        raise ValueError(f"image: expected (H, W) grey or (H, W, 3|4) colour, got shape {img.shape}")
    if img.dtype == bool or not np.issubdtype(img.dtype, np.number):
        raise ValueError(f"image: expected numeric pixels, got {img.dtype}")
    return img


def _to_uint8(img: np.ndarray) -> np.ndarray:
    """8-bit copy for SB: uint8 as is, anything else stretched from its range to 0..255."""
    if img.dtype == np.uint8:
        return img
    f = img.astype(np.float64)
    lo, hi = np.min(f), np.max(f)
    if not hi > lo:
        return np.zeros(img.shape, dtype=np.uint8)
    return np.clip(np.rint((f - lo) * (255.0 / (hi - lo))), 0, 255).astype(np.uint8)


def _has_contrast(img: np.ndarray) -> bool:
    """More than 8 grey levels (of 255, or the equivalent for uint16); floats: not constant."""
    span = float(np.max(img)) - float(np.min(img))
    return span >= {np.dtype(np.uint8): 8.0, np.dtype(np.uint16): 8.0 * 257.0}.get(img.dtype, np.finfo(float).tiny)


def _local_contrast(img: np.ndarray) -> np.ndarray:
    """8-bit image of (I - local mean) / local std, Gaussian windows of LOCAL_CONTRAST_SIGMA.

    A lamp lights a board unevenly; where its far squares are as dark as the
    background, SB finds the board in this image but not in the original.
    """
    f = img.astype(np.float64)
    mean = ndimage.gaussian_filter(f, LOCAL_CONTRAST_SIGMA)
    std = np.sqrt(ndimage.gaussian_filter((f - mean) ** 2, LOCAL_CONTRAST_SIGMA))
    z = (f - mean) / (std + 1e-6 * (np.abs(f).max() + 1.0))
    return np.clip(np.rint(128.0 + 50.0 * z), 0, 255).astype(np.uint8)


def _find_sb(img: np.ndarray, board: Board, flip: bool = True) -> np.ndarray | None:
    """SB's corners (rows, cols, 2) in the original image's pixels, in SB's order.

    img: the grey image. Tries :data:`SB_ATTEMPTS` on its 8-bit copy or its
    local-contrast version, each horizontally flipped when ``flip`` (mirror views).
    """
    images = {False: _to_uint8(img)}
    for local, flags in SB_ATTEMPTS:
        if local not in images:
            images[local] = _local_contrast(img)
        seen = np.ascontiguousarray(images[local][:, ::-1]) if flip else images[local]
        ok, corners = cv2.findChessboardCornersSB(seen, (board.cols, board.rows), flags=flags)
        if ok and corners is not None and corners.shape[0] == board.n:
            px = corners.reshape(board.rows, board.cols, 2).astype(np.float64)
            if flip:
                px[..., 0] = img.shape[1] - 1 - px[..., 0]
            return px
    return None


def local_spacing(grid: np.ndarray) -> np.ndarray:
    """(rows, cols) smallest height of the grid cells around each corner, px.

    grid: (rows, cols, 2) pixels (NaN allowed). The height of a cell (a parallelogram
    spanned by its two sides at the corner) is its distance between opposite sides;
    the other edges nearest to a corner are that far away.
    """
    rows, cols = grid.shape[:2]
    best = np.full((rows, cols), np.inf)
    for dr in (-1, 1):
        for dc in (-1, 1):
            r0, r1 = max(0, -dr), rows - max(0, dr)
            c0, c1 = max(0, -dc), cols - max(0, dc)
            p = grid[r0:r1, c0:c1]
            e1 = grid[r0:r1, c0 + dc : c1 + dc] - p
            e2 = grid[r0 + dr : r1 + dr, c0:c1] - p
            area = np.abs(e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0])
            with np.errstate(invalid="ignore", divide="ignore"):
                h = np.minimum(area / np.linalg.norm(e1, axis=-1), area / np.linalg.norm(e2, axis=-1))
            h = np.where(np.isfinite(h), h, np.inf)
            best[r0:r1, c0:c1] = np.minimum(best[r0:r1, c0:c1], h)
    return np.where(np.isfinite(best), best, np.nan)


def grid_curvature(grid: np.ndarray) -> np.ndarray:
    """(rows, cols) largest curvature (1/px) of the two grid lines through each corner.

    grid: (rows, cols, 2) pixels. The board's lines are straight; their images bend in
    the mirror. Along a line, the corner's offset from the chord of its two neighbours,
    perpendicular to it, is about kappa * (chord / 2)^2; end corners take their
    neighbour's value. NaN where it cannot be computed.
    """
    best = np.full(grid.shape[:2], np.nan)
    for axis in (0, 1):
        lines = np.moveaxis(grid, axis, 0)
        if lines.shape[0] < 3:
            continue
        mid = lines[:-2] - 2.0 * lines[1:-1] + lines[2:]
        chord = lines[2:] - lines[:-2]
        length = np.linalg.norm(chord, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            kappa = np.abs(mid[..., 0] * chord[..., 1] - mid[..., 1] * chord[..., 0]) / length / (length / 2.0) ** 2
        full = np.concatenate([kappa[:1], kappa, kappa[-1:]])
        best = np.fmax(best, np.moveaxis(full, 0, axis))
    return best


def grid_prediction(grid: np.ndarray, use: np.ndarray, r: int, c: int) -> tuple[np.ndarray, float]:
    """Corner (r, c) predicted from its grid neighbours: ((2,) pixel, leverage).

    A quadratic map (di, dj) -> (u, v) is fitted to the corners marked ``use`` within
    two grid steps (the corner itself left out; an affine map when fewer than 8
    neighbours support the quadratic) and evaluated at (0, 0). The leverage is the
    prediction's variance in units of one corner's noise variance: about 0.3 inside
    the grid, several at its corners, where the map extrapolates. NaN when fewer than
    4 neighbours pin the map down.
    """
    rows, cols = grid.shape[:2]
    r0, r1, c0, c1 = max(0, r - 2), min(rows, r + 3), max(0, c - 2), min(cols, c + 3)
    rr, cc = np.mgrid[r0:r1, c0:c1]
    sel = use[r0:r1, c0:c1] & ~((rr == r) & (cc == c))
    di, dj = (cc[sel] - c).astype(float), (rr[sel] - r).astype(float)
    quad = np.stack([np.ones_like(di), di, dj, di * di, di * dj, dj * dj], axis=-1)
    design = quad if di.size >= 8 and np.linalg.matrix_rank(quad) == 6 else quad[:, :3]
    if di.size < 4 or np.linalg.matrix_rank(design) < design.shape[1]:
        return np.full(2, np.nan), float("nan")
    coef = np.linalg.lstsq(design, grid[r0:r1, c0:c1][sel], rcond=None)[0]
    return coef[0], float(np.linalg.inv(design.T @ design)[0, 0])


def grid_outliers(field: np.ndarray, usable: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """(rows, cols) bool: corners inconsistent with their grid neighbours.

    field: (rows, cols, 2) the corners' pixels, or their residuals from a model.
    usable: (rows, cols) bool corners to test and to predict from.
    tol: (rows, cols) tolerance, px, before the leverage widening.
    Each usable corner is compared with :func:`grid_prediction` from the other usable
    corners; it is an outlier when the prediction misses by more than
    tol * sqrt(1 + leverage) (wider where the map extrapolates, at the grid's edges).
    The worst outlier is removed and the test repeated until none is left.
    """
    use = usable.copy()
    rejected = np.zeros_like(use)
    while True:
        worst, worst_rc = 1.0, None
        for r, c in zip(*np.nonzero(use)):
            pred, leverage = grid_prediction(field, use, r, c)
            if not np.isfinite(leverage):
                continue
            ratio = np.hypot(*(pred - field[r, c])) / (tol[r, c] * np.sqrt(1.0 + leverage))
            if ratio > worst:
                worst, worst_rc = ratio, (r, c)
        if worst_rc is None:
            return rejected
        use[worst_rc] = False
        rejected[worst_rc] = True


def illumination_field(points: np.ndarray, gradient: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(N, 2) illumination gradient at ``points``: a quadratic map of the pixel position.

    Fitted by least squares to the per-corner estimates ``gradient`` (N, 2) where ``ok``,
    once more without those off by more than 3 times the median deviation. Lighting
    varies smoothly over a board, while each corner's own estimate is noisy (its window
    is small). A lamp close to the board makes the relative gradient grad(E) / E
    (inverse square times cosine) vary non-linearly over it; an affine map leaves a
    per-corner gradient error that bends each board's grid quadratically, the very
    signal that gives the mirror's radius and centre: on Mitsuba renders of the paper
    scene (lamp 30-80 mm from the board) it biased the calibrated centre by 0.13 mm
    and the radius by 0.02 mm, against 0.02 and 0.006 mm with the quadratic map. With
    fewer than :data:`MIN_QUADRATIC_FIELD` usable corners the map is affine, with
    fewer than 6 zero (uniform lighting).
    """
    use = ok & np.isfinite(gradient).all(axis=-1) & np.isfinite(points).all(axis=-1)
    zeros = np.zeros_like(np.asarray(points, dtype=np.float64))
    if use.sum() < 6:
        return zeros
    pts = np.where(np.isfinite(points), points, 0.0)
    # Centred and scaled for the conditioning of the quadratic terms.
    mid = pts[use].mean(axis=0)
    x, y = ((pts - mid) / (np.abs(pts[use] - mid).max() + 1.0)).T
    design = np.c_[np.ones_like(x), x, y, x * x, x * y, y * y]
    if use.sum() < MIN_QUADRATIC_FIELD:
        design = design[:, :3]
    field = zeros
    for _ in range(2):
        if use.sum() < design.shape[1] * 2:
            return zeros
        coef = np.linalg.lstsq(design[use], gradient[use], rcond=None)[0]
        field = design @ coef
        miss = np.hypot(*(gradient - field).T)
        use &= miss <= 3.0 * np.median(miss[use]) + 1e-12
    return field


def _symmetries(board: Board) -> list[tuple[str, np.ndarray]]:
    """Candidate orders: (name, perm) with board corner k = SB corner perm[k]."""
    idx = np.arange(board.n).reshape(board.rows, board.cols)
    cands = [("identity", idx), ("turn180", idx[::-1, ::-1]), ("mirror_x", idx[:, ::-1]), ("mirror_y", idx[::-1, :])]
    if board.rows == board.cols:
        cands += [(name + "+transpose", g.T) for name, g in cands]
    return [(name, g.ravel()) for name, g in cands]


def checker_score(image: np.ndarray, board: Board, corners_px: np.ndarray) -> float:
    """How well the squares' brightness matches the checker pattern, -1..1.

    corners_px: (N, 2) corners in a candidate board order (NaN allowed). Each inner
    square, (i, j) to (i + 1, j + 1), is sampled around the mean of its four corners;
    +1 when every square expected light is brighter than every square expected dark
    (dark: ``board.is_dark(i, j)``), -1 for the opposite pattern, NaN when no square
    can be sampled.
    """
    g = corners_px.reshape(board.rows, board.cols, 2)
    centres = (g[:-1, :-1] + g[1:, :-1] + g[:-1, 1:] + g[1:, 1:]) / 4.0
    j, i = np.mgrid[0 : board.rows - 1, 0 : board.cols - 1]
    sign = np.where(board.is_dark(i, j), -1.0, 1.0)
    ok = np.isfinite(centres).all(axis=-1)
    if not ok.any():
        return float("nan")
    # Mean of a 3x3 px neighbourhood of each centre: robust to noise, far from the edges.
    du, dv = np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0])
    u = centres[ok][:, 0, None] + du.ravel()
    v = centres[ok][:, 1, None] + dv.ravel()
    values = ndimage.map_coordinates(image, [v.ravel(), u.ravel()], output=np.float64, order=1, mode="nearest")
    values = values.reshape(u.shape).mean(axis=1)
    dev = values - values.mean()
    scale = np.abs(dev).mean()
    # A flat image leaves only rounding noise, which decides nothing.
    if not scale > 1e-6 * np.abs(values).max():
        return float("nan")
    return float(np.mean(sign[ok] * dev) / scale)


@dataclass
class _Candidate:
    name: str
    perm: np.ndarray
    colour: float
    estimate: object = None
    front: bool = False
    r11: float = float("nan")


def _fit_candidate(cand: _Candidate, rig, board: Board, corners: np.ndarray, usable: np.ndarray) -> None:
    est = estimate_pose(rig, board, corners, mask=usable)
    cand.estimate = est
    if est.pose is None:
        return
    rays = rig.backproject(corners[usable])
    normal = est.pose.R[:, 2]
    ok = np.asarray(rays.valid, dtype=bool)
    cand.front = bool(ok.any() and np.all(rays.direction[ok] @ normal > 0))
    cand.r11 = float(est.pose.R[1, 1])


def resolve_ordering(
    image: np.ndarray,
    board: Board,
    sb_corners: np.ndarray,
    usable: np.ndarray,
    rig=None,
    settings: DetectorSettings = DetectorSettings(),
) -> tuple[np.ndarray | None, str, str, object]:
    """Pick the board order of corners given in SB's order (after the flip).

    sb_corners: (N, 2) pixels in SB's order; usable: (N,) bool corners to use.
    Returns (perm, ordering, reason, estimate): board corner k = SB corner perm[k], the
    rules that decided, '' or why nothing could be decided (perm None), and the
    PoseEstimate of the chosen order (None without a rig).
    """
    cands = [_Candidate(name, perm, checker_score(image, board, np.where(usable[perm, None], sb_corners[perm], np.nan)))
             for name, perm in _symmetries(board)]
    rules = ["flip"]
    if rig is None:
        # No geometry: trust the flip for handedness; only the 180-degree turn remains
        # (for square boards, the quarter turns are not considered).
        survivors = [c for c in cands if c.name in ("identity", "turn180")]
    else:
        for c in cands:
            _fit_candidate(c, rig, board, sb_corners[c.perm], usable[c.perm])
        fitted = [c for c in cands if c.estimate.ok and c.estimate.rms_px <= settings.max_fit_rms_px]
        if not fitted:
            best = min((c.estimate.rms_px for c in cands if np.isfinite(c.estimate.rms_px)), default=np.nan)
            msgs = sorted({c.estimate.message for c in cands if not c.estimate.ok})
            detail = f"best RMS {best:.2f} px" + (f"; {msgs[0]}" if msgs else "")
            return None, "", f"no rigid board pose explains the corners ({detail})", None
        survivors = [c for c in fitted if c.front]
        if not survivors:
            return None, "", "every fitted board pose shows the board's back to the mirror", None

    scores = np.array([c.colour for c in survivors])
    if len(survivors) > 1 and np.nanmax(scores, initial=-np.inf) >= settings.colour_min:
        decided = [c for c in survivors if c.colour >= settings.colour_min]
        if len(decided) < len(survivors):
            survivors = decided
            rules.append("colour")
    if len(survivors) > 1:
        if rig is None:
            pick = next(c for c in survivors if c.name == "identity")
            return pick.perm, "flip+unresolved", "", None
        canonical = [c for c in survivors if c.r11 > settings.canonical_margin]
        if len(canonical) == 1:
            survivors = canonical
            rules.append("canonical")
    if len(survivors) != 1:
        detail = ", ".join(f"{c.name}: R[1,1]={c.r11:+.2f}" for c in survivors)
        return None, "", f"ambiguous orientation ({detail})", None
    pick = survivors[0]
    return pick.perm, "+".join(rules), "", pick.estimate


def window_radii(grid: np.ndarray, spacing: np.ndarray, settings: DetectorSettings) -> np.ndarray:
    """(N,) refinement window radius per corner, px.

    ``window_scale`` x the local spacing, but small enough that the edges' sagitta
    within the window, kappa h^2 / 2 (:func:`grid_curvature`), stays below
    ``max_sagitta_px``: what the refinement's second-order curvature model leaves
    out grows with the window.
    Clipped to [MIN_HALF_WINDOW, MAX_HALF_WINDOW].
    """
    with np.errstate(divide="ignore"):
        bend = np.sqrt(2.0 * settings.max_sagitta_px / grid_curvature(grid))
    half = np.clip(np.fmin(settings.window_scale * spacing, bend), MIN_HALF_WINDOW, MAX_HALF_WINDOW)
    return np.where(np.isfinite(half), half, MIN_HALF_WINDOW).ravel()


def _refine(img: np.ndarray, start: np.ndarray, half: np.ndarray, settings: DetectorSettings):
    """Two-pass refinement: (SaddleRefinement, (N, 2) illumination field).

    Pass 1 fits an illumination gradient per corner, only to map it over the board
    (:func:`illumination_field`); pass 2 refines every corner from SB's estimate with
    that map held fixed.
    """
    first = refine_saddle(img, start, half, max_shift=settings.max_move_px, curved=True)
    field = illumination_field(start, first.gradient, first.ok)
    fit = refine_saddle(img, start, half, max_shift=settings.max_move_px, gradient=field, curved=True,
                        curvature_level=settings.curvature_level, curvature_max_bias=settings.max_sagitta_px)
    return fit, field


def _pose_model(rig, board: Board, points: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray | None, float]:
    """The corners' model pixels (N, 2) from a rigid board pose fitted to them, and its RMS.

    points: (N, 2) in SB's order. Every order SB can return is a symmetry of the grid,
    so the same point set, which a rigid pose (front or back towards the mirror) fits
    equally well: the fit needs no resolved order. It is made twice, the second time
    without corners off by more than max(3 px, 5 x the median). (None, NaN) without a
    rig, when the fit fails, or when the pose cannot see a usable corner.
    """
    if rig is None:
        return None, float("nan")
    est = estimate_pose(rig, board, points, mask=ok)
    if est.pose is None or not np.isfinite(est.rms_px):
        return None, float("nan")
    res = est.residuals_px
    keep = ok & np.isfinite(res) & (res <= max(3.0, 5.0 * np.nanmedian(res)))
    if keep.sum() < ok.sum():
        again = estimate_pose(rig, board, points, mask=keep)
        if again.pose is not None and np.isfinite(again.rms_px):
            est = again
    model = rig.project(est.pose.transform(board.points)).pixels
    if not np.isfinite(model[ok]).all():
        return None, float("nan")
    return model, float(np.sqrt(np.nanmean(est.residuals_px[keep] ** 2)))


def _recover(img, corners, usable, model, tol, half, field, settings) -> dict[int, np.ndarray]:
    """Corners that SB misplaced, found again from their neighbours' prediction.

    Each unusable corner is refined again from its prediction, model + the
    :func:`grid_prediction` of the residual field (corners - model), within
    max_move_px of it, and kept when it lands within the grid tolerance of the
    prediction. Returns {corner index: pixel}. A corner the mirror's edge cuts fails
    the refinement again and stays rejected.
    """
    shape = tol.shape
    resid = (corners - model).reshape(shape + (2,))
    use = usable.reshape(shape)
    todo, predictions, leverages = [], [], []
    for k in np.flatnonzero(~usable & np.isfinite(model).all(axis=-1)):
        r, c = divmod(int(k), shape[1])
        pred, leverage = grid_prediction(resid, use, r, c)
        if np.isfinite(leverage):
            todo.append(k)
            predictions.append(model[k] + pred)
            leverages.append(leverage)
    if not todo:
        return {}
    todo = np.array(todo)
    again = refine_saddle(img, np.array(predictions), half[todo], max_shift=settings.max_move_px, gradient=field[todo],
                          curved=True, curvature_level=settings.curvature_level,
                          curvature_max_bias=settings.max_sagitta_px)
    reach = tol.ravel()[todo] * np.sqrt(1.0 + np.array(leverages))
    keep = again.ok & (np.hypot(*(again.points - predictions).T) <= reach)
    return {int(k): again.points[i] for i, k in enumerate(todo) if keep[i]}


@dataclass(frozen=True)
class _Corners:
    """Refined corners in SB's order, before the order is resolved (N = board.n).

    img: the grey image as float64; corners: (N, 2) px, NaN where unusable; usable:
    (N,) bool; flags: (N,) uint8 :class:`CornerFlag` bits; start: (N, 2) SB's estimates.
    """

    img: np.ndarray
    corners: np.ndarray
    usable: np.ndarray
    flags: np.ndarray
    start: np.ndarray


def _find_corners(image, board: Board, rig, size, settings: DetectorSettings, flip: bool):
    """Steps 1-4 of the module docstring: a :class:`_Corners`, or a not-found BoardDetection.

    rig: the nominal rig for the grid check's pose model, or None (the pixels
    themselves are checked). size: the camera's (width, height) to check the image
    against, or None. flip: find on the horizontally flipped image (mirror views).
    """
    if not isinstance(board, Board):
        raise ValueError(f"board: expected a spherecat.scene.board.Board, got {type(board).__name__}")
    img = _grey(image)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        return _not_found(board, f"image is {img.shape[1]}x{img.shape[0]} px, the camera's is {size[0]}x{size[1]}")
    if img.dtype.kind == "f" and not np.isfinite(img).all():
        return _not_found(board, "image has non-finite pixels")
    if not _has_contrast(img):
        return _not_found(board, "image has no contrast")

    grid = _find_sb(img, board, flip)
    if grid is None:
        return _not_found(board, "no chessboard found (findChessboardCornersSB)")
    spacing = local_spacing(grid)
    half = window_radii(grid, spacing, settings)
    start = grid.reshape(-1, 2)
    img = img.astype(np.float64)
    fit, field = _refine(img, start, half, settings)

    moved = fit.status == SaddleStatus.LEFT_WINDOW
    flags = np.full(board.n, int(CornerFlag.DETECTED), dtype=np.uint8)
    flags[fit.ok] |= np.uint8(CornerFlag.REFINED)
    flags[moved] |= np.uint8(CornerFlag.REJECTED_MOVED)
    flags[~fit.ok & ~moved] |= np.uint8(CornerFlag.REJECTED_REFINEMENT)
    # The grid check works on the residuals from a rigid board pose seen through the
    # nominal rig when there is one: the mirror's distortion, which a local quadratic
    # follows only to a few px on boards close to the mirror, is then gone.
    shape = (board.rows, board.cols)
    model, fit_rms = _pose_model(rig, board, fit.points, fit.ok)
    if model is None:
        model = np.zeros((board.n, 2))
        tol = np.maximum(settings.grid_tol * spacing, settings.grid_tol_px)
    else:
        tol = np.full(shape, max(settings.grid_tol_px, settings.grid_tol_fit * fit_rms))
    outliers = grid_outliers((fit.points - model).reshape(shape + (2,)), fit.ok.reshape(shape), tol).ravel()
    flags[outliers] |= np.uint8(CornerFlag.REJECTED_GRID)
    usable = fit.ok & ~outliers
    corners = np.where(usable[:, None], fit.points, np.nan)
    # Each corner found again improves its neighbours' predictions: repeat while it helps.
    while recovered := _recover(img, corners, usable, model, tol, half, field, settings):
        for k, point in recovered.items():
            corners[k] = point
            usable[k] = True
            flags[k] = CornerFlag.DETECTED | CornerFlag.REFINED | CornerFlag.PREDICTED
    return _Corners(img, corners, usable, flags, start)


def _ordered(board: Board, found: _Corners, perm, ordering: str, reason: str, estimate) -> BoardDetection:
    """The BoardDetection of ``found`` put in board order by ``perm`` (None: not found, ``reason``)."""
    if perm is None:
        return _not_found(board, reason)
    corners = found.corners[perm]
    return BoardDetection(
        found=True,
        corners_px=corners,
        flags=found.flags[perm],
        reason="",
        ordering=ordering,
        n_found=int(np.isfinite(corners).all(axis=-1).sum()),
        initial_px=found.start[perm],
        pose=None if estimate is None else estimate.pose,
        fit_rms_px=float("nan") if estimate is None else float(estimate.rms_px),
    )


def detect_corners(image, board: Board, rig=None, settings: DetectorSettings | None = None) -> BoardDetection:
    """Find ``board``'s inner corners in ``image``, a view of the board in the mirror
    (see the module docstring).

    image: (H, W) grey or (H, W, 3|4) BGR(A) array, uint8, uint16 or float (any range).
    board: the board (inner corner counts, square size).
    rig: the nominal rig (sc.Rig) for the orientation rules and the image-size check;
        None skips them (the 180-degree turn of 8x6 boards then stays unresolved).
    settings: :class:`DetectorSettings` (defaults when None).
    Returns a :class:`BoardDetection`; never raises for what the image shows.
    """
    settings = DetectorSettings() if settings is None else settings
    found = _find_corners(image, board, rig, None if rig is None else rig.camera.size, settings, flip=True)
    if isinstance(found, BoardDetection):
        return found
    return _ordered(board, found, *resolve_ordering(found.img, board, found.corners, found.usable, rig, settings))


def direct_ordering(image: np.ndarray, board: Board, sb_corners: np.ndarray, usable: np.ndarray,
                    settings: DetectorSettings = DetectorSettings()) -> tuple[np.ndarray | None, str, str]:
    """Pick the board order of a direct view's corners, given in SB's order (no flip).

    Needs no camera, mirror or truth. Returns (perm, ordering, reason) as
    :func:`resolve_ordering` does, by the module docstring's rules for direct views:
    handedness from the image (the printed face looks at the camera), then colour, then
    the board's y axis down the image.
    """
    g = np.where(usable[:, None], sb_corners, np.nan).reshape(board.rows, board.cols, 2)
    cands = []
    for name, perm in _symmetries(board):
        grid = g.reshape(-1, 2)[perm].reshape(board.rows, board.cols, 2)
        ex = np.nanmean((grid[:, 1:] - grid[:, :-1]).reshape(-1, 2), axis=0)
        ey = np.nanmean((grid[1:] - grid[:-1]).reshape(-1, 2), axis=0)
        if ex[0] * ey[1] - ex[1] * ey[0] > 0:  # (u right, v down): the printed face, not its mirror image
            colour = checker_score(image, board, grid.reshape(-1, 2))
            cands.append((name, perm, colour, ey[1] / np.hypot(*ey)))
    rules = ["direct"]
    if len(cands) > 1 and max((c[2] for c in cands), default=-np.inf) >= settings.colour_min:
        decided = [c for c in cands if c[2] >= settings.colour_min]
        if len(decided) < len(cands):
            cands, rules = decided, rules + ["colour"]
    if len(cands) > 1:
        down = [c for c in cands if c[3] > settings.canonical_margin]
        if len(down) == 1:
            cands, rules = down, rules + ["canonical"]
    if len(cands) != 1:
        detail = ", ".join(f"{c[0]}: y axis {c[3]:+.2f} down the image" for c in cands) or "no candidate"
        return None, "", f"ambiguous orientation ({detail})"
    return cands[0][1], "+".join(rules), ""


def detect_direct(image, board: Board, size=None, settings: DetectorSettings | None = None) -> BoardDetection:
    """Find ``board``'s inner corners in a direct view: the board seen by the camera
    itself, no mirror (the views that calibrate the intrinsics).

    Steps 1-4 of the module docstring without the flip (a direct view keeps the board's
    handedness) and without a rig (the grid check works on the pixels), then
    :func:`direct_ordering`. image, board, settings: as :func:`detect_corners`; size: the
    camera's (width, height) to check the image against, or None. ``pose`` is None.
    """
    settings = DetectorSettings() if settings is None else settings
    found = _find_corners(image, board, None, size, settings, flip=False)
    if isinstance(found, BoardDetection):
        return found
    return _ordered(board, found, *direct_ordering(found.img, board, found.corners, found.usable, settings), None)


# --------------------------------------------------------------------------- datasets


@dataclass(frozen=True)
class ViewDetection:
    """One view of a dataset: its ids and :class:`BoardDetection` fields, plus timing.

    corners_px, initial_px: (N, 2) px, NaN where rejected or not found; flags: (N,)
    uint8 :class:`CornerFlag` bits; pose: nominal-rig pose of the chosen order or None;
    time_s: wall time of reading and detecting the view.
    """

    id: str
    image: str
    found: bool
    reason: str
    ordering: str
    n_found: int
    corners_px: np.ndarray
    flags: np.ndarray
    initial_px: np.ndarray
    pose: Pose | None
    fit_rms_px: float
    time_s: float


@dataclass(frozen=True)
class Detections:
    """Every view of a dataset, as written to (or read from) ``detections.json``.

    source: the truth.json or scene file that gave the camera, board and nominal mirror.
    path: the detections.json file. settings: the detector settings used.
    """

    board: Board
    views: tuple[ViewDetection, ...]
    source: str
    path: Path | None
    settings: dict

    @property
    def n_found(self) -> int:
        """Number of views whose board was found."""
        return sum(v.found for v in self.views)


@dataclass(frozen=True)
class Nominal:
    """What a detection or calibration knows of the rig before the fit.

    board: the board. camera: the camera, or None (a photo folder without --camera).
    mirror: the nominal (or initial) mirror, or None. source: where they came from.
    """

    board: Board
    camera: object | None
    mirror: object | None
    source: str

    @property
    def rig(self):
        """The nominal rig, or None without a camera or a mirror."""
        from spherecat.model.rig import Rig

        return None if self.camera is None or self.mirror is None else Rig(self.camera, self.mirror)


def nominal(directory: Path, truth=None, scene=None, camera=None, board: Board | None = None,
            mirror=None) -> Nominal:
    """The board, camera and nominal mirror of DIR, from the first of these that has them:

    the arguments (``camera`` a Camera, e.g. from a ``--camera`` file; ``mirror`` a
    SphericalMirror, e.g. from --init-center/--init-radius), the scene file ``scene``,
    ``truth`` (DIR/truth.json, read, or None). A folder of photos has neither file:
    ``board`` is then required, the camera and mirror are optional. A ``board`` that
    contradicts the scene's or the truth's is an error: the detections would be of
    another board.
    """
    from spherecat.render.truth import TRUTH_FILE
    from spherecat.scene.scenefile import load_scene

    if scene is not None:
        known, source = load_scene(scene), str(scene)
    elif truth is not None:
        known, source = truth, str(directory / TRUTH_FILE)
    elif board is None:
        raise ValueError(f"{directory}: no {TRUTH_FILE}; for a folder of photos give the board "
                         "(--board COLSxROWSxSQUARE, e.g. 8x6x12), or a scene file (--scene SCENE)")
    else:
        return Nominal(board, camera, mirror, "command line")
    if board is not None and board != known.board:
        raise ValueError(f"--board: {board.spec} is not the board of {source} ({known.board.spec})")
    return Nominal(known.board, known.camera if camera is None else camera,
                   known.mirror if mirror is None else mirror, source)


def view_list(directory: Path, truth_views=None):
    """[(id, image name)]: the truth's views (``truth_views``), or every image file of DIR
    in name order, each view's id its file stem (two files with one stem: ValueError)."""
    from spherecat.render.truth import CONTACT_SHEET

    if truth_views is not None:
        return [(v.id, v.image) for v in truth_views]
    files = sorted(p for p in directory.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and p.name != CONTACT_SHEET)
    views = [(p.stem, p.name) for p in files]
    _reject_duplicates(views, lambda view_id, names: f"{directory}: {' and '.join(names)} both give view id "
                                                     f"{view_id!r}; rename or remove all but one")
    return views


def _reject_duplicates(views, message) -> None:
    """ValueError(message(id, [image names])) for the first view id listed more than once.

    views: [(id, image name)]. Two views with one id would count twice in the
    calibration and share one pose.
    """
    names: dict[str, list[str]] = {}
    for view_id, image in views:
        names.setdefault(view_id, []).append(image)
    for view_id, images in names.items():
        if len(images) > 1:
            raise ValueError(message(view_id, images))


def _read_image(path: Path) -> tuple[np.ndarray | None, str]:
    """(image, '') as cv2.imread gives it (IMREAD_UNCHANGED), or (None, why not).

    The bytes are read here and decoded with OpenCV's logging silenced, so that a
    missing or damaged file is this view's reason instead of OpenCV's findDecoder or
    decoder warnings on stderr.
    """
    if not path.is_file():
        return None, "image file is missing" if not path.exists() else "image path is not a file"
    try:
        data = path.read_bytes()
    except OSError as exc:
        return None, f"cannot read the image file ({exc.strerror or exc})"
    if not data:
        return None, "cannot read the image file (it is empty)"
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    finally:
        cv2.utils.logging.setLogLevel(level)
    if image is None:
        return None, "cannot read the image file (not an image OpenCV decodes, or damaged)"
    return image, ""


def _detect_file(path: Path, board: Board, rig, settings: DetectorSettings, camera=None) -> BoardDetection:
    image, reason = _read_image(path)
    if image is None:
        return _not_found(board, reason)
    if camera is not None and (image.shape[1], image.shape[0]) != tuple(camera.size):
        return _not_found(board, f"image is {image.shape[1]}x{image.shape[0]} px, the camera's is "
                                 f"{camera.width}x{camera.height}")
    try:
        return detect_corners(image, board, rig, settings)
    except ValueError as exc:  # an image the detector cannot take (e.g. 2 channels)
        return _not_found(board, f"unusable image: {exc}")


def _pixels_json(px: np.ndarray) -> list:
    return [[float(u), float(v)] if np.isfinite(u) and np.isfinite(v) else None for u, v in px]


def _view_json(view: ViewDetection) -> dict:
    return {
        "id": view.id, "image": view.image, "found": view.found, "reason": view.reason,
        "ordering": view.ordering, "n_found": view.n_found,
        "corners_px": _pixels_json(view.corners_px),
        "flags": [int(f) for f in view.flags],
        "initial_px": _pixels_json(view.initial_px),
        "pose": None if view.pose is None else {"rvec": view.pose.rvec, "tvec": view.pose.tvec},
        "fit_rms_px": view.fit_rms_px, "time_s": view.time_s,
    }


def detect_dataset(directory, scene=None, progress: bool = True, settings: DetectorSettings | None = None, *,
                   camera=None, board: Board | None = None, mirror=None) -> Detections:
    """Detect the board in every view of ``directory`` and write ``detections.json``.

    directory: a rendered set (its truth.json gives the camera, board, nominal mirror
        and view list), or a folder of photos: every image file, in name order, each
        view's id its file stem.
    scene: a scene file (TOML) whose camera, board and mirror (nominal) to use.
    camera, board, mirror: a Camera, Board and nominal SphericalMirror that replace the
        truth's or the scene's (see :func:`nominal`); a folder of photos needs the board.
        The nominal rig (camera and mirror) gives the orientation rules of the module
        docstring. Without it (a photo folder without a camera file or an initial
        mirror) handedness comes from the flip and the 180-degree turn of a board whose
        corner counts have an even sum (8x6) stays unresolved ("flip+unresolved", SB's
        order after the flip). A mirror calibration does not need it resolved: the turn
        is a rotation about the board's normal, the same rigid board seen from the same
        side, so only the board frame's origin differs; poses compared with a truth do.
        With a camera alone the image size is still checked.
    progress: show a progress bar on stderr.
    settings: :class:`DetectorSettings` (defaults when None).

    A view that cannot be read or whose board is not found is recorded with its reason;
    nothing about one view stops the run. Raises ValueError when the folder, the truth
    file or the scene file is unusable. ``detections.json`` (format :data:`FORMAT`) is
    written atomically; see :func:`load_detections`.
    """
    doc, result = _detect_views(directory, scene, progress, settings, camera=camera, board=board, mirror=mirror)
    atomic.write_json(result.path, doc)
    return result


def _detect_views(directory, scene, progress: bool, settings: DetectorSettings | None, *, camera=None,
                  board=None, mirror=None) -> tuple[dict, Detections]:
    """Detect every view of ``directory`` (see :func:`detect_dataset`) without writing:
    (the detections.json document, the Detections with the path it is meant for)."""
    from tqdm import tqdm

    from spherecat.render.truth import TRUTH_FILE, load_truth

    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"{directory}: not a folder")
    settings = DetectorSettings() if settings is None else settings
    truth = load_truth(directory / TRUTH_FILE) if (directory / TRUTH_FILE).is_file() else None
    known = nominal(directory, truth, scene, camera, board, mirror)
    views = view_list(directory, None if truth is None else truth.views)
    board, rig = known.board, known.rig
    started = time.perf_counter()
    results = []
    for view_id, image in tqdm(views, desc="detect", unit="view", disable=not progress, file=sys.stderr):
        t0 = time.perf_counter()
        det = _detect_file(directory / image, board, rig, settings, known.camera)
        results.append(ViewDetection(
            id=view_id, image=image, found=det.found, reason=det.reason, ordering=det.ordering,
            n_found=det.n_found, corners_px=det.corners_px, flags=det.flags, initial_px=det.initial_px,
            pose=det.pose, fit_rms_px=det.fit_rms_px, time_s=time.perf_counter() - t0,
        ))
    out = directory / DETECTIONS_FILE
    cam, mir = known.camera, known.mirror
    doc = {
        "format": FORMAT,
        "source": known.source,
        "board": {"cols": board.cols, "rows": board.rows, "square": board.square, "border": board.border},
        "camera": None if cam is None else {"width": cam.width, "height": cam.height},
        "mirror": None if mir is None else {"center": mir.center, "radius": mir.radius},
        "settings": dataclasses.asdict(settings),
        "flag_bits": {flag.name: int(flag) for flag in CornerFlag},
        "n_views": len(results),
        "n_found": sum(r.found for r in results),
        "time_s": time.perf_counter() - started,
        "views": [_view_json(r) for r in results],
    }
    return doc, Detections(board=board, views=tuple(results), source=known.source, path=out,
                           settings=doc["settings"])


#: A pixel farther than this many image sizes outside the image is refused on load: no
#: lens or mirror images a board there, and such values (1e300) overflow the fit.
MAX_IMAGE_SIZES_OUTSIDE = 100


def _pixels_array(value, n: int, where: str, size=None) -> np.ndarray:
    """(n, 2) pixels of a list of [u, v] pairs or nulls (a null, or a NaN pair, is a corner
    not found). ``size``: (width, height) px of the image, bounding the pixels (see
    MAX_IMAGE_SIZES_OUTSIDE); ValueError ``where[k]: problem``."""
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{where}: expected a list of {n} [u, v] pairs or nulls")
    try:
        px = np.array([[np.nan, np.nan] if p is None else [float(p[0]), float(p[1])] for p in value])
    except (TypeError, ValueError, IndexError):
        raise ValueError(f"{where}: expected [u, v] pairs or nulls") from None
    lo, hi = (-np.inf, np.inf) if size is None else (-MAX_IMAGE_SIZES_OUTSIDE * max(size),
                                                      (MAX_IMAGE_SIZES_OUTSIDE + 1) * max(size))
    for k, p in enumerate(px):
        if np.isnan(p).all():
            continue
        if not np.isfinite(p).all():
            raise ValueError(f"{where}[{k}]: [{p[0]}, {p[1]}] is not a finite pixel (null marks a corner not found)")
        if np.any((p < lo) | (p > hi)):
            raise ValueError(f"{where}[{k}]: [{p[0]:.6g}, {p[1]:.6g}] px lies more than {MAX_IMAGE_SIZES_OUTSIDE} "
                             f"image sizes ({size[0]} x {size[1]} px) outside the image")
    return px


def _image_size(camera, where: str):
    """(width, height) px of detections.json's ``camera``, or None when absent."""
    if camera is None:
        return None
    try:
        size = (camera["width"], camera["height"])
    except (TypeError, KeyError):
        raise ValueError(f"{where}: expected an object with width and height, got {camera!r}") from None
    if not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in size):
        raise ValueError(f"{where}: width and height must be integers > 0, got {size}")
    return size


def load_detections(path) -> Detections:
    """Read ``detections.json`` (``path`` is the file or its folder).

    Raises ValueError naming the file and the field (``file: field: problem``) when it
    is unreadable or malformed, or lists one view id more than once.
    """
    import json

    path = Path(path)
    if path.is_dir():
        path = path / DETECTIONS_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read detections: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object (a {FORMAT} file), got a JSON {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise ValueError(f"{path}: format: expected {FORMAT!r}, got {data.get('format')!r}")
    b = data.get("board")
    if not isinstance(b, dict):
        raise ValueError(f"{path}: board: expected an object with cols, rows, square, got {b!r}")
    try:
        board = Board(cols=b.get("cols"), rows=b.get("rows"), square=b.get("square"), border=b.get("border", 1.0))
    except ValueError as exc:
        raise ValueError(f"{path}: board.{exc}") from None
    if not isinstance(data.get("views"), list):
        raise ValueError(f"{path}: views: expected a list of views, got {data.get('views')!r}")
    size = _image_size(data.get("camera"), f"{path}: camera")
    views = tuple(_view_from_json(v, board, f"{path}: views[{i}]", size) for i, v in enumerate(data["views"]))
    _reject_duplicates([(v.id, f"views[{i}]") for i, v in enumerate(views)],
                       lambda view_id, where: f"{path}: views: view id {view_id!r} is listed more than once "
                                              f"({', '.join(where)})")
    return Detections(board=board, views=views, source=str(data.get("source", "")), path=path,
                      settings=dict(data.get("settings", {})))


def _view_from_json(v, board: Board, where: str, size=None) -> ViewDetection:
    """One ``views[i]`` entry of detections.json; ``size`` (width, height) px bounds its
    pixels; ValueError starting with ``where``."""
    if not isinstance(v, dict):
        raise ValueError(f"{where}: expected an object, got {v!r}")
    missing = [key for key in ("id", "image", "found", "reason", "ordering", "n_found", "flags", "corners_px",
                               "initial_px", "time_s") if key not in v]
    if missing:
        raise ValueError(f"{where}: missing field {missing[0]!r}")
    if not isinstance(v["found"], bool):
        raise ValueError(f"{where}.found: expected true or false, got {v['found']!r}")
    corners = _pixels_array(v["corners_px"], board.n, f"{where}.corners_px", size)
    initial = _pixels_array(v["initial_px"], board.n, f"{where}.initial_px", size)
    flags = v["flags"]
    if (not isinstance(flags, list) or len(flags) != board.n
            or not all(isinstance(f, int) and not isinstance(f, bool) and 0 <= f <= 255 for f in flags)):
        raise ValueError(f"{where}.flags: expected {board.n} integers in 0..255")
    try:
        pose = None if v.get("pose") is None else Pose(v["pose"]["rvec"], v["pose"]["tvec"])
        rms = v.get("fit_rms_px")
        return ViewDetection(
            id=str(v["id"]), image=str(v["image"]), found=bool(v["found"]), reason=str(v["reason"]),
            ordering=str(v["ordering"]), n_found=int(v["n_found"]), corners_px=corners,
            flags=np.array(flags, dtype=np.uint8), initial_px=initial, pose=pose,
            fit_rms_px=float("nan") if rms is None else float(rms), time_s=float(v["time_s"]),
        )
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"{where}: malformed view: {exc!r}") from None


# ------------------------------------------------------------------------ command line


def add_arguments(parser) -> None:
    """Arguments of ``spherecat detect``."""
    parser.add_argument("dir", metavar="DIR", help="a rendered set (with truth.json), or a folder of photos "
                        "(images only, taken in name order; with --board, or --scene)")
    parser.add_argument("--scene", metavar="SCENE", default=None,
                        help="scene file giving the camera, board and nominal mirror (for a folder of real images)")
    add_rig_arguments(parser, what="the nominal mirror of the orientation rules; without it and --camera an 8x6 "
                      "board's 180-degree turn stays unresolved, which the mirror calibration does not mind")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


@command("detect")
def run(args) -> int:
    """``spherecat detect DIR``: write DIR/detections.json.

    Exit codes: 0 when at least one board was found and the file written; 1 when no
    board was found (the file is still written, with every view's reason) or when an
    existing detections.json found more boards than this run (it is kept, and the
    message says so); 2 for unusable input or an unwritable DIR/detections.json.
    """
    output_dir(args.dir, files=[DETECTIONS_FILE], what="DIR")
    camera, mirror = camera_argument(args), mirror_argument(args)
    doc, result = _detect_views(args.dir, scene=args.scene, progress=not args.quiet, settings=None, camera=camera,
                                board=args.board, mirror=mirror)
    corners = sum(v.n_found for v in result.views)
    summary = f"{result.n_found}/{len(result.views)} boards found, {corners} corners"
    for v in result.views:
        if not v.found:
            print(f"  {v.id}: not found: {v.reason}")
    previous = _previous_found(result.path)
    if previous is not None and previous[0] > result.n_found:
        print(f"spherecat detect: {result.path}: kept, it has {previous[0]}/{previous[1]} boards found and this run "
              f"{summary}; remove it to replace it", file=sys.stderr)
        return 1
    atomic.write_json(result.path, doc)
    print(f"{summary}; wrote {result.path}")
    if result.n_found == 0:
        print(f"spherecat detect: no board found in any of the {len(result.views)} views", file=sys.stderr)
        return 1
    return 0


def _previous_found(path: Path) -> tuple[int, int] | None:
    """(boards found, views) of an existing, readable detections.json at ``path``, else None."""
    try:
        old = load_detections(path) if path.is_file() else None
    except ValueError:
        return None  # unreadable or malformed: nothing worth keeping
    return None if old is None else (old.n_found, len(old.views))
