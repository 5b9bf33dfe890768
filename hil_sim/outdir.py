"""A run's output folder, owned for the run: locked, written under temporary names, renamed at the end.

``with OutputDir(Path("out")) as od:`` locks ``out/.cangrip.lock`` (a second run into the same folder is
refused at once), and gives ``od.staging``, a fresh folder inside ``out`` where the run writes its files;
``od.commit()`` moves them into ``out`` (each by an atomic rename), so a reader never sees a half-written
``run.log`` or the report of another run, and a run that fails leaves the previous outputs as they were.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
from pathlib import Path
from types import TracebackType
from typing import IO, Self

__all__ = ["OutputDir", "OutputError", "check_out_dir"]

LOCK_NAME = ".cangrip.lock"


class OutputError(ValueError):
    """The output folder cannot be the run's: not a folder, not writable, or another run holds it."""


def check_out_dir(out: Path) -> None:
    """Make ``out`` (a folder) and prove it writable, or OutputError in one line: a file there, a file on its
    path, a folder this user cannot write, a full or read-only disk are found before the simulation runs."""
    probe = out
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        what = "is a file" if probe == out else f"is under {probe}, which is not a folder"
        raise OutputError(f"--out {out}: {what}")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out) as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise OutputError(f"--out {out}: cannot write there: {exc.strerror or exc}") from None


class OutputDir:
    """The output folder of one run (see the module docstring)."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.staging = out  # set on entry
        self._lock: IO[str] | None = None

    def __enter__(self) -> Self:
        check_out_dir(self.out)
        lock = open(self.out / LOCK_NAME, "a+", encoding="ascii")
        try:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip() or "?"
            lock.close()
            raise OutputError(f"--out {self.out}: another cangrip run (pid {holder}) is writing there") from None
        lock.seek(0)
        lock.truncate()
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        self._lock = lock
        self.staging = Path(tempfile.mkdtemp(prefix=".partial-", dir=self.out))
        return self

    def commit(self) -> list[Path]:
        """Move every file of the staging folder into the output folder (atomic renames); returns them."""
        moved = []
        for p in sorted(self.staging.iterdir()):
            target = self.out / p.name
            os.replace(p, target)
            moved.append(target)
        return moved

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)
        if self._lock is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._lock.fileno(), fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None
