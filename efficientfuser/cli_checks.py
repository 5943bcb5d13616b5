"""The ranges and choices of the commands' flags, checked before a command does anything.

:data:`FLAGS` gives, for each command of :data:`efficientfuser.cli.COMMANDS`, the check of each
of its number flags (and of the text flags with a fixed set of values); a test holds that every
``int`` and ``float`` parameter of every command, an options dataclass's fields included, has
one. :func:`check_flags` runs them on the parsed flags, so a count of ``-1``, a fraction of
``nan`` or an unknown suite is one line, ``--flag: must be >= 1, got -1``, before a folder is
made or a file written. Every ``float`` flag must also be finite. A check of a list flag holds
for each of its values; a flag left at ``None`` (not given) is not checked.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Optional, Union

from efficientfuser.errors import UserError


class FlagError(UserError, ValueError):
    """A flag's value is outside its range; the message starts with the flag."""


@dataclass(frozen=True)
class AtLeast:
    low: float
    why: str = ""  # what the bound's value means, e.g. "0: the whole suite"

    def __call__(self, value: Any) -> Optional[str]:
        note = f" ({self.why})" if self.why else ""
        return None if value >= self.low else f"must be >= {self.low}{note}, got {value}"


@dataclass(frozen=True)
class Above:
    low: float

    def __call__(self, value: Any) -> Optional[str]:
        return None if value > self.low else f"must be > {self.low}, got {value}"


@dataclass(frozen=True)
class Between:
    low: float
    high: float

    def __call__(self, value: Any) -> Optional[str]:
        return None if self.low <= value <= self.high else f"must be {self.low} to {self.high}, got {value}"


@dataclass(frozen=True)
class Finite:
    """Any finite number (every float flag is checked for that anyway)."""

    def __call__(self, value: Any) -> Optional[str]:
        return None


@dataclass(frozen=True)
class OneOf:
    """One of fixed values; ``values`` may be a function giving them (read when checked)."""

    values: Union[tuple, Callable[[], Iterable[Any]]]

    def __call__(self, value: Any) -> Optional[str]:
        known = tuple(self.values() if callable(self.values) else self.values)
        return None if value in known else f"must be one of {', '.join(map(str, known))}, got {value!r}"


def _suites() -> tuple[str, ...]:
    from efficientfuser.sim.suites import SUITES

    return tuple(SUITES)


def _backends() -> tuple[str, ...]:
    from efficientfuser.config.sections import BACKENDS

    return BACKENDS


def _objectives() -> tuple[str, ...]:
    from efficientfuser.config.demo import OBJECTIVES

    return OBJECTIVES


def _road_options() -> tuple[int, ...]:
    from efficientfuser.road_option import NAMES

    return tuple(NAMES)


ACCELERATORS = ("auto", "cpu", "cuda", "gpu", "mps")  # train --accelerator (Lightning's names)


def _accelerator(value: str) -> Optional[str]:
    """One of :data:`ACCELERATORS`, and present on this machine when named."""
    problem = OneOf(ACCELERATORS)(value)
    if problem or value in ("auto", "cpu"):
        return problem
    import torch

    present = torch.backends.mps.is_available() if value == "mps" else torch.cuda.is_available()
    return None if present else f"no {value} device on this machine (auto and cpu run here)"


def _device(value: str) -> Optional[str]:
    """A torch device (``cpu``, ``cuda``, ``cuda:1``), present on this machine."""
    import torch

    try:
        kind = torch.device(value).type
    except (RuntimeError, ValueError):
        return f"must be a device such as cpu, cuda or cuda:1, got {value!r}"
    if kind == "cuda" and not torch.cuda.is_available():
        return f"no {value} device on this machine (cpu runs here)"
    return None


Check = Callable[[Any], Optional[str]]
PORT = Between(1, 65535)
DRIVES = ("episodes", "waiting_episodes")  # collect's and interventions' two counts of drives

