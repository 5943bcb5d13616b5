"""Data roots: what ``--data`` and ``--val`` name.

A root is a dataset folder (searched for route folders) or a ``packed_data.npy``. A training
takes one root, several (``--data A B C``), or list files of them: a ``.txt`` file with one
root a line, blank lines and lines starting with ``#`` skipped, relative roots taken from the
list file's folder. The same root twice (by its real path) is refused, as is a list without
roots, so that no root is read twice or silently dropped.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Union

from .errors import BAD_VALUE, MISSING_FILE, NO_SAMPLES, UNREADABLE_FILE, DataError

LIST_SUFFIX = ".txt"

# one root, or several (each a root or a list file)
DataSpec = Union[str, Path, Sequence[Union[str, Path]]]


def data_roots(spec: DataSpec) -> list[Path]:
    """The roots ``spec`` names, list files expanded, in the order given."""
    items = [spec] if isinstance(spec, (str, Path)) else list(spec)
    if not items:
        raise DataError(None, "data", "no data roots given", kind=BAD_VALUE)
    roots: list[Path] = []
    for item in items:
        path = Path(item)
        roots += read_list_file(path) if is_list_file(path) else [path]
    for root in roots:
        _refuse_other_files(root)
    _refuse_repeats(roots)
    return roots


def _refuse_other_files(root: Path) -> None:
    """A root that exists is a folder or a ``.npy`` packed index: any other file is refused as
    what it is (not as a missing folder)."""
    if root.exists() and not root.is_dir() and root.suffix != ".npy":
        what = "a list file inside a list file" if root.suffix == LIST_SUFFIX else "a file"
        raise DataError(
            root, None, f"is {what}, not a dataset folder (of route folders) or a packed_data.npy", kind=BAD_VALUE
        )


def is_list_file(path: Path) -> bool:
    return path.suffix == LIST_SUFFIX and not path.is_dir()


def read_list_file(path: Path) -> list[Path]:
    """The roots of a list file: one a line, ``#`` lines and blank lines skipped, relative
    paths taken from the list file's folder. A list file inside a list file is not expanded."""
    if not path.is_file():
        raise DataError(path, None, "no such list file of data roots", kind=MISSING_FILE)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(path, None, f"not a readable list of data roots ({exc})", kind=UNREADABLE_FILE) from exc
    roots = []
    for line in text.splitlines():
        entry = line.strip()
        if entry and not entry.startswith("#"):
            root = Path(entry)
            roots.append(root if root.is_absolute() else path.parent / root)
    if not roots:
        raise DataError(
            path, None, "lists no data roots (one a line; blank lines and # comments are skipped)", kind=NO_SAMPLES
        )
    return roots


def _refuse_repeats(roots: list[Path]) -> None:
    first: dict[str, Path] = {}
    for root in roots:
        real = os.path.realpath(root)
        if real in first:
            same = "" if str(first[real]) == str(root) else f" (first as {first[real]})"
            raise DataError(root, None, f"the same data root given twice{same}", kind=BAD_VALUE)
        first[real] = root


def describe_roots(roots: Sequence[Path]) -> str:
    """The roots for a message: one path, or the paths joined."""
    return ", ".join(str(r) for r in roots)
