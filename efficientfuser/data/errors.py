"""The one error type of the data package: it names the file, the field and the kind."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from efficientfuser.errors import UserError

# The kinds of problem ``data check`` counts.
MISSING_FILE = "missing_file"
UNREADABLE_FILE = "unreadable_file"
UNREADABLE_IMAGE = "unreadable_image"
IMAGE_SIZE = "image_size"
IMAGE_FORMAT = "image_format"
MISSING_KEY = "missing_key"
NON_FINITE = "non_finite"
BAD_VALUE = "bad_value"
BAD_COMMAND = "bad_command"
UNSAFE_PICKLE = "unsafe_pickle"
NO_SAMPLES = "no_samples"
DUPLICATE_KEY = "duplicate_key"  # a JSON object giving one key twice
NOT_A_NUMBER = "not_a_number"  # a true/false where a number belongs
OUT_OF_RANGE = "out_of_range"  # a finite number no real frame holds (a speed of -500 m/s)
FRAME_GAP = "frame_gap"  # a route's frame numbers skip (0003 -> 0014)


class DataError(UserError, ValueError):
    """Bad or missing data. ``str(err)`` reads ``<file>: <field>: <message>``."""

    def __init__(self, path: str | Path | None, field: Optional[str], message: str, kind: str = BAD_VALUE) -> None:
        self.path = None if path is None else str(path)
        self.field = field
        self.kind = kind
        self.detail = message
        parts = [p for p in (self.path, field, message) if p]
        super().__init__(": ".join(parts))

    def __reduce__(self):  # picklable, so that a loader worker can hand it back whole
        return (type(self), (self.path, self.field, self.detail, self.kind))

    def as_dict(self) -> dict[str, Optional[str]]:
        return {"kind": self.kind, "path": self.path, "field": self.field, "message": self.detail}
