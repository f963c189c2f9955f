"""The mirror calibration with an 8-term (rational) camera: --refine-intrinsics frees
k4..k6 by the camera's own intrinsic names (issue 11 item 3). The reference is the
truth the synthetic corners were projected with, through cv2-checked camera code."""

from pathlib import Path

import numpy as np

import spherecat as sc
from spherecat.calib import calibrate as cal
from spherecat.calib.calibfile import calibration_dict
from spherecat.model.camera import RATIONAL_INTRINSICS
from spherecat.render.synthetic import synthetic_observations
from spherecat.scene.scenefile import load_scene

SCENES_DIR = Path(__file__).resolve().parents[1] / "scenes"


def test_refines_rational_intrinsics_to_the_truth():
    scene = load_scene(SCENES_DIR / "offaxis.toml")
    K = scene.camera.K
    truth = sc.Camera(K, (-0.2, 0.05, 1e-3, -5e-4, 0.01, 0.1, -0.02, 0.003), scene.camera.size)
    rig = sc.Rig(truth, scene.mirror)
    obs = synthetic_observations(rig, scene.board, scene.poses)
    start = truth.intrinsics.copy()
    start[[0, 1, 10]] += [2.0, -1.5, 0.02]          # fx, fy, k4
    rig0 = sc.Rig(sc.Camera.from_intrinsics(start, truth.size), cal.perturbed_mirror(scene.mirror, 1))
    res = cal.calibrate(rig0, scene.board, obs, refine_intrinsics=("fx", "fy", "k4"))
    assert res.success, res.message
    np.testing.assert_allclose(res.intrinsics, truth.intrinsics, rtol=1e-9, atol=1e-9)
    assert abs(res.mirror.radius - scene.mirror.radius) < 1e-6
    assert res.refined_intrinsics == ("fx", "fy", "k4") and res.names[-3:] == ["fx", "fy", "k4"]
    assert res.intrinsics_std.shape == (13,)
    assert np.isnan(res.intrinsics_std[[2, 3, 4, 5, 6, 7, 8, 9, 11, 12]]).all()
    doc = calibration_dict(res)["intrinsics"]
    assert doc["names"] == list(RATIONAL_INTRINSICS) and len(doc["values"]) == 13
