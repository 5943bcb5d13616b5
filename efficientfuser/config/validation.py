"""The base of every config section: ``ConfigError``, and checks that name the dotted field."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

from efficientfuser.errors import UserError


class ConfigError(UserError, ValueError):
    """A configuration value is wrong; the message names the dotted field."""


def _check(ok: bool, section: str, name: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{section}.{name}: {message}")


def _non_finite(value: Any) -> bool:
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, (tuple, list)):
        return any(_non_finite(v) for v in value)
    if isinstance(value, dict):
        return any(_non_finite(v) for v in value.values())
    return False


class ConfigSection:
    """A config section: every number finite (an ``inf`` learning rate or speed scale would
    train NaN weights without a word), then the section's own :meth:`validate`. Both run in
    ``__post_init__``, so a section built in code is checked as one read from YAML."""

    _section: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            _check(not _non_finite(value), self._section, f.name, f"must be finite, got {value!r}")
        self.validate()

    def validate(self) -> None:
        """Range checks of the section's fields, each naming its dotted field."""
