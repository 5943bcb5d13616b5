"""The simulator's towns, each with one split: the network is trained in the ``train`` towns,
its choices (eq. 4's k, checkpoints, recipe knobs) are made in the ``val`` town, and the
``test`` town is driven only to report, as CARLA's protocol trains in some towns and scores in
Town05.

``classic`` is the first maps' town (the single junctions, the merge, the chain and the grid of
``sim-short`` and ``sim-long``); the others are generated (:mod:`~efficientfuser.sim.town_builder`)
from a fixed plan and seed, each with its own layout and look. ``harbour``, the test town,
mirrors Town05's mix: signalised and unsignalised junctions of 3 and 4 arms, a roundabout and
a ramp. :func:`get_map` builds any map by name (a classic map or a town) once per process.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Optional

from efficientfuser.config import ConfigError
from efficientfuser.sim.classic_maps import MAP_LAYOUTS
from efficientfuser.sim.maps import RoadMap
from efficientfuser.sim.town_builder import TownPlan, build_town

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class Town:
    name: str
    split: str
    maps: tuple[str, ...]  # the maps it is made of (a generated town: one, of its own name)
    plan: Optional[TownPlan] = None
    summary: str = ""


def _generated(name: str, split: str, summary: str, grid, seed: int, ramp: bool = True) -> Town:
    return Town(name, split, (name,), TownPlan(tuple(tuple(r) for r in grid), seed, ramp), summary)


TOWNS: tuple[Town, ...] = (
    Town(
        "classic",
        "train",
        tuple(MAP_LAYOUTS),
        summary="the first maps: single junctions at right angles, the merge, a chain and a grid",
    ),
    _generated(
        "meadow", "train", "2x2: lights, a roundabout, a T", [["signal", "roundabout"], ["stop3", "signal"]], 11
    ),
    _generated("hillside", "train", "1x3 in a row, no ramp", [["stop", "signal3", "roundabout"]], 12, ramp=False),
    _generated(
        "riverside", "train", "2x2: two signalised, a roundabout", [["roundabout", "signal"], ["signal", "stop"]], 13
    ),
    _generated(
        "orchard", "train", "2x2: a signalised T, a roundabout", [["signal3", "stop"], ["roundabout", "signal"]], 14
    ),
    _generated(
        "lakeside", "val", "2x2: lights, a T, a roundabout", [["signal", "stop3"], ["roundabout", "signal"]], 21
    ),
    _generated(
        "harbour",
        "test",
        "2x3, as Town05: signalised and unsignalised 3- and 4-arm junctions, a roundabout, a ramp",
        [["signal", "stop", "signal3"], ["roundabout", "signal", "stop3"]],
        31,
    ),
)
TOWN_BY_NAME = {t.name: t for t in TOWNS}
_TOWN_OF_MAP = {m: t for t in TOWNS for m in t.maps}


def get_town(name: str) -> Town:
    if name not in TOWN_BY_NAME:
        raise ConfigError(f"--town: unknown town {name!r} (known: {', '.join(TOWN_BY_NAME)})")
    return TOWN_BY_NAME[name]


def town_of_map(map_name: str) -> Town:
    """The town a map belongs to."""
    if map_name not in _TOWN_OF_MAP:
        raise ValueError(f"unknown map {map_name!r} (known: {', '.join(_TOWN_OF_MAP)})")
    return _TOWN_OF_MAP[map_name]


def towns_of_split(split: str) -> list[Town]:
    return [t for t in TOWNS if t.split == split]


@cache
def get_map(name: str) -> RoadMap:
    """The map named ``name`` (a classic map or a generated town; built once per process; the
    network holds no vehicles)."""
    town = town_of_map(name)
    if town.plan is not None:
        return build_town(name, town.plan)
    return MAP_LAYOUTS[name]()


def refuse_test_town(town: Town, what: str) -> None:
    """The protocol: nothing that trains or chooses drives in a test town."""
    if town.split == "test":
        raise ConfigError(f"--town: {town.name} is a test town; {what} only in train or val towns")


def describe_town(town: Town) -> dict:
    """``sim towns --json``'s entry: name, split, maps, junction and light counts."""
    kinds: dict[str, int] = {}
    lights = 0
    for name in town.maps:
        m = get_map(name)
        for junction, kind in m.junction_kind.items():
            if junction in m.signalised:
                arms = len(m.arm_angles.get(junction, range(4)))
                kind = f"signal{arms if arms != 4 else ''}"
            elif kind == "intersection" and len(m.arm_angles.get(junction, range(4))) == 3:
                kind = "intersection3"
            kinds[kind] = kinds.get(kind, 0) + 1
        lights += len(m.stop_lines)
    return {
        "name": town.name,
        "split": town.split,
        "maps": list(town.maps),
        "junctions": sum(kinds.values()),
        "junction_kinds": dict(sorted(kinds.items())),
        "signalised": sum(n for k, n in kinds.items() if k.startswith("signal")),
        "lights": lights,
        "summary": town.summary,
    }
