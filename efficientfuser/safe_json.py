"""The one reader of JSON files a user hands the project (results files, measurements, records).

``json.loads`` alone turns hostile text into a traceback: nesting 100,000 deep raises
``RecursionError``, an integer of 5,000 digits ``ValueError`` from Python's digit limit, and a
key given twice is kept silently, its last value winning. Here each is a :class:`JSONFileError`
naming the file: the text is bounded in size before it is parsed, integers in digits as they
are parsed, nesting in depth after (the parser's own recursion error stops anything far deeper
before it costs anything), and a repeated key in any object is refused
(:class:`DuplicateKeyError`). Valid files read exactly as ``json.loads`` reads them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from efficientfuser.errors import UserError

MAX_JSON_BYTES = 64 << 20  # a results file of thousands of drives is a few MB
MAX_DEPTH = 64  # the project's files nest a handful of levels
MAX_INT_DIGITS = 100  # a frame count or an infraction count has a few


class JSONFileError(UserError, ValueError):
    """A JSON text refused; ``str(err)`` is ``<file>: <problem>``, ``.detail`` the problem alone."""

    def __init__(self, where: str, detail: str) -> None:
        self.where, self.detail = where, detail
        super().__init__(f"{where}: {detail}")

    def __reduce__(self):  # picklable, so that a loader worker can hand it back whole
        return (type(self), (self.where, self.detail))


class DuplicateKeyError(JSONFileError):
    """An object that gives one key (``.key``) twice."""

    def __init__(self, where: str, key: str) -> None:
        self.key = key
        super().__init__(where, f"the key {key!r} is given twice in one object")

    def __reduce__(self):
        return (type(self), (self.where, self.key))


def _int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise _Refused(f"an integer of {digits} digits (at most {MAX_INT_DIGITS}); refused")
    return int(text)


def _object(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise _Duplicate(key)
            seen.add(key)
    return out


class _Duplicate(ValueError):
    """Raised inside the parser; :func:`loads` turns it into a :class:`DuplicateKeyError`."""


class _Refused(ValueError):
    """Raised inside the parser for a value past a bound; :func:`loads` names the file."""


def _depth_over(value: Any, limit: int) -> bool:
    """Whether ``value`` nests lists and objects deeper than ``limit`` (no recursion)."""
    stack = [(value, 1)]
    while stack:
        node, depth = stack.pop()
        children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
        for child in children:
            if isinstance(child, (dict, list)):
                if depth + 1 > limit:
                    return True
                stack.append((child, depth + 1))
    return False


def loads(text: str, where: str, max_depth: int = MAX_DEPTH) -> Any:
    """The value ``text`` holds; ``where`` (the file) starts each error's message."""
    try:
        value = json.loads(text, parse_int=_int, object_pairs_hook=_object)
    except _Duplicate as exc:
        raise DuplicateKeyError(where, exc.args[0]) from None
    except _Refused as exc:
        raise JSONFileError(where, str(exc)) from None
    except RecursionError:
        raise JSONFileError(where, f"nested deeper than {max_depth} levels; refused") from None
    except ValueError as exc:  # JSONDecodeError
        raise JSONFileError(where, f"not valid JSON ({' '.join(str(exc).split())})") from None
    if _depth_over(value, max_depth):
        raise JSONFileError(where, f"nested deeper than {max_depth} levels; refused")
    return value


def read_json(path: str | Path, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_DEPTH) -> Any:
    """The value the JSON file at ``path`` holds (UTF-8, at most ``max_bytes``). A missing or
    unreadable file raises its ``OSError``; text that is not UTF-8 or not JSON, too large, too
    deep, or with an integer past :data:`MAX_INT_DIGITS` digits a :class:`JSONFileError`."""
    path = Path(path)
    with path.open("rb") as f:
        raw = f.read(max_bytes + 1)
    if len(raw) > max_bytes:
        raise JSONFileError(str(path), f"more than {max_bytes} bytes; refused unread")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise JSONFileError(str(path), f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    return loads(text, str(path), max_depth)
