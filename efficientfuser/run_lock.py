"""One job at a time in an output folder: an advisory lock held while a job writes the folder.

:func:`folder_lock` takes an exclusive ``flock`` on ``<folder>/.lock`` for the ``with`` block and
writes the holder (pid, host, command) into that file. The operating system drops the lock when
the holder's file is closed, so a job that ends, crashes or is killed frees its folder at once;
nothing stale is left to clean. A second job asking for the folder meanwhile is refused with
:class:`FolderBusy`, one line naming the holder (exit status 2). Within one process the lock is
re-entrant (a sweep that holds its folder may train into a run folder below it, or name the same
folder twice). The file itself stays: removing it on release would let two jobs lock two files
of one name.
"""

from __future__ import annotations

import fcntl
import os
import socket
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from efficientfuser.errors import UserError

LOCK_FILE = ".lock"

# folders this process holds -> how many times (the lock is re-entrant within a process)
_HELD: dict[Path, int] = {}


class FolderBusy(UserError):
    """An output folder another job is writing."""


def holder_text() -> str:
    """Who holds a lock: this process's pid, host and command line."""
    return f"pid {os.getpid()} on {socket.gethostname()}: {' '.join(sys.argv) or sys.executable}"


def _refuse(folder: Path, fd: int) -> FolderBusy:
    try:
        holder = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
    finally:
        os.close(fd)
    return FolderBusy(
        f"{folder}: in use by another job ({holder or 'holder not recorded yet'}); "
        "wait for it to end, or give another output folder"
    )


@contextmanager
def folder_lock(folder: str | Path) -> Iterator[Path]:
    """Hold ``folder`` (made if missing) for the ``with`` block; :class:`FolderBusy` if another
    job holds it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = folder.resolve()
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield folder
        finally:
            _HELD[key] -= 1
        return
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise _refuse(folder, fd) from None
    except OSError:  # a file system without locks: say so rather than run unguarded
        os.close(fd)
        raise
    _HELD[key] = 1
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, (holder_text() + "\n").encode(), 0)
        yield folder
    finally:
        del _HELD[key]
        os.close(fd)  # releases the lock
