"""Intrinsics from direct views: the calibration and its covariance against OpenCV and the truth."""

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

import cv2

from spherecat.calib.intrinsics import IntrinsicsOptions, calibrate_intrinsics
from spherecat.io.camerafile import CameraFileError, load_camera, write_camera
from spherecat.model.camera import Camera
from spherecat.scene.board import Board

SIZE = (1280, 960)
K_TRUE = np.array([[3440.86, 0.0, 639.5], [0.0, 3440.86, 479.5], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.12, 0.4, 4e-4, -3e-4, 0.0])
BOARD = Board(8, 6, 12.0)


def _direct_views(n_views, sigma_px, seed):
    """{id: (N, 2)} noisy corners of boards 400-700 mm away, tilted up to 35 degrees,
    spread over the image (projected with cv2.projectPoints, the independent reference)."""
    rng = np.random.default_rng(seed)
    views = {}
    centre = BOARD.points.mean(axis=0)
    while len(views) < n_views:
        z = rng.uniform(400.0, 700.0)
        aim = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.09, 0.09), 1.0]) * z
        tilt = Rotation.from_rotvec(np.radians(35.0) * rng.uniform(-1, 1, 3) / np.sqrt(3))
        R = tilt.as_matrix()
        t = aim - R @ centre
        px, _ = cv2.projectPoints(BOARD.points, cv2.Rodrigues(R)[0], t, K_TRUE, DIST_TRUE)
        px = px.reshape(-1, 2)
        inside = (px > 0).all() and (px[:, 0] < SIZE[0] - 1).all() and (px[:, 1] < SIZE[1] - 1).all()
        if inside:
            views[f"direct_{len(views):03d}"] = px + rng.normal(0.0, sigma_px, px.shape)
    return views


def test_covariance_matches_opencv_std():
    result = calibrate_intrinsics(BOARD, _direct_views(15, 0.05, seed=1), SIZE)
    assert result.names == ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    np.testing.assert_allclose(result.std, result.opencv_std, rtol=0.02)


def test_truth_within_error_bars():
    """Over 30 noise draws the Mahalanobis distances of the truth follow chi-square(9)."""
    truth = np.concatenate([[K_TRUE[0, 0], K_TRUE[1, 1], K_TRUE[0, 2], K_TRUE[1, 2]], DIST_TRUE])
    d2 = []
    for seed in range(30):
        r = calibrate_intrinsics(BOARD, _direct_views(15, 0.05, seed=100 + seed), SIZE)
        est = np.concatenate([[r.camera.K[0, 0], r.camera.K[1, 1], r.camera.K[0, 2], r.camera.K[1, 2]],
                              r.camera.dist[:5]])
        e = est - truth
        d2.append(e @ np.linalg.solve(r.covariance, e))
    assert stats.kstest(d2, stats.chi2(df=9).cdf).pvalue > 0.01


def test_fixed_terms_are_not_estimated():
    opts = IntrinsicsOptions(fix_k3=True, zero_tangent=True)
    result = calibrate_intrinsics(BOARD, _direct_views(12, 0.05, seed=3), SIZE, opts)
    assert result.names == ("fx", "fy", "cx", "cy", "k1", "k2")
    assert result.camera.dist[2] == result.camera.dist[3] == result.camera.dist[4] == 0.0
    np.testing.assert_allclose(result.std, result.opencv_std, rtol=0.02)


def test_too_few_views_is_an_error():
    with pytest.raises(ValueError, match="views"):
        calibrate_intrinsics(BOARD, _direct_views(2, 0.05, seed=4), SIZE)


@pytest.mark.parametrize("suffix", [".yml", ".xml", ".json"])
@pytest.mark.parametrize("n_dist", [4, 5])
def test_opencv_filestorage_reads_back(tmp_path, suffix, n_dist):
    """A camera written by cv2.FileStorage as OpenCV's calibration sample does."""
    dist = DIST_TRUE[:n_dist]
    path = tmp_path / f"camera{suffix}"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", SIZE[0])
    fs.write("image_height", SIZE[1])
    fs.write("camera_matrix", K_TRUE)
    fs.write("distortion_coefficients", dist.reshape(-1, 1))
    fs.release()
    loaded = load_camera(path)
    assert loaded.camera == Camera(K_TRUE, dist, SIZE)
    assert loaded.covariance is None


def test_spherecat_camera_json_round_trip(tmp_path):
    result = calibrate_intrinsics(BOARD, _direct_views(15, 0.05, seed=5), SIZE)
    path = write_camera(tmp_path / "camera.json", result.camera, covariance=result.covariance,
                        names=result.names, source="test")
    loaded = load_camera(path)
    assert loaded.camera == result.camera
    np.testing.assert_array_equal(loaded.covariance, result.covariance)
    assert loaded.names == result.names


@pytest.mark.parametrize("n_dist", [12, 14, 3])
def test_unsupported_distortion_names_file_and_field(tmp_path, n_dist):
    path = tmp_path / "cam.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", SIZE[0])
    fs.write("image_height", SIZE[1])
    fs.write("camera_matrix", K_TRUE)
    fs.write("distortion_coefficients", np.zeros((n_dist, 1)))
    fs.release()
    with pytest.raises(CameraFileError, match=rf"cam\.yml: distortion_coefficients: {n_dist} terms"):
        load_camera(path)


def test_missing_field_is_named(tmp_path):
    path = tmp_path / "cam.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", K_TRUE)
    fs.release()
    with pytest.raises(CameraFileError, match=r"cam\.yml: distortion_coefficients: missing"):
        load_camera(path)
