"""The whole configuration (``Config``), and YAML in and out: a recipe's fields, ``--set`` overrides and
the ``config.yaml`` saved beside each checkpoint (older checkpoints' ``extra.sim`` is read as
the ``sim`` section)."""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import yaml

from efficientfuser.atomic import write_text
from efficientfuser.config.demo import DemoConfig
from efficientfuser.config.recipes import recipe_data, resolve_recipe
from efficientfuser.config.sections import AgentConfig, ControlConfig, DataConfig, ModelConfig, TrainConfig
from efficientfuser.config.sim import TOPDOWN_FIELDS, SimConfig
from efficientfuser.config.validation import ConfigError
from efficientfuser.config.yaml_io import MAX_SET_CHARS, NoAliasLoader


@dataclass
class Config:
    """The whole resolved configuration; this is what is saved beside the weights."""

    _section: ClassVar[str] = ""
    name: str = "paper"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    extra: dict = field(default_factory=dict)  # free-form notes, kept as they are

    def to_dict(self) -> dict[str, Any]:
        return _to_plain(self)

    def save(self, path: str | Path) -> Path:
        """Write the configuration as YAML, atomically (:mod:`efficientfuser.atomic`)."""
        return write_text(path, yaml.safe_dump(self.to_dict(), sort_keys=False))


# ----------------------------------------------------------------------------------------------
# dict <-> dataclass


def _to_plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    return obj


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        for alternative in inner[:-1]:  # the first that takes the value (bool | str)
            try:
                return _coerce(value, alternative, where)
            except ConfigError:
                pass
        return _coerce(value, inner[-1], where)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: must be a mapping, got {type(value).__name__}")
        return _build(hint, value, where)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: must be a list, got {value!r}")
        if origin is list or not args:
            return list(value) if origin is list else tuple(value)
        if len(value) != len(args):  # a fixed-length tuple: [height, width], [lat, lon]
            raise ConfigError(f"{where}: must be a list of {len(args)} values, got {list(value)!r}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: must be true or false, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: must be a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: must be an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: must be a string, got {value!r}")
        return value
    return value


def _build(cls: type, data: dict, prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        where = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        raise ConfigError(f"{where}: unknown field (known: {', '.join(sorted(names))})")
    kwargs = {}
    for name, value in data.items():
        where = f"{prefix}.{name}" if prefix else name
        kwargs[name] = _coerce(value, hints[name], where)
    try:
        return cls(**kwargs)
    except TypeError as exc:  # pragma: no cover - dataclass signature mismatch
        raise ConfigError(f"{prefix or 'config'}: {exc}") from exc


def config_from_dict(data: dict) -> Config:
    return _build(Config, _topdown_before_cameras(_moved_sim(dict(data or {}))), "")


def _topdown_before_cameras(data: dict) -> dict:
    """A ``sim`` section that sets the top-down views' fields but not ``sim.views`` was written
    before the simulator had cameras (every older checkpoint's config): it drives top-down."""
    sim = data.get("sim")
    if isinstance(sim, dict) and "views" not in sim and any(name in sim for name in TOPDOWN_FIELDS):
        return {**data, "sim": {**sim, "views": "topdown"}}
    return data


# what older checkpoints held in extra.sim and where it is now: the route planner's distances
# became the agent's, one pair for the CARLA agent and the simulator
_MOVED_TO_AGENT = ("planner_min_distance", "planner_max_distance")


def _moved_sim(data: dict) -> dict:
    """``extra.sim`` (the sim settings of configs written before ``sim`` was a section) as the
    ``sim`` section; a planner distance in it must equal the agent's, which replaces it."""
    extra = data.get("extra")
    if not isinstance(extra, dict) or "sim" not in extra:
        return data
    if "sim" in data:
        raise ConfigError("extra.sim: the simulator's settings are the sim section now; give them there only")
    extra = dict(extra)
    sim = extra.pop("sim")
    if isinstance(sim, dict):
        sim = dict(sim)
        agent = data.get("agent") if isinstance(data.get("agent"), dict) else {}
        for name in _MOVED_TO_AGENT:
            if name in sim:
                value = sim.pop(name)
                if value != agent.get(name, getattr(AgentConfig, name)):
                    raise ConfigError(
                        f"extra.sim.{name}: {value} differs from agent.{name}; the route planner "
                        f"has one pair of distances now: set agent.{name}"
                    )
    return {**data, "sim": sim, "extra": extra}


def _set_dotted(data: dict, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = data
    for key in keys[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{dotted}: {key} is not a section")
    node[keys[-1]] = value


_FLOAT = re.compile(r"^\s*[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+\s*$")


def _override_value(item: str, raw: str):
    """A ``--set`` value as YAML reads it, except that ``1e-4`` is a number (YAML 1.1, which
    PyYAML follows, wants ``1.0e-4``). No aliases, and at most 64 kB (:mod:`.yaml_io`)."""
    if len(raw) > MAX_SET_CHARS:
        key = item.split("=", 1)[0].strip()
        raise ConfigError(f"--set {key}: a value of {len(raw)} characters, more than the {MAX_SET_CHARS} allowed")
    if _FLOAT.match(raw):
        return float(raw)
    try:
        return yaml.load(raw, Loader=NoAliasLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"--set {item!r}: the value is not valid YAML ({problem})") from None


def load_config(name_or_path: str | Path, overrides: list[str] | None = None) -> Config:
    """Load a recipe (its base merged in, :mod:`~efficientfuser.config.recipes`) or a saved
    ``config.yaml``; ``overrides`` are ``dotted.key=yaml_value``."""
    path = resolve_recipe(name_or_path)
    data = recipe_data(path)
    data.setdefault("name", path.stem if path.name != "config.yaml" else path.parent.name)
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        key, raw = item.split("=", 1)
        value = _override_value(item, raw)
        try:
            _set_dotted(data, key.strip(), value)
        except ConfigError as exc:
            raise ConfigError(f"--set {item}: {exc}") from None
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise _blamed(path, list(overrides or []), exc) from exc


def _blamed(path: Path, overrides: list[str], exc: ConfigError) -> ConfigError:
    """A config that does not build, blamed on what gave the faulty field: the ``--set`` that set
    it (or its section), else all the ``--set`` items when the recipe alone builds, else the file."""
    field_name, _, what = str(exc).partition(": ")
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if field_name == key:
            return ConfigError(f"--set {item}: {what}")
        if field_name.startswith((key + ".", key + "[")) or key.startswith(field_name + "."):
            return ConfigError(f"--set {item}: {exc}")
    if overrides and _builds(path):
        return ConfigError(f"{' '.join(f'--set {item}' for item in overrides)}: {exc}")
    return ConfigError(f"{path}: {exc}")


def _builds(path: Path) -> bool:
    """Whether the recipe or config at ``path`` builds as it is, without overrides."""
    data = recipe_data(path)
    data.setdefault("name", path.stem if path.name != "config.yaml" else path.parent.name)
    try:
        config_from_dict(data)
    except ConfigError:
        return False
    return True
