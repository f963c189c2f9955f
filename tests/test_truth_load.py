"""Reading truth.json back (spherecat.render.truth.load_truth) as a checked contract.

Every malformed field is refused with ``file: field: problem``: nothing is coerced
(issue 9 item 11), view ids are unique (item 4), and image paths stay inside the folder
of truth.json (item 2). The valid file is the one the renderer's own writer produces.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from spherecat.render import truth
from spherecat.render.truth import TruthError, load_truth
from spherecat.scene.scenefile import load_scene
from refusal import assert_refused

SCENES = Path(__file__).resolve().parent.parent / "scenes"


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A truth.json of quick.toml's first three views, as the renderer writes it."""
    scene = load_scene(SCENES / "quick.toml", overrides={"views.count": 3})
    views = [truth.view_truth(scene.rig, scene.board, p, i) for i, p in enumerate(scene.poses)]
    folder = tmp_path_factory.mktemp("truth")
    return json.loads(truth.write_truth(folder, scene, views, variant="scalar_rgb").read_text())


def _save(folder: Path, data) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / truth.TRUTH_FILE
    path.write_text(json.dumps(data))
    return path


def _edit(data: dict, dotted: str, value) -> dict:
    """A deep copy of ``data`` with ``views[1].image``-style field ``dotted`` set."""
    out = json.loads(json.dumps(data))
    *parents, last = dotted.replace("[", ".").replace("]", "").split(".")
    node = out
    for key in parents:
        node = node[int(key)] if isinstance(node, list) else node[key]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return out


def _refused(path: Path, field: str, *words: str) -> str:
    return assert_refused(TruthError, load_truth, path, field, *words)


def test_the_writers_file_loads(tmp_path, written):
    loaded = load_truth(_save(tmp_path, written))
    assert [v.id for v in loaded.views] == ["view_000", "view_001", "view_002"]
    for raw, v in zip(written["views"], loaded.views):
        np.testing.assert_array_equal(v.corners_cam, np.array(raw["corners_cam"]))
        assert v.visible.tolist() == raw["visible"] and v.image == raw["image"]
    assert loaded.board.cols == written["board"]["cols"] and loaded.rig.camera == loaded.camera


ESCAPES = ["../outside.png", "/etc/passwd", "sub/../../outside.png", "..", "", ".", "sub/..", "a\\..\\b.png"]


@pytest.mark.parametrize("image", ESCAPES)
def test_image_paths_must_stay_inside_the_folder(tmp_path, written, image):
    """Issue 9 item 2: an image path like ../outside.png or /etc/passwd was followed."""
    _refused(_save(tmp_path / "set", _edit(written, "views[1].image", image)), "views[1].image", "inside")


def test_exr_paths_must_stay_inside_the_folder(tmp_path, written):
    _refused(_save(tmp_path / "set", _edit(written, "views[0].exr", "/tmp/x.exr")), "views[0].exr", "inside")


def test_a_link_out_of_the_folder_is_refused(tmp_path, written):
    folder = tmp_path / "set"
    folder.mkdir()
    (tmp_path / "secret.png").write_bytes(b"outside")
    os.symlink(tmp_path / "secret.png", folder / "view_002.png")
    _refused(_save(folder, written), "views[2].image", "inside")


def test_images_in_a_subfolder_are_fine(tmp_path, written):
    loaded = load_truth(_save(tmp_path / "set", _edit(written, "views[0].image", "png/view_000.png")))
    assert loaded.views[0].image == "png/view_000.png"


def test_duplicate_view_ids_are_refused(tmp_path, written):
    """Issue 9 item 4: two views with one id gave two calib.json entries sharing one rms."""
    data = _edit(written, "views[2].id", "view_000")
    _refused(_save(tmp_path, data), "views", "unique", "'view_000' at views[0], views[2]")


@pytest.mark.parametrize("view_id", ["../x", "a/b", "", ".hidden"])
def test_view_ids_are_plain_names(tmp_path, written, view_id):
    _refused(_save(tmp_path, _edit(written, "views[0].id", view_id)), "views[0].id", "plain name")


NOT_COERCED = [
    # issue 9 item 11: board.cols = 9.7 was read as 9
    ("board.cols", 9.7, "board.cols", "expected an integer, got a number (9.7)"),
    ("board.cols", "9", "board.cols", "expected an integer, got a string"),
    ("board.rows", True, "board.rows", "expected an integer, got true"),
    ("board.square", "20", "board.square", "expected a number, got a string"),
    ("camera.width", 640.0, "camera.width", "expected an integer"),
    ("camera.K", [[1300, 0, "319.5"], [0, 1300, 239.5], [0, 0, 1]], "camera.K", "got a string ('319.5')"),
    ("camera.K", [[1300, 0], [0, 1300]], "camera.K", "expected 3x3 numbers, got shape 2x2"),
    ("camera.dist", [0, 0, False, 0, 0], "camera.dist", "got false"),
    ("mirror.radius", True, "mirror.radius", "expected a number, got true"),
    ("mirror.radius", "50", "mirror.radius", "got a string ('50')"),
    ("mirror.center", [0, 0], "mirror.center", "expected 3 numbers"),
    ("views[0].rvec", "abc", "views[0].rvec", "expected 3 numbers"),
    ("views[0].tvec", [0, 0, None], "views[0].tvec", "got null"),
    ("views[1].visible", [1] * 54, "views[1].visible", "booleans"),
    ("views[1].visible", [True] * 53, "views[1].visible", "54 booleans"),
    ("views[2].corners_cam", [[0, 0, 0]] * 53, "views[2].corners_cam", "expected 54x3 numbers, got shape 53x3"),
    ("views[2].corners_px", [[0, 0, 0]] * 54, "views[2].corners_px", "54x2"),
    ("views[0].render_time_s", "1 s", "views[0].render_time_s", "expected a number"),
    ("scene", 3, "scene", "expected a string"),
    ("views", {}, "views", "expected an array"),
]


@pytest.mark.parametrize("case", NOT_COERCED, ids=[f"{c[0]}={c[1]!r}"[:40] for c in NOT_COERCED])
def test_nothing_is_coerced(tmp_path, written, case):
    dotted, value, field, *words = case
    _refused(_save(tmp_path, _edit(written, dotted, value)), field, *words)


def test_missing_fields_and_bad_files(tmp_path, written):
    data = json.loads(json.dumps(written))
    del data["views"][1]["corners_px"]
    _refused(_save(tmp_path, data), "views[1].corners_px", "missing required field")
    (tmp_path / truth.TRUTH_FILE).write_text("[]")
    _refused(tmp_path / truth.TRUTH_FILE, "(top level)", "expected an object")
    (tmp_path / truth.TRUTH_FILE).write_text('{"scene": NaN}')
    _refused(tmp_path / truth.TRUTH_FILE, "(file)", "NaN is not JSON")
    text = json.dumps(written)
    assert '"radius": 50.0' in text
    (tmp_path / truth.TRUTH_FILE).write_text(text.replace('"radius": 50.0', '"radius": 1e400'))
    _refused(tmp_path / truth.TRUTH_FILE, "mirror.radius", "finite")


def test_a_byte_order_mark_is_skipped(tmp_path, written):
    path = tmp_path / truth.TRUTH_FILE
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(written).encode("utf-8"))
    assert [v.id for v in load_truth(path).views] == ["view_000", "view_001", "view_002"]
