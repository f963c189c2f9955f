"""Up-front checks of a command's outputs: can they be written, and do they spare the inputs?

Every command calls :func:`output_dir` or :func:`output_file` on what it will write
before it starts the work, so that a bad ``--out`` costs nothing: no render is thrown
away, no computed calibration is lost. The checks create, change and delete nothing.
A problem raises :class:`OutputError` (a ValueError) whose text is ``PATH: problem``;
the command line prints it as ``spherecat CMD: PATH: problem`` and exits with 2.

What is checked:

- the path is not empty (``--out ''`` would silently mean the current folder);
- a folder is a folder, or can be created: its nearest existing ancestor is a
  writable folder (not a file: ``--out file/sub``);
- a file is not a folder, and its folder exists and is writable (a file is replaced
  by a rename in its folder, so the folder's permission is what counts);
- nothing written replaces an input: two paths are the same file when they resolve
  to the same place (symbolic links followed) or are links to one inode;
- no input lies inside a folder the command writes into or deletes (``renders/``,
  ``figures/``: a render would replace ``renders/view_000.png``, ``--rerender`` deletes
  the whole folder);
- an output file's path does not end in a separator (``newname/`` names a folder).

Writability is ``os.access(folder, W_OK | X_OK)``: it answers for the real user
(root may write anywhere) and says no on a read-only file system.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path


class OutputError(ValueError):
    """An output a command cannot or must not write; the text is ``PATH: problem``."""


def _path(path: str | os.PathLike, what: str) -> Path:
    if not str(os.fspath(path)).strip():
        raise OutputError(f"{what}: empty path (give a name; '.' is the current folder)")
    return Path(path)


def _writable(folder: Path) -> bool:
    return os.access(folder, os.W_OK | os.X_OK)


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _spare_inputs(target: Path, inputs: Iterable[str | os.PathLike | None]) -> None:
    for source in inputs:
        if source is not None and str(source) and _same_file(target, Path(source)):
            alias = "" if Path(source) == target else f" ({source})"
            raise OutputError(f"{target}: is an input of this command{alias}; it must not be overwritten: "
                              "choose another output")


def _inside(path: Path, folder: Path) -> bool:
    """``path`` resolves to a place inside ``folder`` (symbolic links followed)."""
    return path.resolve().is_relative_to(folder.resolve())


def _spare_input_folders(sub: Path, inputs: list) -> None:
    """No input lies in the folder ``sub``, which the command writes into and may delete."""
    for source in inputs:
        if source is not None and str(source) and _inside(Path(source), sub):
            raise OutputError(f"{sub}: holds {source}, an input of this command; this command writes into "
                              "(and may delete) that folder: move the input or choose another output")


def _creatable(folder: Path) -> None:
    """``folder`` (which does not exist) can be made: its nearest existing ancestor is a writable folder."""
    ancestor = folder.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputError(f"{folder}: cannot be created: {ancestor} is a file, not a folder")
    if not _writable(ancestor):
        raise OutputError(f"{folder}: cannot be created: {ancestor} is not writable")


def output_dir(path: str | os.PathLike, *, files: Iterable[str] = (), dirs: Iterable[str] = (),
               inputs: Iterable[str | os.PathLike | None] = (), what: str = "--out") -> Path:
    """Check an output folder before a command writes into it; returns it as a Path.

    path: the folder (created later by the command if missing). files, dirs: names
    the command writes inside it, as files and as folders. inputs: files the command
    reads, none of which ``files`` may replace nor ``dirs`` hold. what: the option named when ``path``
    is empty. Raises OutputError (``PATH: problem``).
    """
    folder = _path(path, what)
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: exists and is not a folder")
    if not folder.exists():
        _creatable(folder)
        return folder
    if not _writable(folder):
        raise OutputError(f"{folder}: folder is not writable")
    inputs = list(inputs)
    for name in files:
        target = folder / name
        if target.is_dir():
            raise OutputError(f"{target}: is a folder where this command writes a file")
        _spare_inputs(target, inputs)
    for name in dirs:
        sub = folder / name
        if sub.exists() and not sub.is_dir():
            raise OutputError(f"{sub}: exists and is not a folder")
        if sub.is_dir() and not _writable(sub):
            raise OutputError(f"{sub}: folder is not writable")
        _spare_input_folders(sub, inputs)
    return folder


def output_file(path: str | os.PathLike, *, inputs: Iterable[str | os.PathLike | None] = (),
                what: str = "--out") -> Path:
    """Check an output file before a command writes it; returns it as a Path.

    Its folder must exist (a mistyped folder is not created) and be writable; the file
    must not be a folder (nor a path ending in a separator) nor one of ``inputs``.
    Raises OutputError (``PATH: problem``).
    """
    target = _path(path, what)
    if str(os.fspath(path)).endswith(tuple(sep for sep in (os.sep, os.altsep) if sep)):
        raise OutputError(f"{os.fspath(path)}: ends in a separator, so it names a folder; give a file name")
    if target.is_dir():
        raise OutputError(f"{target}: is a folder; give a file name")
    folder = target.parent
    if not folder.exists():
        raise OutputError(f"{target}: the folder {folder} does not exist")
    if not folder.is_dir():
        raise OutputError(f"{target}: {folder} is not a folder")
    if not _writable(folder):
        raise OutputError(f"{target}: the folder {folder} is not writable")
    _spare_inputs(target, inputs)
    return target
