"""Monte Carlo check of the calibration's error bars (issue 12 items 1 and 4), on synthetic
observations at the detector's measured noise (0.015 px per coordinate,
reports/calibration/accuracy.md), against the truth. No rendering.

``intrinsics``: scenes/quick.toml, N draws of the intrinsics from a declared covariance
(fx, fy 0.2 % std, correlated 0.9; cx, cy 1 px), each fitted with that covariance: the rms of
the normalised mirror errors (error / std) per parameter, expected 1.
``prior``: a radius prior (SIGMA = 0.1 mm, R drawn from N(true radius, SIGMA^2) per fit, as a
datasheet's value would be) on scenes/far_small.toml and on
the paper scene with far boards (150-450 mm, seed 7, max tilt 45, the old default): std(r),
std(cz) and the rms of the normalised errors with and without the prior.

    .venv/bin/python benchmarks/uncertainty_mc.py intrinsics 200
    .venv/bin/python benchmarks/uncertainty_mc.py prior 40
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

import numpy as np

import spherecat as sc
from spherecat.calib import calibrate as cal
from spherecat.render.synthetic import synthetic_observations
from spherecat.scene.posegen import generate_poses
from spherecat.scene.scenefile import load_scene

SCENES = Path(__file__).resolve().parents[1] / "scenes"
NOISE_PX = 0.015


def fit(scene, poses, obs, intrinsics, seed, **kwargs):
    camera = sc.Camera.from_intrinsics(intrinsics, scene.camera.size)
    rig = sc.Rig(camera, cal.perturbed_mirror(scene.mirror, seed))
    return cal.calibrate(rig, scene.board, obs, initial=dict(zip([o[0] for o in obs], poses)), **kwargs)


def normalised(res, mirror):
    err = np.r_[res.mirror.center - mirror.center, res.mirror.radius - mirror.radius]
    return err, err / np.r_[res.std.center, res.std.radius]


def intrinsics_case(n):
    scene = load_scene(SCENES / "quick.toml")
    fx = scene.camera.intrinsics[0]
    sd = np.array([0.002 * fx, 0.002 * fx, 1.0, 1.0])
    cov = np.diag(sd**2)
    cov[0, 1] = cov[1, 0] = 0.9 * sd[0] * sd[1]
    rng = np.random.default_rng(5)
    z, status = [], []
    for k in range(n):
        intr = scene.camera.intrinsics.copy()
        intr[:4] += rng.multivariate_normal(np.zeros(4), cov)
        obs = synthetic_observations(scene.rig, scene.board, scene.poses, NOISE_PX, seed=100 + k)
        res = fit(scene, scene.poses, obs, intr, k, camera_covariance=(["fx", "fy", "cx", "cy"], cov))
        status.append(res.status)
        z.append(normalised(res, scene.mirror)[1])
    print(f"quick, {n} draws, statuses {dict(collections.Counter(status))}")
    print("rms of error/std (cx, cy, cz, r), intrinsics included:", np.sqrt(np.mean(np.square(z), 0)).round(3))


def prior_case(n):
    paper = load_scene(SCENES / "paper.toml")
    far = generate_poses(paper.rig, paper.board, 15, 7, distance=(150.0, 450.0), max_tilt_deg=45.0)
    small = load_scene(SCENES / "far_small.toml")
    for name, scene, poses in (("paper, boards 150-450 mm", paper, far), ("far_small", small, small.poses)):
        for sigma in (None, 0.1):
            rows, rng = [], np.random.default_rng(7)
            for k in range(n):
                obs = synthetic_observations(scene.rig, scene.board, poses, NOISE_PX, seed=300 + k)
                prior = None if sigma is None else (scene.mirror.radius + sigma * rng.normal(), sigma)
                res = fit(scene, poses, obs, scene.camera.intrinsics, k, radius_prior=prior)
                err, z = normalised(res, scene.mirror)
                rows.append(np.r_[res.std.radius, res.std.center[2], err[3], err[2], z,
                                  res.correlation_radius_center_distance])
            a = np.array(rows)
            print(f"| {name} | {'none' if sigma is None else f'N(r, {sigma:g}^2) +- {sigma:g}'} | "
                  f"{np.median(a[:, 0]):.3g} | {np.median(a[:, 1]):.3g} | {np.sqrt(np.mean(a[:, 2] ** 2)):.3g} | "
                  f"{np.sqrt(np.mean(a[:, 3] ** 2)):.3g} | "
                  f"{', '.join(f'{v:.2f}' for v in np.sqrt(np.mean(a[:, 4:8] ** 2, 0)))} | {np.median(a[:, 8]):.5f} |",
                  flush=True)


if __name__ == "__main__":
    {"intrinsics": intrinsics_case, "prior": prior_case}[sys.argv[1]](int(sys.argv[2]))
