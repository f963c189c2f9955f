"""Choose the Mitsuba variant: ``llvm_ad_rgb`` when a usable libLLVM (>= 16) exists.

Dr.Jit JIT-compiles its LLVM back end through whatever libLLVM it loads first, and
Debian 12's LLVM 15 aborts the process ("LLVM ERROR: Cannot select ... fminimum") the
first time a kernel runs. So the library is chosen here, before any variant is set:
:func:`find_libllvm` looks for libLLVM >= 16 (``DRJIT_LIBLLVM_PATH`` first, then the
dynamic linker's cache and the usual library folders) and :func:`choose_variant` points
``DRJIT_LIBLLVM_PATH`` at it, so that Dr.Jit never falls back to an older library it
might find on its own. Without one, rendering uses ``scalar_rgb`` and says so in one
line on stderr.

This module imports neither mitsuba nor drjit.
"""

from __future__ import annotations

import ctypes
import glob
import os
import re
import subprocess
import sys
from dataclasses import dataclass

#: Oldest LLVM whose JIT code Dr.Jit can run (15 lacks the llvm.minimum lowering).
MIN_LLVM = 16
#: Variant used with a usable LLVM, and without one.
LLVM_VARIANT = "llvm_ad_rgb"
SCALAR_VARIANT = "scalar_rgb"

_SEARCH_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/lib/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/usr/lib/llvm-*/lib/libLLVM*.so*",
    "/usr/local/opt/llvm/lib/libLLVM*.dylib",
    "/opt/homebrew/opt/llvm/lib/libLLVM*.dylib",
)
# libLLVM-19.so, libLLVM.so.19.1, libLLVM-14.0.6.so.1, libLLVM-16.dylib
_VERSION_IN_NAME = re.compile(r"libLLVM(?:-(\d+)[\w.]*?\.(?:so|dylib)|\.so\.(\d+))")


@dataclass(frozen=True)
class LLVMLibrary:
    """A libLLVM shared library: its path and major version."""

    path: str
    major: int


def _major_from_name(path: str) -> int | None:
    match = _VERSION_IN_NAME.search(os.path.basename(os.path.realpath(path)))
    if match is None:
        match = _VERSION_IN_NAME.search(os.path.basename(path))
    if match is None:
        return None
    return int(match.group(1) or match.group(2))


def _major_from_library(path: str) -> int | None:
    """Ask the library itself; LLVMGetVersion exists from LLVM 16 on, so its absence means < 16."""
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return None
    try:
        get_version = lib.LLVMGetVersion
    except AttributeError:
        return MIN_LLVM - 1
    major, minor, patch = ctypes.c_uint(), ctypes.c_uint(), ctypes.c_uint()
    get_version(ctypes.byref(major), ctypes.byref(minor), ctypes.byref(patch))
    return int(major.value)


def _candidates() -> list[str]:
    paths: list[str] = []
    try:
        cache = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        cache = ""
    for line in cache.splitlines():
        if "libLLVM" in line and "=>" in line:
            paths.append(line.split("=>", 1)[1].strip())
    for pattern in _SEARCH_GLOBS:
        paths.extend(sorted(glob.glob(pattern)))
    seen: set[str] = set()
    unique = []
    for path in paths:
        real = os.path.realpath(path)
        if real not in seen and os.path.isfile(real):
            seen.add(real)
            unique.append(path)
    return unique


def library_version(path: str) -> int | None:
    """Major version of the libLLVM at ``path``, or None when it cannot be told.

    The version is read from the file name (following symlinks); only a library whose
    name carries no version is loaded to ask it, and then only if it exports the
    LLVM >= 16 entry point, so an old library is never initialised.
    """
    major = _major_from_name(path)
    if major is None and os.path.isfile(path):
        major = _major_from_library(path)
    return major


def find_libllvm() -> LLVMLibrary | None:
    """The newest libLLVM with major version >= 16, or None.

    ``DRJIT_LIBLLVM_PATH``, when set, is the only candidate: a user who points Dr.Jit at
    a library gets that library or the scalar fallback, never a silent substitute.
    """
    forced = os.environ.get("DRJIT_LIBLLVM_PATH")
    if forced:
        major = library_version(forced)
        if major is not None and major >= MIN_LLVM and os.path.isfile(forced):
            return LLVMLibrary(forced, major)
        return None
    best: LLVMLibrary | None = None
    for path in _candidates():
        major = library_version(path)
        if major is not None and major >= MIN_LLVM and (best is None or major > best.major):
            best = LLVMLibrary(path, major)
    return best


def choose_variant(requested: str = "auto", *, stream=None) -> str:
    """The Mitsuba variant to render with, for a ``render.variant`` setting.

    ``"auto"`` gives ``llvm_ad_rgb`` when :func:`find_libllvm` finds a library (and
    points ``DRJIT_LIBLLVM_PATH`` at it), else ``scalar_rgb`` with a one-line notice on
    ``stream`` (stderr by default). An explicit llvm variant without a usable library
    falls back the same way; other explicit variants are returned unchanged. Call this
    before ``mitsuba.set_variant``.
    """
    stream = sys.stderr if stream is None else stream
    if requested != "auto" and not requested.startswith("llvm"):
        return requested
    library = find_libllvm()
    if library is None:
        where = os.environ.get("DRJIT_LIBLLVM_PATH")
        why = f"DRJIT_LIBLLVM_PATH={where} is not libLLVM >= {MIN_LLVM}" if where else \
            f"no libLLVM >= {MIN_LLVM} found (install libllvm19: scripts/setup.sh)"
        print(f"spherecat: {why}; rendering with {SCALAR_VARIANT} (about 3x slower)", file=stream)
        return SCALAR_VARIANT
    os.environ["DRJIT_LIBLLVM_PATH"] = library.path
    return LLVM_VARIANT if requested == "auto" else requested
