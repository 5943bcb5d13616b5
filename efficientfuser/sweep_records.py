"""The records a sweep of ``efficientfuser ablate`` resumes from and tabulates: reading one
(a file that is not JSON is named) and checking it holds what its file name says, with the
numbers the tables print finite and in range."""

from __future__ import annotations

import math
import re
from collections.abc import Collection
from pathlib import Path
from typing import Optional

from efficientfuser import safe_json
from efficientfuser.config import ConfigError


def read_record(path: Path) -> Optional[dict]:
    """The record at ``path``, None where there is none; one that is not JSON is named."""
    if not path.exists():
        return None
    try:
        return safe_json.read_json(path)
    except safe_json.JSONFileError as exc:
        raise ConfigError(f"{path}: not a JSON record ({exc.detail}); delete it to run it again") from None


# what the tables print from a record, and the range each must lie in
SCORE_RANGES = {
    "driving_score": (0.0, 100.0),
    "route_completion": (0.0, 100.0),
    "infraction_penalty": (0.0, 1.0),
    "collisions_vehicle_per_km": (0.0, math.inf),
    "red_light_per_km": (0.0, math.inf),
}
RUN_RANGES = {"params_m": (0.0, math.inf), "gmacs": (0.0, math.inf), "wall_s": (0.0, math.inf)}
RUN_NAME = re.compile(r"(?P<variant>.+)_seed(?P<seed>0|[1-9][0-9]*)")


def bad_record(path: Path, problem: str) -> ConfigError:
    return ConfigError(f"{path}: {problem}; delete it to run it again")


def _real(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_field(path: Path, record: dict, key: str, expected: object) -> None:
    """``record[key]``: present and equal to ``expected`` (what the file's name says)."""
    if key not in record:
        raise bad_record(path, f"no {key!r}")
    value = record[key]
    if type(value) is not type(expected) or value != expected:
        raise bad_record(path, f"{key} {value!r} is not the {expected!r} its file name says")


def _check_numbers(path: Path, record: dict, ranges: dict[str, tuple[float, float]]) -> None:
    for key, (low, high) in ranges.items():
        value = record.get(key)
        if not _real(value) or not low <= value <= high:
            raise bad_record(path, f"{key} must be a number in [{low}, {high}], got {value!r}")
    stderr = record.get("driving_score_stderr")
    if stderr is not None and (not _real(stderr) or stderr < 0):
        raise bad_record(path, f"driving_score_stderr must be a number >= 0 or null, got {stderr!r}")
    routes = record.get("routes")
    if not isinstance(routes, int) or isinstance(routes, bool) or routes < 1:
        raise bad_record(path, f"routes must be a whole number >= 1, got {routes!r}")


def check_record(path: Path, record: object, name: str | tuple[str, int], variants: Collection[str]) -> dict:
    """``record`` (read from ``path``) as the tables need it: a JSON object whose variant and
    seed (a run record, ``name`` = (variant, seed) from its file name) or mode (a mixing record,
    ``name`` = the mode) are the ones its file name gives, with a variant of ``variants`` and the numbers
    the tables print finite and in range. Anything else is a :class:`ConfigError` naming the
    file and the field."""
    if not isinstance(record, dict):
        raise bad_record(path, f"not a record (a JSON object), got {type(record).__name__}")
    variant = record.get("variant")
    if not isinstance(variant, str) or variant not in variants:
        raise bad_record(path, f"variant {variant!r} is not one of {list(variants)}")
    if isinstance(name, tuple):
        _check_field(path, record, "variant", name[0])
        _check_field(path, record, "seed", name[1])
        _check_numbers(path, record, {**SCORE_RANGES, **RUN_RANGES})
        for key, kinds in (("checkpoint", (str,)), ("machine", (str, type(None)))):
            if not isinstance(record.get(key), kinds):
                raise bad_record(path, f"{key} must be a string, got {record.get(key)!r}")
    else:
        _check_field(path, record, "mode", name)
        _check_numbers(path, record, SCORE_RANGES)
        if not isinstance(record.get("what"), str):
            raise bad_record(path, f"what must be a string, got {record.get('what')!r}")
    return record
