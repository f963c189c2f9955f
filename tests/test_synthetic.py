"""Synthetic observations against the independent mpmath Fermat solver (the noise-free
pixels and the mask) and against the chi-squared law (the noise level)."""

from pathlib import Path

import numpy as np
from scipy import stats

import spherecat as sc
from spherecat.model.reference import project_reference
from spherecat.render.synthetic import synthetic_observations
from spherecat.scene.scenefile import load_scene

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def test_noise_free_pixels_and_mask_match_the_reference_solver():
    scene = load_scene(SCENES / "quick.toml")
    # The scene's first pose, and a board 600 mm deep, half behind the mirror: the corners
    # that the ball hides from the camera must be masked.
    hidden = sc.Pose([0.0, 0.0, 0.0], [20.0, -50.0, 600.0])
    obs = synthetic_observations(scene.rig, scene.board, [scene.poses[0], hidden], ids=["a", "b"])
    assert [o[0] for o in obs] == ["a", "b"]
    for (_, pixels, mask), pose in zip(obs, [scene.poses[0], hidden]):
        ref = project_reference(pose.transform(scene.board.points), scene.camera, scene.mirror)
        w, h = scene.camera.size
        with np.errstate(invalid="ignore"):
            inside = np.all((ref.pixels >= -0.5) & (ref.pixels <= [w - 0.5, h - 0.5]), axis=-1)
        np.testing.assert_array_equal(mask, (ref.status == sc.Status.VISIBLE) & inside)
        np.testing.assert_allclose(pixels[mask], ref.pixels[mask], atol=1e-9)
        assert np.isnan(pixels[~mask]).all()
    assert obs[0][2].all() and 0 < obs[1][2].sum() < scene.board.n


def test_noise_has_the_requested_sigma_and_follows_the_seed():
    scene = load_scene(SCENES / "quick.toml")
    sigma = 0.015
    clean = synthetic_observations(scene.rig, scene.board, scene.poses)
    noisy = synthetic_observations(scene.rig, scene.board, scene.poses, sigma_px=sigma, seed=7)
    e = np.concatenate([(n[1] - c[1])[c[2]].ravel() for n, c in zip(noisy, clean)])
    # sum (e / sigma)^2 ~ chi2(k); normality of the draws.
    assert stats.chi2(e.size).ppf(0.001) < np.sum((e / sigma) ** 2) < stats.chi2(e.size).ppf(0.999)
    assert stats.normaltest(e).pvalue > 0.001
    again = synthetic_observations(scene.rig, scene.board, scene.poses, sigma_px=sigma, seed=7)
    np.testing.assert_array_equal(np.stack([o[1] for o in again]), np.stack([o[1] for o in noisy]))
