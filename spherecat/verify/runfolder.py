"""A run's output folder that a reader never sees in a mixed state.

A validation run (or a suite) writes its outputs (calib.json, metrics.json, the report,
figures/) into ``OUT/.incoming/`` and, once all of them are written, moves them into
``OUT/``, replacing the previous run's. From its start until that switch is done, the
file ``OUT/INCOMPLETE`` says that the folder is being written: the outputs beside it
are the previous run's, whole, and ``OUT/renders/`` may already hold the new run's
views. A run that is killed leaves the marker (and ``.incoming/``, which the next run
clears); :func:`check_complete` refuses such a folder as a baseline.

The switch is one ``os.replace`` per file or folder (atomic each), metrics.json last,
then the marker's removal: a reader that checks the marker first never reads two runs'
files as one.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from spherecat.io.atomic import write_bytes

MARKER = "INCOMPLETE"
INCOMING = ".incoming"
#: Moved in last: the file readers (and --baseline) take as the run's record.
RECORD = "metrics.json"


class RunFolder:
    """``with RunFolder(out_dir) as incoming:`` write every output under ``incoming``;
    a normal exit switches them into ``out_dir``, an exception leaves the marker."""

    def __init__(self, out_dir):
        self.out_dir = Path(out_dir)
        self.incoming = self.out_dir / INCOMING

    def __enter__(self) -> Path:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        write_bytes(self.out_dir / MARKER, (
            f"A spherecat run started at {time.strftime('%Y-%m-%dT%H:%M:%S%z')} (process {os.getpid()}) is writing "
            "this folder and has not finished. The reports, calib.json and metrics.json beside this file are "
            "from an earlier run; renders/ may already be this run's.\n").encode("utf-8"))
        if self.incoming.exists():
            shutil.rmtree(self.incoming)
        self.incoming.mkdir()
        return self.incoming

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self._switch()

    def _switch(self) -> None:
        entries = sorted(self.incoming.iterdir(), key=lambda p: p.name == RECORD)
        for entry in entries:
            target = self.out_dir / entry.name
            if entry.is_dir() and target.is_dir():
                target.rename(self.incoming / f".old-{entry.name}")  # os.replace cannot replace a full folder
            os.replace(entry, target)
        (self.out_dir / MARKER).unlink()
        shutil.rmtree(self.incoming)


def check_complete(folder, what: str) -> None:
    """ValueError naming ``what`` when ``folder`` carries the INCOMPLETE marker."""
    if (Path(folder) / MARKER).exists():
        raise ValueError(f"{what}: {folder}: marked {MARKER} (a run into it did not finish); its files may "
                         "belong to different runs")
