"""Real rigs (issue 11, items 2, 3, 4, 8): the board syntax, direct views and their
intrinsics, camera files everywhere, photo folders without a scene, and the README's
worked example run exactly as written.

References: corners and direct-view images from OpenCV (cv2.projectPoints and
cv2.undistortPoints, independent of spherecat's camera model, tests/imaging.py's
DirectView), the scene's own camera for the camera files, the truth of a render.
"""

import argparse
import json
import re
import shlex
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import imaging
from spherecat import cli
from spherecat.calib import calibrate as cal
from spherecat.calib import detect
from spherecat.calib.detect import detect_direct
from spherecat.calib.intrinsics import IntrinsicsOptions
from spherecat.io.camerafile import load_camera
from spherecat.model.camera import Camera
from spherecat.model.poses import Pose
from spherecat.render.truth import view_truth
from spherecat.scene.board import Board
from spherecat.scene.scenefile import SceneError, camera_override, load_scene

REPO = Path(__file__).resolve().parents[1]
QUICK = REPO / "scenes" / "quick.toml"
K_QUICK = np.array([[1300.0, 0.0, 319.5], [0.0, 1300.0, 239.5], [0.0, 0.0, 1.0]])
SIZE = (640, 480)


def direct_pose(board, rng, distance=(800.0, 1100.0), tilt_deg=35.0, size=SIZE, camera=None):
    """A board pose facing the camera whose whole board (border included) is in the image."""
    while True:
        R = Rotation.from_rotvec(np.radians(tilt_deg) * rng.uniform(-1, 1, 3) / np.sqrt(3)).as_matrix()
        aim = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), 1.0]) * rng.uniform(*distance)
        pose = Pose(Rotation.from_matrix(R).as_rotvec(), aim - R @ board.center)
        px = camera.project(pose.transform(board.outline)).pixels
        if (px > 5).all() and (px[:, 0] < size[0] - 6).all() and (px[:, 1] < size[1] - 6).all():
            return pose


def write_direct_views(folder, camera, board, n, seed):
    """n direct-view PNGs (8 bit) of ``board`` through the OpenCV camera ``camera``; their poses."""
    folder.mkdir(parents=True, exist_ok=True)
    rng, poses = np.random.default_rng(seed), []
    for i in range(n):
        pose = direct_pose(board, rng, camera=camera)
        image = imaging.render_view(camera, board, pose, coarse=2, fine=21)
        cv2.imwrite(str(folder / f"d{i:02d}.png"), imaging.to_uint8(image))
        poses.append(pose)
    return poses


# ------------------------------------------------------------------------------ board syntax


@pytest.mark.parametrize("text, board", [
    ("8x6x12", Board(8, 6, 12.0)), ("8x6x12+1", Board(8, 6, 12.0, 1.0)), ("9X6x20.5+2.5", Board(9, 6, 20.5, 2.5)),
    (" 7x5x.5 ", Board(7, 5, 0.5)),
])
def test_board_syntax(text, board):
    assert Board.parse(text) == board
    assert Board.parse(board.spec) == board


@pytest.mark.parametrize("text, match", [
    ("8x6", "expected COLSxROWSxSQUARE"), ("8x6x12+", "expected COLSxROWSxSQUARE"), ("8x6x-1", "expected"),
    ("1x6x12", "cols: must be an integer >= 2"), ("8x6x0", "square: must be > 0"), ("8x6x12+0.5", "border"),
])
def test_bad_board_syntax_names_the_text_and_field(text, match):
    with pytest.raises(ValueError, match=match) as err:
        Board.parse(text)
    assert repr(text) in str(err.value)


def test_board_option_is_one_parser_everywhere(capsys):
    """detect, calibrate and intrinsics read --board with Board.parse: a bad one is exit 2."""
    for name in ("detect", "calibrate", "intrinsics"):
        with pytest.raises(SystemExit) as exit_:
            cli.main([name, ".", "--board", "8x6"])
        assert exit_.value.code == 2
        assert "expected COLSxROWSxSQUARE" in capsys.readouterr().err


# ------------------------------------------------------------------------------ direct views


@pytest.fixture(scope="module")
def distorted():
    return imaging.DirectView(K_QUICK, [-0.1, 0.2, 1e-3, -5e-4, 0.0], SIZE)


