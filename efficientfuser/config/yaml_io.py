"""The package's one YAML reader: safe tags only, no aliases, and a bound on the text's size.

A YAML alias (``*name``) repeats the node its anchor (``&name``) marks without copying it, so a
few hundred bytes of nested aliases ("nine levels of nine") stand for a billion values, which
blow up whatever walks them (merging a recipe, saving a config). The project never writes an
alias (its files are dumped from fresh mappings) and never needs one, so every alias is
refused where it is met, before anything is built. Texts past :data:`MAX_YAML_CHARS` (a recipe
is a few kB) are refused before parsing: PyYAML takes minutes over a gigabyte.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from efficientfuser.config.validation import ConfigError

MAX_YAML_CHARS = 1 << 20  # a recipe, config.yaml, lanes.yaml or graph metadata: a few kB
MAX_SET_CHARS = 64 << 10  # one --set value


class AliasError(yaml.YAMLError):
    """A YAML alias, refused (see the module's docstring)."""


class NoAliasLoader(yaml.SafeLoader):
    """PyYAML's safe loader that raises :class:`AliasError` on the first alias."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            line = event.start_mark.line + 1 if event.start_mark else "?"
            raise AliasError(f"line {line}: YAML aliases (*{event.anchor}) are not allowed")
        return super().compose_node(parent, index)


def parse_yaml(text: str, where: str, limit: int = MAX_YAML_CHARS) -> Any:
    """The value ``text`` holds; ``where`` (a file, ``--set key``) starts each error's one line.
    Raises :class:`ConfigError` for a text over ``limit`` characters, an alias or bad YAML."""
    if len(text) > limit:
        raise ConfigError(f"{where}: {len(text)} characters of YAML, more than the {limit} allowed")
    try:
        return yaml.load(text, Loader=NoAliasLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ConfigError(f"{where}: not valid YAML: {' '.join(str(exc).split())}") from None


def read_yaml(path: str | Path, limit: int = MAX_YAML_CHARS) -> Any:
    """The value the YAML file at ``path`` holds (None for an empty file); a file over ``limit``
    bytes is refused before it is read whole."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            raw = f.read(limit + 1)
        if len(raw) > limit:
            raise ConfigError(f"{path}: a YAML file of more than {limit} bytes; refused")
        text = raw.decode()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot be read as text ({exc})") from None
    return parse_yaml(text, str(path), limit)
