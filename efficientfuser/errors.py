"""The one base of every error meant for the user, and how the CLI prints it.

A :class:`UserError` is a problem with what the user gave (a file, a flag, a config field), not
a bug in the project: its message starts with the file or the field at fault, and the CLI prints
it as one line, ``error: <file or field>: <what>``, with exit status 2. Everything else is a bug
and keeps its traceback. Each package raises its own subclass (``ConfigError``, ``DataError``,
``WeightsError``, ...), so callers can still tell the kinds apart.
"""

from __future__ import annotations

import errno

# the exit status of a run refused for a bad input
USER_ERROR_STATUS = 2

# operating-system errors that name a file the user gave (a missing --data folder, an --out
# that is a file, a results path without read permission): reported as user errors too
FILE_ERRORS = (FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError, PermissionError)

# operating-system errors of the disk a command writes to, not of the program: a full disk or
# quota, a file-size limit (``ulimit -f``), a read-only file system
WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS})


class UserError(Exception):
    """A bad input; ``str(err)`` reads ``<file or field>: <what is wrong>``."""


class CommandError(UserError, RuntimeError):
    """A command's flags do not make sense together (e.g. neither --onnx nor --lanes)."""


def one_line(exc: BaseException) -> str:
    """The message of a user-facing error on one line: ``<file or field>: <what>``."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    return "; ".join(part.strip() for part in text.splitlines() if part.strip())


def os_error_line(exc: OSError, output: str) -> str | None:
    """An operating-system error as one line: ``<file>: <what>`` where it names its file,
    ``<output>: <what>`` (``output``: what the command writes) for a write error that names
    none (a full disk, a file-size limit); None for any other, a bug that keeps its traceback."""
    if exc.filename is not None:
        return one_line(exc)
    if exc.errno in WRITE_ERRNOS:
        return f"{output}: {exc.strerror or one_line(exc)}"
    return None