@pytest.mark.parametrize("board, turn, ordering, reversed_", [
    (Board(9, 6, 20.0), 0.0, "direct+colour", False),
    (Board(9, 6, 20.0), 170.0, "direct+colour", False),  # odd sum: the colour tells the turn
    (Board(8, 6, 20.0), 10.0, "direct+canonical", False),
    (Board(8, 6, 20.0), 170.0, "direct+canonical", True),  # even sum: y down the image, the turned order
])
def test_direct_view_corners_and_order(distorted, board, turn, ordering, reversed_):
    """Corners within a few hundredths of a px of OpenCV's projection, in board order
    (or, for an 8x6 board upside down, the documented 180-degree turn of it)."""
    R = Rotation.from_euler("zx", [turn, 20.0], degrees=True).as_matrix()
    pose = Pose(Rotation.from_matrix(R).as_rotvec(), np.array([0.0, 0.0, 900.0]) - R @ board.center)
    image = imaging.to_uint8(imaging.render_view(distorted, board, pose, coarse=2, fine=21))
    det = detect_direct(image, board, SIZE)
    assert det.found and det.ordering == ordering, det.reason
    truth = distorted.project(pose.transform(board.points)).pixels
    if reversed_:
        truth = truth[::-1]
    err = np.hypot(*(det.corners_px - truth).T)
    assert det.n_found == board.n and err.mean() < 0.05 and err.max() < 0.15


def test_direct_view_of_the_wrong_size_is_not_found(distorted):
    board = Board(9, 6, 20.0)
    pose = direct_pose(board, np.random.default_rng(1), camera=distorted)
    image = imaging.to_uint8(imaging.render_view(distorted, board, pose, coarse=2, fine=21))
    det = detect_direct(image, board, (1280, 960))
    assert not det.found and "the camera's is 1280x960" in det.reason


@pytest.fixture(scope="module")
def direct_folder(tmp_path_factory, distorted):
    folder = tmp_path_factory.mktemp("direct")
    write_direct_views(folder, distorted, Board(9, 6, 20.0), 8, seed=5)
    return folder


def test_intrinsics_command_recovers_the_camera(direct_folder, distorted):
    """``spherecat intrinsics`` on 8 rendered direct views: fx, fy within 0.1 % and every
    intrinsic within 3 of its own std of the camera that made them; camera.json complete."""
    out = direct_folder.parent / "cam.json"
    assert cli.main(["intrinsics", str(direct_folder), "--board", "9x6x20", "--out", str(out), "--quiet"]) == 0
    loaded = load_camera(out)
    K, dist = loaded.camera.K, loaded.camera.dist
    assert abs(K[0, 0] / 1300.0 - 1) < 1e-3 and abs(K[1, 1] / 1300.0 - 1) < 1e-3
    truth = dict(zip(("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"),
                     [*K_QUICK[[0, 1, 0, 1], [0, 1, 2, 2]], *distorted.dist]))
    est = dict(zip(loaded.names, [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist]))
    for name, std in loaded.std.items():
        assert abs(est[name] - truth[name]) < 3 * std, (name, est[name], truth[name], std)
    doc = json.loads(out.read_text())
    assert doc["n_views"] == 8 and len(doc["views"]) == 8 and doc["rms_px"] < 0.1
    assert all(v["found"] and v["rms_px"] < 0.1 for v in doc["views"])
    assert (doc["width"], doc["height"]) == SIZE and len(doc["covariance"]) == len(doc["names"]) == 9


def test_intrinsics_flags_follow_opencv(monkeypatch, tmp_path):
    """--fix-k3, --zero-tangent, --rational, --fix-principal-point reach the calibration as
    OpenCV's flags (what each flag estimates: tests/test_intrinsics.py)."""
    from spherecat.calib import intrinsics_cli

    seen = []
    monkeypatch.setattr(intrinsics_cli, "calibrate_folder", lambda d, b, options, progress: seen.append(options)
                        or (None, [], ""))
    argv = ["intrinsics", str(tmp_path), "--board", "9x6x20", "--fix-k3", "--zero-tangent", "--rational",
            "--fix-principal-point"]
    assert cli.main(argv) == 1  # no boards: nothing to calibrate
    assert seen == [IntrinsicsOptions(fix_k3=True, zero_tangent=True, rational=True, fix_principal_point=True)]
    assert seen[0].flags == (cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_RATIONAL_MODEL
                             | cv2.CALIB_FIX_PRINCIPAL_POINT)


def test_intrinsics_without_board_or_images_exits_2(tmp_path, capsys):
    assert cli.main(["intrinsics", str(tmp_path)]) == 2
    assert "--board" in capsys.readouterr().err
    assert cli.main(["intrinsics", str(tmp_path), "--board", "9x6x20"]) == 2
    assert "no image files" in capsys.readouterr().err


