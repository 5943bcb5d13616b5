"""Recipes: the YAML files shipped inside the package (``efficientfuser/recipes``; ``configs/``
in a checkout links there), found by name, and read with the base each may name.

A recipe may say ``base: <recipe name>`` and state only what differs from that base: its
mappings are merged into the base's, key by key at every depth, and any other value replaces
the base's. ``name`` is never inherited (a recipe is called by its own name) and neither are
the keys that describe a recipe rather than configure it (``base``, ``summary``: one line on
what the recipe is, which ``efficientfuser ablate`` shows beside each variant). The merged
mapping is what :func:`~efficientfuser.config.loading.load_config` builds a ``Config`` from,
so the ``config.yaml`` saved beside the weights holds every field and names no base.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from efficientfuser.config.validation import ConfigError
from efficientfuser.config.yaml_io import read_yaml

RECIPES_DIR = Path(__file__).resolve().parents[1] / "recipes"
META_KEYS = ("base", "summary")  # about a recipe, not fields of the configuration


def recipe_names() -> list[str]:
    return sorted(p.stem for p in RECIPES_DIR.glob("*.yaml"))


def resolve_recipe(name_or_path: str | Path) -> Path:
    """A recipe name (``paper``), a path to a YAML file, or a run or checkpoint folder (its
    ``config.yaml``)."""
    path = Path(name_or_path)
    if path.is_dir():
        if (path / "config.yaml").is_file():
            return path / "config.yaml"
        raise ConfigError(
            f"--config {path}: a folder without a config.yaml (give a recipe name, "
            "a YAML file, or a run or checkpoint folder)"
        )
    if path.suffix in (".yaml", ".yml") and path.is_file():
        return path
    candidate = RECIPES_DIR / f"{name_or_path}.yaml"
    if candidate.exists():
        return candidate
    known = ", ".join(recipe_names())
    raise ConfigError(f"--config: no file {str(name_or_path)!r} and no recipe of that name (recipes: {known})")


def read_mapping(path: Path) -> dict[str, Any]:
    """The mapping a YAML file holds (an empty file is an empty mapping), read by
    :func:`~efficientfuser.config.yaml_io.read_yaml` (no aliases, at most 1 MB)."""
    data = read_yaml(path) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: must hold a mapping of sections")
    return data


def _base_path(path: Path, base: Any, chain: list[Path]) -> Path:
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base: must be the name of a recipe, got {base!r}")
    candidate = RECIPES_DIR / f"{base}.yaml"
    if not candidate.is_file():
        raise ConfigError(f"{path}: base: no recipe {base!r} (recipes: {', '.join(recipe_names())})")
    if candidate.resolve() in [p.resolve() for p in chain]:
        cycle = " -> ".join([*(p.stem for p in chain), base])
        raise ConfigError(f"{path}: base: {base!r} makes a cycle ({cycle})")
    return candidate


def recipe_chain(path: Path) -> list[tuple[Path, dict[str, Any]]]:
    """``path`` and its bases, each with its own mapping, the file itself first."""
    chain = [(path, read_mapping(path))]
    while "base" in chain[-1][1]:
        last, data = chain[-1]
        base = _base_path(last, data["base"], [p for p, _ in chain])
        chain.append((base, read_mapping(base)))
    return chain


def merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``base``: mappings key by key at every depth, other values replaced."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out


def own_fields(data: dict[str, Any]) -> dict[str, Any]:
    """A recipe file's mapping without the keys that describe the recipe."""
    return {k: v for k, v in data.items() if k not in META_KEYS}


def recipe_data(path: Path) -> dict[str, Any]:
    """The configuration mapping of the recipe at ``path``, its bases merged in."""
    chain = recipe_chain(path)
    data: dict[str, Any] = {}
    for _, layer in reversed(chain[1:]):
        data = merged(data, {k: v for k, v in own_fields(layer).items() if k != "name"})
    return merged(data, own_fields(chain[0][1]))


def recipe_summary(name: str) -> str:
    """The recipe's ``summary`` (its name where it has none)."""
    path = resolve_recipe(name)
    summary = read_mapping(path).get("summary", name)
    if not isinstance(summary, str):
        raise ConfigError(f"{path}: summary: must be one line of text, got {summary!r}")
    return summary


def _dotted(data: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    items = []
    for key, value in data.items():
        if isinstance(value, dict):  # (an empty mapping changes nothing)
            items += _dotted(value, f"{prefix}{key}.")
        else:
            items.append((f"{prefix}{key}", value))
    return items


def _yaml_text(value: Any) -> str:
    return yaml.safe_dump(value, default_flow_style=True, width=1 << 16).removesuffix("\n...\n").rstrip("\n")


def recipe_overrides(name: str) -> list[str]:
    """What the recipe states beside its base (not its name), as ``--set`` overrides
    (``model.decoder_depth=1``), in the file's order."""
    data = {k: v for k, v in own_fields(read_mapping(resolve_recipe(name))).items() if k != "name"}
    return [f"{key}={_yaml_text(value)}" for key, value in _dotted(data)]
