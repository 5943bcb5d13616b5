"""Atomic file writes: a reader, or a kill at any moment, sees the old file or the new one, whole.

Every file the project writes for later use (checkpoints, ``config.yaml``, results, ONNX graphs)
goes through :func:`atomic_path`: the content is written to a hidden temporary file beside the
target, flushed to disk (``fsync``), renamed over the target (``os.replace``, atomic on POSIX
within one file system) and the folder's entry flushed too. A crash before the rename leaves the
target as it was, and at worst a hidden ``.<stem>.<pid>.<tag>.tmp<suffix>`` beside it (the
suffix kept for writers that go by it).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _name_the_target(exc: OSError, tmp: Path, path: Path) -> None:
    """An error of writing ``path`` names ``path``, not its hidden temporary file (a read-only
    folder, a full disk): the temporary name means nothing to the user, who never gave it."""
    if exc.filename is None or str(exc.filename) == str(tmp):
        exc.filename = str(path)
    if exc.filename2 is not None and str(exc.filename2) in (str(tmp), str(path)):
        exc.filename2 = None


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path for the ``with`` block to write ``path``'s new content to; published
    over ``path`` when the block ends without an exception, removed when it raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        yield tmp
        _fsync(tmp)
        os.replace(tmp, path)
        _fsync(path.parent)
    except OSError as exc:
        _name_the_target(exc, tmp, path)
        raise
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))
