"""spherecat.io: image files and up-front output checks.

References: OpenCV's own file reader and writer (``cv2.imread``/``cv2.imwrite``, BGR
order) for the PNG codec's channel order and bit depth; the file system itself
(links, folders, permissions) for the output checks.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from spherecat.io import images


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
