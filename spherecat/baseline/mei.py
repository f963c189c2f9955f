"""The Mei-Rives unified (central) camera model, as ``cv2.omnidir`` defines it.

A point X (mm) in the model's own frame goes to the unit sphere, ``Xs = X/|X|``; the
sphere is then seen by a pinhole at ``(0, 0, -xi)``: ``m = (Xs_x, Xs_y) / (Xs_z + xi)``;
distortion ``(k1, k2, p1, p2)`` (OpenCV's radial-tangential terms) and
``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` give the pixel. Pixels follow OpenCV
(centres at integers). The values are ``cv2.omnidir.projectPoints``'
(opencv-contrib); :func:`project_unified` adds only what that function lacks: NaN for a
point with no image (``Xs_z + xi <= 0``, where omnidir returns a finite but meaningless
pixel) or with a non-finite coordinate, and numpy broadcasting of (..., 3) inputs.

Frames and handedness
---------------------
The model's frame is the mirror's effective viewpoint, not the camera's: its +z axis
looks back from the mirror towards the camera side (the image centre sees the ray that
the mirror's vertex sends straight back). A convex mirror's image is handedness-flipped,
so the model's frame relates to the camera frame by a reflection ``M = diag(1, 1, -1)``
(plus a shift along the axis that a central model can only approximate). For a planar
board no mirroring of the input is needed: ``M R P = (M R D) P`` for every point with
``P_z = 0``, with ``D = diag(1, 1, -1)`` and ``M R D`` a proper rotation. So the board
corners go to omnidir as they are, and the fitted pose maps the board *with its z axis
negated* into the model frame. :func:`project_posed` applies that negation, so it
takes true board-frame points, off the board plane too (paper scene, corners lifted
one square, 12 mm, to either side of their boards: median error 0.76 px with the
negation, 48 px without it). Negating the board's y instead would fit equally well,
with ``M R N``.
"""

from __future__ import annotations

import cv2
import numpy as np

from spherecat.model.poses import transform

#: The board frame's z axis is negated on its way into the model frame (module doc).
BOARD_TO_MODEL = np.array([1.0, 1.0, -1.0])


def project_unified(points, K, xi, dist=None):
    """Pixels (..., 2) of points (..., 3) given in the unified model's frame (mm).

    K (3, 3) px, xi (float), dist (k1, k2, p1, p2) or None for none. Values are
    ``cv2.omnidir.projectPoints``'; NaN where the point has no image
    (``z + xi |X| <= 0``) or is not finite. Bad shapes raise ValueError naming the
    argument.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim < 1 or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape (..., 3), got {points.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
    D = np.zeros(4) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    if D.shape != (4,):
        raise ValueError(f"dist: expected 4 numbers (k1, k2, p1, p2), got shape {D.shape}")
    flat = points.reshape(-1, 3)
    norm = np.linalg.norm(flat, axis=-1)
    ok = np.isfinite(flat).all(axis=-1) & (flat[:, 2] + float(xi) * norm > 0)
    out = np.full(flat.shape[:-1] + (2,), np.nan)
    if ok.any():
        pix, _ = cv2.omnidir.projectPoints(flat[ok].reshape(1, -1, 3), np.zeros(3), np.zeros(3), K,
                                           float(xi), D.reshape(1, 4))
        out[ok] = pix.reshape(-1, 2)
    return out.reshape(points.shape[:-1] + (2,))


def board_to_model(points_board):
    """Board-frame points (..., 3), mm, with z negated: what a fitted pose maps (module doc)."""
    return np.asarray(points_board, dtype=np.float64) * BOARD_TO_MODEL


def project_posed(points_board, rvec, tvec, K, xi, dist):
    """Pixels (..., 2) of board-frame points (..., 3), mm, through a fitted pose (Rodrigues
    ``rvec``, ``tvec`` mm, of the z-negated board in the model frame) and the model; NaN
    where there is no image."""
    return project_unified(transform(rvec, tvec, board_to_model(points_board)), K, xi, dist)