# ------------------------------------------------------------------------------ camera files


def _opencv_file(path, camera, n_dist):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", camera.width)
    fs.write("image_height", camera.height)
    fs.write("camera_matrix", camera.K)
    fs.write("distortion_coefficients", camera.dist[:n_dist].reshape(-1, 1))
    fs.release()
    return path


def write_distorted_set(folder, dist):
    """A detected set (truth.json, detections.json) of the quick scene with lens distortion
    ``dist``; returns the scene."""
    from test_calibrate import write_dataset

    scene = load_scene(QUICK)
    scene = replace(scene, camera=Camera(scene.camera.K, dist, scene.camera.size))
    write_dataset(folder, scene, 0.05, [True] * len(scene.poses), seed=3)
    return scene


@pytest.fixture(scope="module")
def distorted_set(tmp_path_factory):
    """The quick scene's set with a distorted lens whose k3 is 0, so that 4 and 5 terms
    are the same camera."""
    folder = tmp_path_factory.mktemp("distorted")
    return folder, write_distorted_set(folder, [-0.12, 0.085, 8e-4, -5e-4, 0.0])


@pytest.fixture(scope="module")
def reference(distorted_set):
    """The calibration of the distorted set from its truth.json alone."""
    return cal.calibrate_dataset(distorted_set[0], seed=1)


