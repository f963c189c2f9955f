"""Input checks and chunking shared by the model (numpy only).

Every public function of the model takes array-likes through :func:`as_array` and
scalars through :func:`as_number`, so a bad argument gets the same clear error
everywhere: a ``ValueError`` that starts with the argument's name, for a wrong shape,
a value float64 cannot represent, and for booleans, text and complex numbers, which
numpy would otherwise coerce silently (``"50"`` to 50.0, True to 1.0, 1+2j to 1.0).
One exception type lets a file reader prefix the file name to any of them.

The vectorised kernels work on flat arrays in chunks (:func:`chunks`): one pass over
1e6 points is about 3x slower than chunks that keep the working set in cache.
"""

from __future__ import annotations

import numbers
import reprlib

import numpy as np

#: Points per forward-projection chunk: the closed form keeps ~40 temporaries of n
#: float64, so 16384 points (~5 MB) is the largest chunk that measured as fast per
#: point as a small one.
FP_CHUNK = 16384
#: Directions per backprojection chunk. BP does little arithmetic per direction, so
#: memory traffic dominates: 8192 keeps the working set of a chunk (the camera's
#: included) within a 2 MB L2 cache, which makes the cost per direction independent of n.
BP_CHUNK = 8192

_F64_MAX = np.finfo(np.float64).max


def as_array(value, name: str, last: int) -> np.ndarray:
    """``value`` as a float64 array of shape (..., last).

    Raises ValueError naming ``name`` for a wrong shape, a number that float64
    cannot represent (an int beyond 1.8e308, a long double beyond it), booleans, text
    or complex numbers.
    """
    arr = as_float64(value, name)
    if arr.ndim == 0 or arr.shape[-1] != last:
        raise ValueError(f"{name}: expected shape (..., {last}), got {arr.shape}")
    return arr


def as_number(value, name: str) -> float:
    """One real number as a Python float; ValueError naming ``name`` for bool, text,
    complex, other shapes or a value float64 cannot represent."""
    arr = as_float64(value, name, items=True)
    if arr.shape != ():
        raise ValueError(f"{name}: expected one number, got shape {arr.shape}")
    return float(arr)


def chunks(n: int, size: int):
    """Slices ``[lo, hi)`` covering ``range(n)`` in steps of ``size``."""
    for lo in range(0, n, size):
        yield slice(lo, min(lo + size, n))


def as_float64(value, name: str, items: bool = False) -> np.ndarray:
    """``value`` as a float64 array of any shape, without numpy's silent coercions
    (the errors of :func:`as_array`).

    numpy turns a list that mixes booleans with numbers into numbers; ``items=True``
    also checks the items of nested lists one by one, for parameters (a few numbers),
    where a stray True must not become 1 mm.
    """
    if items:
        _check_items(value, name)
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:       # ragged nested sequences
        raise ValueError(f"{name}: expected numbers: {exc}") from None
    kind = raw.dtype.kind
    if kind in "biuf":
        if kind == "b":
            raise ValueError(f"{name}: expected numbers, got booleans")
        with np.errstate(over="ignore"):
            arr = raw.astype(np.float64, copy=False)
        if kind == "f" and raw.dtype.itemsize > 8:
            with np.errstate(invalid="ignore"):
                lost = np.isfinite(raw) & ~np.isfinite(arr)
            if np.any(lost):
                raise ValueError(f"{name}: a value beyond float64's range ({_F64_MAX:.3g})")
        return arr
    if kind == "c":
        raise ValueError(f"{name}: expected real numbers, got complex")
    if kind in "USV":
        raise ValueError(f"{name}: expected numbers, got text {reprlib.repr(value)}")
    # Object arrays: Python ints too large for int64, Decimals, or anything else.
    for item in raw.flat:
        if isinstance(item, (bool, np.bool_, str, bytes, complex, np.complexfloating)) \
                or not isinstance(item, numbers.Real):
            raise ValueError(
                f"{name}: expected numbers, got {type(item).__name__} {reprlib.repr(item)}")
    try:
        return raw.astype(np.float64)
    except OverflowError:
        raise ValueError(f"{name}: a value beyond float64's range ({_F64_MAX:.3g})") from None


def _check_items(value, name):
    """ValueError naming ``name`` for a boolean item of nested lists and tuples."""
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: expected a real number, got bool {value!r}")
    if isinstance(value, (list, tuple)):
        for item in value:
            _check_items(item, name)
