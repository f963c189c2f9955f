"""Synthetic observations: detections simulated from the model instead of rendered.

The forward projection (``rig.project``) of each posed board's inner corners, plus
independent N(0, sigma_px^2) noise on each pixel coordinate (the detector's error
model: spherecat's detector measured 0.015 px per coordinate on a photoreal 8-bit
render of the paper scene, reports/calibration/accuracy.md). Corners that are not
``Status.VISIBLE`` or that image outside the picture are masked, as a detector would
miss them. numpy only: no Mitsuba, no OpenCV. The output is what
:func:`spherecat.calib.calibrate.calibrate` takes.
"""

from __future__ import annotations

import numpy as np

import spherecat as sc


def synthetic_observations(rig, board, poses, sigma_px=0.0, seed=0, ids=None):
    """Simulated detections of ``board`` at ``poses`` through ``rig``.

    rig: sc.Rig. board: sc.Board. poses: sequence of sc.Pose (board -> camera).
    sigma_px: noise std per pixel coordinate, px. seed: of ``numpy.random.default_rng``;
    the draws are made view by view, (board.n, 2) each, in pose order.
    ids: view ids, default "view_000", "view_001", ...
    Returns [(id, pixels (board.n, 2) NaN where masked, mask (board.n,) bool)].
    """
    rng = np.random.default_rng(seed)
    ids = [f"view_{i:03d}" for i in range(len(poses))] if ids is None else list(ids)
    out = []
    for view_id, pose in zip(ids, poses):
        proj = rig.project(pose.transform(board.points))
        mask = (np.asarray(proj.status) == sc.Status.VISIBLE) & np.asarray(proj.in_image, dtype=bool)
        pixels = proj.pixels + rng.normal(0.0, sigma_px, proj.pixels.shape)
        pixels[~mask] = np.nan
        out.append((view_id, pixels, mask))
    return out
