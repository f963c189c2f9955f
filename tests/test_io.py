"""spherecat.io: image files and up-front output checks.

References: OpenCV's own file reader and writer (``cv2.imread``/``cv2.imwrite``, BGR
order) for the PNG codec's channel order and bit depth; the file system itself
(links, folders, permissions) for the output checks.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from spherecat.io import images, outputs


def test_png_colour_round_trip_keeps_rgb_order_and_depth(tmp_path):
    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 65536, (5, 6, 3), dtype=np.uint16)
    images.write_png(tmp_path / "c.png", rgb)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "c.png"), cv2.IMREAD_UNCHANGED), rgb[:, :, ::-1])
    np.testing.assert_array_equal(images.read_png(tmp_path / "c.png"), rgb)
    rgba = rng.integers(0, 256, (4, 3, 4), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), rgba[:, :, [2, 1, 0, 3]])  # OpenCV writes BGRA
    np.testing.assert_array_equal(images.read_png(tmp_path / "a.png"), rgba)
    grey = rng.integers(0, 256, (3, 4), dtype=np.uint8)
    images.write_png(tmp_path / "g.png", grey)
    np.testing.assert_array_equal(images.read_png(tmp_path / "g.png"), grey)


def test_unreadable_png_is_a_value_error_naming_the_file(tmp_path):
    good = tmp_path / "good.png"
    images.write_png(good, np.zeros((40, 50), np.uint8))
    (tmp_path / "short.png").write_bytes(good.read_bytes()[:20])
    (tmp_path / "empty.png").write_bytes(b"")
    for name in ("short.png", "empty.png", "missing.png"):
        with pytest.raises(ValueError, match=name):
            images.read_png(tmp_path / name)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        images.write_png(tmp_path / "two.png", np.zeros((2, 2, 2), np.uint8))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.png", "good.png", "short.png"]


def test_output_checks_create_nothing_and_accept_what_can_be_written(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.json").write_text("{}")
    assert outputs.output_dir(tmp_path / "a" / "b", files=["x.json"]) == tmp_path / "a" / "b"
    assert outputs.output_dir(tmp_path / "run", files=["metrics.json"], dirs=["renders"]) == tmp_path / "run"
    assert outputs.output_file(tmp_path / "run" / "metrics.json", inputs=[tmp_path / "a.json"])
    assert sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")) == ["run", "run/metrics.json"]
    (tmp_path / "m").mkdir()
    with pytest.raises(outputs.OutputError, match=r"/m: is a folder where this command writes a file"):
        outputs.output_dir(tmp_path, files=["m"])
