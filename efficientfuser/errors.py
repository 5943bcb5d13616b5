"""The one base of every error meant for the user, and how the CLI prints it.

A :class:`UserError` is a problem with what the user gave (a file, a flag, a config field), not
a bug in the project: its message starts with the file or the field at fault, and the CLI prints
it as one line, ``error: <file or field>: <what>``, with exit status 2. Everything else is a bug
and keeps its traceback. Each package raises its own subclass (``ConfigError``, ``DataError``,
``WeightsError``, ...), so callers can still tell the kinds apart.
"""

from __future__ import annotations

# the exit status of a run refused for a bad input
USER_ERROR_STATUS = 2

# operating-system errors that name a file the user gave (a missing --data folder, an --out
# that is a file, a results path without read permission): reported as user errors too
FILE_ERRORS = (FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError, PermissionError)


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