FLAGS: dict[str, dict[str, Check]] = {
    "profile": {},
    "export": {},
    "bench": {
        "runs": AtLeast(1),
        "warmup": AtLeast(0),
        "burst": AtLeast(1),
        "batches": AtLeast(1),
        "thread_counts": AtLeast(1),
        "reference_max_batch": AtLeast(0, "0: no reference"),
        "min_runs": AtLeast(1),
        "min_seconds": AtLeast(0),
    },
    "train": {"devices": AtLeast(1), "num_nodes": AtLeast(1), "accelerator": _accelerator},
    "data check": {},
    "data inspect": {"index": AtLeast(0)},
    "data throughput": {
        "workers": AtLeast(0, "0: in the main process"),
        "batch_size": AtLeast(1),
        "batches": AtLeast(1),
        "device": _device,
    },
    "score": {},
    "attention": {
        "index": AtLeast(0),
        "speed": AtLeast(0),
        "target_x": Finite(),
        "target_y": Finite(),
        "command": OneOf(_road_options),
        "layer": AtLeast(0),
        "head": AtLeast(0),
        "device": _device,
    },
    "calibrate-mixing": {"batch_size": AtLeast(1), "objective": OneOf(_objectives)},
    "ablate": {
        "seeds": AtLeast(1),
        "repetitions": AtLeast(0, "0: the recipe's demo.repetitions"),
        "run_cpus": Above(0),
    },
    "b2d-eval": {
        "servers": AtLeast(1),
        "base_port": PORT,
        "port_step": AtLeast(3),
        "base_tm_port": PORT,
        "repetitions": AtLeast(1),
        "gpus": AtLeast(0),
        "poll_interval": Above(0),
        "stall_timeout": Above(0),
        "max_restarts": AtLeast(0),
        "client_timeout": Above(0),
        "server_cpus": AtLeast(0),
        "server_gpus": AtLeast(0),
    },
    "carla-eval": {
        "servers": AtLeast(1),
        "base_port": PORT,
        "port_step": AtLeast(3),
        "base_tm_port": PORT,
        "repetitions": AtLeast(1),
        "gpus": AtLeast(0),
        "server_wait": Above(0),
        "settle": AtLeast(0),
        "poll_interval": Above(0),
        "stall_timeout": Above(0),
        "max_restarts": AtLeast(0),
        "client_timeout": Above(0),
        "server_cpus": AtLeast(0),
        "server_gpus": AtLeast(0),
    },
    "collect": {
        "episodes": AtLeast(0),
        "waiting_episodes": AtLeast(0),
        "noise_fraction": Between(0, 1),
        "seed": AtLeast(0),
        "workers": AtLeast(1),
    },
    "interventions": {
        "episodes": AtLeast(0),
        "waiting_episodes": AtLeast(0),
        "workers": AtLeast(1),
        "backend": OneOf(_backends),
        "route_block": AtLeast(0),
    },
    "evaluate": {
        "suite": OneOf(_suites),
        "workers": AtLeast(1),
        "repetitions": AtLeast(1),
        "backend": OneOf(_backends),
        "limit": AtLeast(0, "0: the whole suite"),
    },
    "sim render": {"suite": OneOf(_suites), "route": AtLeast(0), "every": AtLeast(1)},
    "sim towns": {},
    "sim suites": {},
    "demo": {},
}

# flags that must give at least one between them: a collection of no drives at all
AT_LEAST_ONE: dict[str, tuple[str, ...]] = {"collect": DRIVES, "interventions": DRIVES}


def flag_name(name: str) -> str:
    return "--" + name.replace("_", "-")


def value_problem(check: Check, value: Any) -> Optional[str]:
    """What is wrong with ``value`` (each of a list's), or None."""
    for item in value if isinstance(value, (list, tuple)) else [value]:
        if isinstance(item, float) and not math.isfinite(item):
            return f"must be finite, got {item}"
        problem = check(item)
        if problem:
            return problem
    return None


def check_flags(command: str, values: Mapping[str, Any]) -> None:
    """Raise :class:`FlagError` for the first flag of ``command`` outside its range."""
    checks = FLAGS.get(command, {})
    for name, value in values.items():
        if value is None or isinstance(value, bool):
            continue
        problem = value_problem(checks.get(name, Finite()), value)
        if problem:
            raise FlagError(f"{flag_name(name)}: {problem}")
    together = AT_LEAST_ONE.get(command, ())
    if together and sum(values[name] for name in together) < 1:
        flags = " + ".join(flag_name(name) for name in together)
        raise FlagError(f"{flags}: must be >= 1 in all (nothing to collect), got 0")