def assert_same_calibration(folder, camera_file, tmp_path, reference):
    """calibrate --camera FILE gives ``reference``, the calibration of truth.json alone, to 1e-9 relative."""
    out = tmp_path / "calib.json"
    assert cli.main(["calibrate", str(folder), "--camera", str(camera_file), "--seed", "1", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert reference.success
    np.testing.assert_allclose(doc["mirror"]["center"], reference.mirror.center, rtol=1e-9)
    np.testing.assert_allclose(doc["mirror"]["radius"], reference.mirror.radius, rtol=1e-9)
    for view, (_, pose) in zip(doc["views"], reference.poses):
        np.testing.assert_allclose(view["tvec"], pose.tvec, rtol=1e-9)
        np.testing.assert_allclose(view["rvec"], pose.rvec, rtol=1e-9)


@pytest.mark.parametrize("suffix", [".yml", ".xml", ".json"])
@pytest.mark.parametrize("n_dist", [4, 5])
def test_opencv_camera_file_gives_the_truths_calibration(distorted_set, reference, tmp_path, suffix, n_dist):
    """A cv2.FileStorage file of the truth's intrinsics, 4 or 5 terms."""
    folder, scene = distorted_set
    assert_same_calibration(folder, _opencv_file(tmp_path / f"camera{suffix}", scene.camera, n_dist), tmp_path,
                            reference)


@pytest.mark.parametrize("suffix", [".yml", ".xml", ".json"])
def test_rational_opencv_camera_file_gives_the_truths_calibration(tmp_path, suffix):
    """The same with the 8-term rational model (k4, k5, k6)."""
    scene = write_distorted_set(tmp_path, [-0.12, 0.085, 8e-4, -5e-4, 0.01, 0.02, -0.01, 0.005])
    assert_same_calibration(tmp_path, _opencv_file(tmp_path / f"camera{suffix}", scene.camera, 8), tmp_path,
                            cal.calibrate_dataset(tmp_path, seed=1))


def test_camera_file_replaces_the_truths_camera(distorted_set, reference, tmp_path):
    """Another camera in the file is what the fit uses: the result moves."""
    folder, scene = distorted_set
    other = Camera(scene.camera.K * [[1.01], [1.01], [1.0]], scene.camera.dist, scene.camera.size)
    path = _opencv_file(tmp_path / "camera.yml", other, 5)
    moved = cal.calibrate_dataset(folder, seed=1, camera=load_camera(path).camera)
    assert abs(moved.mirror.radius - reference.mirror.radius) > 1e-3


def _scene_with_camera_file(tmp_path, camera_lines):
    text = QUICK.read_text()
    text = re.sub(r"\[camera\]\n(.*?\n)\n", "[camera]\n" + camera_lines + "\n\n", text, count=1, flags=re.S)
    path = tmp_path / "scene" / "rig.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(text)
    return path


def test_scene_camera_file_is_relative_to_the_scene(tmp_path):
    quick = load_scene(QUICK)
    camera = Camera(quick.camera.K * [[1.02], [1.0], [1.0]], [-0.05, 0.01, 0.0, 0.0], quick.camera.size)
    scene_path = _scene_with_camera_file(tmp_path, 'file = "cams/camera.xml"')
    (scene_path.parent / "cams").mkdir()
    _opencv_file(scene_path.parent / "cams" / "camera.xml", camera, 4)
    scene = load_scene(scene_path)
    assert scene.camera == camera and scene.sensor == quick.sensor
    assert len(scene.poses) == len(quick.poses)


def test_scene_camera_file_and_fields_is_an_error(tmp_path):
    path = _scene_with_camera_file(tmp_path, 'file = "camera.yml"\nfx = 1300.0')
    with pytest.raises(SceneError, match=r"rig\.toml: camera\.file: a camera file replaces fx"):
        load_scene(path)
    path = _scene_with_camera_file(tmp_path, 'file = "missing.yml"')
    with pytest.raises(SceneError, match=r"rig\.toml: camera\.file: .*missing\.yml: file: not found"):
        load_scene(path)


def test_validate_camera_option_replaces_the_scene_camera(tmp_path, capsys):
    """validate --camera: the file's camera, the scene's sensor; not with --suite."""
    quick = load_scene(QUICK)
    camera = Camera(quick.camera.K * [[0.99], [0.99], [1.0]], [0.01, 0.0, 0.0, 0.0, 0.0], quick.camera.size)
    path = _opencv_file(tmp_path / "camera.json", camera, 5)
    scene = load_scene(QUICK, overrides=camera_override(QUICK, path))
    assert scene.camera == camera and scene.sensor == quick.sensor and scene.board == quick.board
    assert cli.main(["validate", "--suite", "quick", "--camera", str(path)]) == 2
    assert "--camera" in capsys.readouterr().err


# ------------------------------------------------------------------------------ photo folders


def _args(module, argv):
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return parser.parse_args(argv)


def test_photo_folder_calibrate_needs_the_start_and_the_camera(distorted_set, tmp_path, capsys):
    folder, scene = distorted_set
    photos = tmp_path / "photos"
    photos.mkdir()
    shutil.copy(folder / "detections.json", photos)  # no truth.json: a folder of photos
    cam = _opencv_file(tmp_path / "camera.yml", scene.camera, 5)
    assert cal.run(_args(cal, [str(photos), "--camera", str(cam), "--init-radius", "50"])) == 2
    assert "--init-center X Y Z and --init-radius R are both required" in capsys.readouterr().err
    assert cal.run(_args(cal, [str(photos), "--init-center", "0", "0", "280", "--init-radius", "50"])) == 2
    assert "--camera FILE" in capsys.readouterr().err
    start = ["--init-center", "-1", "-9", "283", "--init-radius", "49.5"]
    assert cal.run(_args(cal, [str(photos), "--camera", str(cam), "--board", "9x6x20", *start])) == 0
    doc = json.loads((photos / "calib.json").read_text())
    assert doc["initial_mirror"] == {"center": [-1.0, -9.0, 283.0], "radius": 49.5}  # exactly the given start
    assert abs(doc["mirror"]["radius"] - scene.mirror.radius) < 4 * doc["std"]["radius"]
    assert cal.run(_args(cal, [str(photos), "--camera", str(cam), "--board", "8x6x20", *start])) == 2
    assert "does not match" in capsys.readouterr().err


def test_fit_on_a_bound_names_it(distorted_set, tmp_path, capsys):
    folder, scene = distorted_set
    out = tmp_path / "calib.json"
    argv = [str(folder), "--init-center", "-1.9", "-8.6", "284.3", "--init-radius", "49.0",
            "--radius-range", "45", "49.5", "--out", str(out)]
    assert cal.run(_args(cal, argv)) == 1
    text = capsys.readouterr().out
    assert "r = 49.5 mm ended on its upper bound 49.5 mm (set by --radius-range LO HI)" in text
    assert json.loads(out.read_text())["status"] == "at_bound"
    assert cal.run(_args(cal, [*argv[:-2], "--center-box", "-3"])) == 2
    assert "--center-box: expected a half-width > 0 mm" in capsys.readouterr().err


def test_photo_folder_detect_formats_size_check_and_no_rig(tmp_path):
    """A photo folder of png, jpg, tif and bmp files, 8 and 16 bit, grey and colour, read
    in name order with the file stems as ids; --board alone (no rig: the flip and the
    colour decide the order); a camera whose size is not the images' makes each view
    'not found' with why."""
    scene = load_scene(QUICK)
    photos = tmp_path / "photos"
    photos.mkdir()
    pose = scene.poses[0]
    image = imaging.render_view(scene.rig, scene.board, pose, coarse=2, fine=21)
    grey16 = np.clip(np.rint(image * 65535), 0, 65535).astype(np.uint16)
    colour8 = cv2.cvtColor(imaging.to_uint8(image), cv2.COLOR_GRAY2BGR)
    cv2.imwrite(str(photos / "d_grey8.bmp"), imaging.to_uint8(image))
    cv2.imwrite(str(photos / "a_grey16.png"), grey16)
    cv2.imwrite(str(photos / "c_colour16.tif"), cv2.cvtColor(grey16, cv2.COLOR_GRAY2BGR))
    cv2.imwrite(str(photos / "b_colour8.jpg"), colour8, [cv2.IMWRITE_JPEG_QUALITY, 98])
    found = detect.detect_dataset(photos, progress=False, board=scene.board)
    assert [v.id for v in found.views] == ["a_grey16", "b_colour8", "c_colour16", "d_grey8"]
    truth = view_truth(scene.rig, scene.board, pose, 0).corners_px
    for v in found.views:
        assert v.found and v.ordering == "flip+colour", (v.id, v.reason)
        assert np.nanmax(np.hypot(*(v.corners_px - truth).T)) < 0.3, v.id
    small = Camera(scene.camera.K, None, (320, 240))
    v = detect.detect_dataset(photos, progress=False, board=scene.board, camera=small).views[0]
    assert not v.found and "the camera's is 320x240" in v.reason
    with pytest.raises(ValueError, match="give the board"):
        detect.detect_dataset(photos, progress=False)


# ------------------------------------------------------------------------------ the README


def readme_commands() -> list[str]:
    """The worked example's commands, exactly as the README gives them."""
    text = (REPO / "README.md").read_text()
    block = re.search(r"<!-- worked-example.*?-->\n```sh\n(.*?)```\n<!-- /worked-example -->", text, re.S)
    assert block, "README.md: the worked-example block is missing"
    return [line for line in block.group(1).splitlines() if line.strip()]


@pytest.fixture(scope="module")
def worked_example(tmp_path_factory):
    """Run the README's commands in a folder holding only PNG copies of rendered images:
    photos/ from a Mitsuba render of scenes/quick.toml, direct/ from the OpenCV camera
    of the quick scene (tests/imaging.py), rig.toml a copy of the scene. Each command's
    exit status, in order; the first that fails ends the run."""
    import os

    root = tmp_path_factory.mktemp("worked")
    render = tmp_path_factory.mktemp("render")
    assert cli.main(["render", str(QUICK), "--out", str(render)]) == 0
    (root / "photos").mkdir()
    for png in sorted(render.glob("view_*.png")):
        shutil.copy(png, root / "photos" / png.name)
    write_direct_views(root / "direct", imaging.DirectView(K_QUICK, np.zeros(5), SIZE), Board(9, 6, 20.0), 8, seed=2)
    shutil.copy(QUICK, root / "rig.toml")
    assert sorted(p.suffix for p in (root / "photos").iterdir()) == [".png"] * 4
    here, codes = os.getcwd(), {}
    os.chdir(root)
    try:
        for line in readme_commands():
            argv = shlex.split(line)
            assert argv[0] == "spherecat"
            try:
                codes[line] = cli.main(argv[1:])
            except SystemExit as exc:  # argparse: an unknown command or option
                codes[line] = exc.code
            if codes[line] != 0:
                break
    finally:
        os.chdir(here)
    return root, codes


def test_worked_example_up_to_the_report(worked_example):
    """The README's commands before ``report``: each exits 0 and gives what it says."""
    root, codes = worked_example
    lines = readme_commands()
    assert len(lines) == 5
    before = [line for line in lines if shlex.split(line)[1] != "report"]
    assert [codes.get(line) for line in before] == [0] * len(before), codes
    camera = load_camera(root / "direct" / "camera.json").camera
    assert abs(camera.K[0, 0] / 1300.0 - 1) < 1e-3 and abs(camera.K[1, 1] / 1300.0 - 1) < 1e-3
    calib = json.loads((root / "photos" / "calib.json").read_text())
    assert calib["status"] == "converged" and calib["n_views"] == 4
    quick = load_scene(QUICK).mirror
    assert abs(calib["mirror"]["radius"] - quick.radius) < 4 * calib["std"]["radius"]
    assert (root / "twin" / "report.html").is_file()


def test_worked_example_runs_every_command(worked_example):
    root, codes = worked_example
    assert [codes.get(line) for line in readme_commands()] == [0] * 5, codes
    assert any((root / "report").iterdir())
