"""The calibration chessboard: its corners, edges and outline in the board frame.

Board frame (millimetres): inner corner (i, j), with i < cols and j < rows, sits at
(i*square, j*square, 0); its index is k = j*cols + i. The checkers span one square
beyond the inner corners on every side, so the checker area is (cols + 1) x (rows + 1)
squares, from -square to cols*square in x and from -square to rows*square in y. A
white quiet zone of ``border`` squares surrounds it; the outline is the outer edge of
that zone.

Checker square (a, b), a = floor(x / square) and b = floor(y / square), with
-1 <= a <= cols - 1 and -1 <= b <= rows - 1, is dark when a + b has the parity
:attr:`Board.DARK_PARITY` (:meth:`Board.is_dark`): the renderer paints the squares
with it and the detector's colour rule reads it, so both use this one definition.

The printed face is the board's -z side. A pose maps board to camera coordinates,
X = R P + t, so a board seen head-on by a camera has R[:, 2] pointing away from the
camera (as OpenCV's calibrateCamera poses do); seen in the mirror, its printed face
looks at the mirror and R[:, 2] points away from the mirror.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar
from numbers import Integral, Real

import numpy as np


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class Board:
    """A chessboard with ``cols`` x ``rows`` inner corners and square side ``square`` mm.

    ``border`` is the width of the white quiet zone around the checkers, in squares
    (at least one, so that the outermost squares keep their contrast).

    Raises ValueError naming the argument when cols or rows is not an integer >= 2,
    square is not a finite number > 0, or border is not a finite number >= 1.
    """

    cols: int
    rows: int
    square: float
    border: float = 1.0

    #: Parity of a + b for the dark checker squares (a, b): 0 makes the square next to
    #: the board origin, between inner corners (0, 0) and (1, 1), dark, and so the four
    #: outer corner squares of boards with even corner counts.
    DARK_PARITY: ClassVar[int] = 0

    def __post_init__(self) -> None:
        for name in ("cols", "rows"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, Integral) or value < 2:
                raise ValueError(f"{name}: must be an integer >= 2, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name, low, strict in (("square", 0.0, True), ("border", 1.0, False)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
                raise ValueError(f"{name}: must be a finite number, got {value!r}")
            if value < low or (strict and value == low):
                raise ValueError(f"{name}: must be {'>' if strict else '>='} {low:g}, got {value!r}")
            object.__setattr__(self, name, float(value))

    #: ``COLSxROWSxSQUARE`` with an optional ``+BORDER`` (squares): the one syntax of a
    #: board on the command line (``8x6x12``, ``8x6x12.5+1.5``).
    SPEC: ClassVar[re.Pattern] = re.compile(
        r"(?P<cols>\d+)[xX](?P<rows>\d+)[xX](?P<square>\d+(?:\.\d*)?|\.\d+)(?:\+(?P<border>\d+(?:\.\d*)?|\.\d+))?")

    @classmethod
    def parse(cls, text: str) -> "Board":
        """The board written as ``COLSxROWSxSQUARE[+BORDER]``: inner corners along x and y,
        the square side in mm and, optionally, the white border in squares (default 1).

        ``8x6x12`` is the paper's board (8 x 6 inner corners, 12 mm squares);
        ``8x6x12+2`` the same with a 2-square quiet zone. Raises ValueError quoting the
        text when it does not match, or naming the field whose value is out of range.
        """
        match = cls.SPEC.fullmatch(str(text).strip())
        if match is None:
            raise ValueError(f"board {text!r}: expected COLSxROWSxSQUARE[+BORDER], e.g. 8x6x12 or 8x6x12+1 "
                             "(inner corners, square side in mm, border in squares)")
        border = match["border"]
        try:
            return cls(int(match["cols"]), int(match["rows"]), float(match["square"]),
                       1.0 if border is None else float(border))
        except ValueError as exc:
            raise ValueError(f"board {text!r}: {exc}") from None

    @property
    def spec(self) -> str:
        """This board in :meth:`parse`'s syntax (``8x6x12+1``)."""
        return f"{self.cols}x{self.rows}x{self.square:g}+{self.border:g}"

    @staticmethod
    def is_dark(a, b) -> np.ndarray:
        """bool array (broadcast of a and b): checker square (a, b) is dark.

        a, b: integer square indices, a = floor(x / square), b = floor(y / square) in
        the board frame (the square between inner corners (i, j) and (i + 1, j + 1) is
        (i, j)). Says nothing of whether (a, b) lies on the checker area.
        """
        return np.mod(np.asarray(a) + np.asarray(b), 2) == Board.DARK_PARITY

    @property
    def n(self) -> int:
        """Number of inner corners, cols * rows."""
        return self.cols * self.rows

    @cached_property
    def points(self) -> np.ndarray:
        """(n, 3) inner corners in the board frame, mm; row k = j*cols + i is corner (i, j)."""
        j, i = np.divmod(np.arange(self.n), self.cols)
        pts = np.stack([i * self.square, j * self.square, np.zeros(self.n)], axis=-1)
        return _readonly(pts.astype(np.float64))

    @cached_property
    def center(self) -> np.ndarray:
        """(3,) centre of the inner-corner grid (and of the checker area), board frame, mm."""
        return _readonly(
            np.array([(self.cols - 1) * self.square / 2, (self.rows - 1) * self.square / 2, 0.0])
        )

    def _rectangle(self, extra: float) -> np.ndarray:
        x0, x1 = -self.square * (1 + extra), self.square * (self.cols + extra)
        y0, y1 = -self.square * (1 + extra), self.square * (self.rows + extra)
        return _readonly(np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]]))

    @cached_property
    def checker_outline(self) -> np.ndarray:
        """(4, 3) corners of the checker area (no border), board frame, mm.

        Order: (x0, y0), (x1, y0), (x1, y1), (x0, y1), with x0 = y0 = -square,
        x1 = cols*square, y1 = rows*square.
        """
        return self._rectangle(0.0)

    @cached_property
    def outline(self) -> np.ndarray:
        """(4, 3) outer corners of the whole board (checkers plus white border), mm.

        Same order as ``checker_outline``, each side pushed out by border*square. This
        convex polygon is the board's physical extent, for rendering and occlusion tests.
        """
        return self._rectangle(self.border)

    @cached_property
    def checker_boundary(self) -> np.ndarray:
        """(2*(cols + rows) + 4, 3) points on the checker area's edge, one per square corner.

        The outermost square corners of the pattern, walked around the checker area;
        their images bound the board's image, for in-image tests.
        """
        xs = self.square * np.arange(-1, self.cols + 1)
        ys = self.square * np.arange(-1, self.rows + 1)
        x0, x1, y0, y1 = xs[0], xs[-1], ys[0], ys[-1]
        loop = np.concatenate(
            [
                np.stack([xs[:-1], np.full(xs.size - 1, y0)], axis=-1),
                np.stack([np.full(ys.size - 1, x1), ys[:-1]], axis=-1),
                np.stack([xs[::-1][:-1], np.full(xs.size - 1, y1)], axis=-1),
                np.stack([np.full(ys.size - 1, x0), ys[::-1][:-1]], axis=-1),
            ]
        )
        return _readonly(np.concatenate([loop, np.zeros((loop.shape[0], 1))], axis=-1))

    @cached_property
    def square_edges(self) -> np.ndarray:
        """(E, 2) int pairs of indices of adjacent inner corners (one square side each).

        First the edges along x, (k, k + 1), then those along y, (k, k + cols);
        E = (cols - 1)*rows + cols*(rows - 1).
        """
        k = np.arange(self.n).reshape(self.rows, self.cols)
        along_x = np.stack([k[:, :-1].ravel(), k[:, 1:].ravel()], axis=-1)
        along_y = np.stack([k[:-1, :].ravel(), k[1:, :].ravel()], axis=-1)
        return _readonly(np.concatenate([along_x, along_y]))
