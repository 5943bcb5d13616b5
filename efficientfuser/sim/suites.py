"""Fixed route suites of the embedded simulator, and the routes the training data is drawn from.

Every route is fully determined by this file and the towns (:mod:`efficientfuser.sim.towns`:
map, start, planned nodes, seed, traffic), so results compare across versions of the model.
Each suite belongs to the split of its towns:

* ``test-short`` (32 routes of one junction each: intersection left / straight / right, 9 of
  those 21 at traffic lights, roundabout exits, the ramp's merge) and ``test-long`` (10 routes
  over 3-5 junctions) on the test town, as Town05 Short and Long: driven only to report;
* ``val-short`` (the same mix) on the validation town: where choices are checked;
* ``sim-short`` and ``sim-long``, the same shapes on the ``classic`` town, a training town.

The training data's routes (:func:`training_routes`) are every one-junction movement of the
training towns, town by town in turn; the held-out drives where eq. 4's k is calibrated are the
validation town's (:data:`DATA_SPLIT`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Optional

import numpy as np

from efficientfuser.sim.routes import RoutePath
from efficientfuser.sim.town_routes import Movement, junction_movements, long_movements
from efficientfuser.sim.towns import Town, get_map, get_town, refuse_test_town, town_of_map, towns_of_split


@dataclass(frozen=True)
class Traffic:
    """Other vehicles: ``initial`` placed at reset, then each entry spawns ``rate`` vehicles per
    second (when free); ``challenger`` times one crossing vehicle to meet the ego at its first
    junction (the scenes where the ego must wait)."""

    initial: int = 6
    rate: float = 0.12
    challenger: bool = True


DENSITIES = {
    "none": Traffic(initial=0, rate=0.0, challenger=False),
    "low": Traffic(initial=3, rate=0.04, challenger=True),
    "medium": Traffic(initial=5, rate=0.07, challenger=True),
    "high": Traffic(initial=7, rate=0.11, challenger=True),
}


@dataclass(frozen=True)
class Route:
    route_id: str  # e.g. "sim-short_07"
    index: int
    scenario: str  # intersection-left, roundabout-exit2, merge-ramp, long, ...
    map_name: str
    nodes: tuple[str, ...]  # key nodes; the planned lanes are shortest paths between them
    seed: int
    density: str = "medium"
    start_s: float = 45.0  # ego start, metres along the first lane
    end_s: float = 40.0  # route end, metres along the last lane
    traffic_override: Traffic | None = field(default=None, compare=False)
    repetition: int = 0  # of a suite driven several times (:func:`repeated`)

    @property
    def traffic(self) -> Traffic:
        return self.traffic_override or DENSITIES[self.density]

    @property
    def town(self) -> Town:
        return town_of_map(self.map_name)

    def lanes(self):
        return get_map(self.map_name).expand(self.nodes)

    def path(self) -> RoutePath:
        return RoutePath(get_map(self.map_name), self.lanes(), self.start_s, self.end_s)

    def with_(self, **changes) -> Route:
        data = {f: getattr(self, f) for f in self.__dataclass_fields__}
        data.update(changes)
        return Route(**data)


# The traffic seeds, in one table so that no two uses of the routes share traffic: route i of a
# block drives on its block's first seed + i. The suites take 1000+ and 2000+ (32 and 10 routes);
# the training routes' blocks (10 000 seeds and more apart) are the expert's drives that
# ``collect`` writes, the takeovers ``interventions`` writes and the held-out drives where the
# demo calibrates eq. 4's k, each as plain drives and as waiting scenes (dense, a challenger).
TRAFFIC_SEED0: dict[str, int] = {
    "sim-short": 1000,
    "sim-long": 2000,
    "val-short": 3000,
    "test-short": 4000,
    "test-long": 5000,
    "expert": 50_000,
    "expert-waiting": 90_000,
    "interventions": 60_000,
    "interventions-waiting": 100_000,
    "heldout": 70_000,
    "heldout-waiting": 80_000,
}
DATA_USES = ("expert", "interventions", "heldout")
DATA_SPLIT = {"expert": "train", "interventions": "train", "heldout": "val"}  # the towns each use drives in
REPETITION_SEED_STEP = 7919  # repetition k of a suite drives its routes on seed + k x this


_TURN_EXIT = {"right": -1, "straight": 2, "left": 1}  # exit arm = (entry arm + offset) % 4
_DENS = ("low", "medium", "high")
_SIGNALISED = (1, 3, 5)  # of each turn's 7 intersection routes, these have traffic lights


def _short_routes() -> list[Route]:
    routes: list[Route] = []

    def add(scenario, map_name, nodes, density, **kw):
        i = len(routes)
        routes.append(
            Route(
                f"sim-short_{i:02d}",
                i,
                scenario,
                map_name,
                tuple(nodes),
                seed=TRAFFIC_SEED0["sim-short"] + i,
                density=density,
                **kw,
            )
        )

    for turn in ("left", "straight", "right"):
        for j in range(7):
            arm = (j + {"left": 0, "straight": 1, "right": 2}[turn]) % 4
            dest = (arm + _TURN_EXIT[turn]) % 4
            signal = j in _SIGNALISED
            add(
                f"{'signal' if signal else 'intersection'}-{turn}",
                "signal" if signal else "intersection",
                (f"J00:s{arm}", f"J00:t{dest}"),
                _DENS[(j + len(routes)) % 3],
            )
    for j in range(6):
        arm, exit_no = j % 4, 1 + j % 3
        dest = (arm - exit_no) % 4  # exits counted counter-clockwise from the entry
        add(f"roundabout-exit{exit_no}", "roundabout", (f"J00:s{arm}", f"J00:t{dest}"), _DENS[(j + 1) % 3])
    for j in range(3):
        add("merge-ramp", "merge", ("M:r", "M:c"), _DENS[j % 3], start_s=15.0, end_s=80.0)
    for j in range(2):
        add("merge-main", "merge", ("M:a", "M:c"), _DENS[(j + 1) % 3], start_s=55.0, end_s=80.0)
    return routes[:32]


def _long_routes() -> list[Route]:
    specs = [
        ("chain", ("J00:s1", "J04:t3"), "medium"),
        ("chain", ("J04:s3", "J00:t1"), "high"),
        ("chain", ("J00:s0", "J00:x3", "J02:t2"), "medium"),
        ("chain", ("J01:s2", "J01:x3", "J03:t0"), "low"),
        ("chain", ("J04:s0", "J04:x1", "J01:t2"), "medium"),
        ("grid", ("J00:s1", "J01:x3", "J02:t3"), "medium"),
        ("grid", ("J10:s0", "J10:x2", "J00:x3", "J01:x3", "J02:t3"), "low"),
        ("grid", ("J02:s2", "J02:x0", "J12:x1", "J11:x1", "J10:t1"), "medium"),
        ("grid", ("J00:s2", "J00:x0", "J10:x3", "J11:x2", "J01:x3", "J02:t3"), "high"),
        ("grid", ("J12:s3", "J12:x1", "J11:x2", "J01:x1", "J00:t2"), "medium"),
    ]
    return [
        Route(
            f"sim-long_{i:02d}",
            i,
            "long",
            m,
            nodes,
            seed=TRAFFIC_SEED0["sim-long"] + i,
            density=d,
            start_s=25.0,
            end_s=40.0,
        )
        for i, (m, nodes, d) in enumerate(specs)
    ]


# of each short suite's 32 routes: scenario (signalised / unsignalised turns, roundabout exits,
# the ramp) -> how many, as sim-short has them
SHORT_MIX = {
    "signal-left": 3,
    "signal-straight": 3,
    "signal-right": 3,
    "intersection-left": 4,
    "intersection-straight": 4,
    "intersection-right": 4,
    "roundabout": 6,
    "merge-ramp": 3,
    "merge-main": 2,
}


def _kind(scenario: str) -> str:
    return "roundabout" if scenario.startswith("roundabout") else scenario


def _as_route(route_id: str, index: int, town: str, mv: Movement, seed: int, density: str) -> Route:
    return Route(route_id, index, mv.scenario, town, mv.nodes, seed, density, mv.start_s, mv.end_s)


def _town_short(suite: str, town: str) -> list[Route]:
    """A short suite on a generated town: :data:`SHORT_MIX` drawn from its movements (a kind
    with fewer movements than its count takes some twice, in other traffic)."""
    moves = junction_movements(get_map(town))
    rng = np.random.default_rng(TRAFFIC_SEED0[suite])
    picked = []
    for kind, count in SHORT_MIX.items():
        of_kind = [mv for mv in moves if _kind(mv.scenario) == kind]
        if of_kind:
            order = rng.permutation(len(of_kind))
            picked += [of_kind[order[i % len(of_kind)]] for i in range(count)]
    return [
        _as_route(f"{suite}_{i:02d}", i, town, mv, TRAFFIC_SEED0[suite] + i, _DENS[i % 3])
        for i, mv in enumerate(picked)
    ]


def _town_long(suite: str, town: str, count: int = 10) -> list[Route]:
    moves = long_movements(get_map(town), count, TRAFFIC_SEED0[suite])
    return [
        _as_route(f"{suite}_{i:02d}", i, town, mv, TRAFFIC_SEED0[suite] + i, _DENS[(i + 1) % 3])
        for i, mv in enumerate(moves)
    ]


@dataclass(frozen=True)
class Suite:
    name: str
    split: str
    towns: tuple[str, ...]
    build: Callable[[], list[Route]]
    summary: str


SUITES: dict[str, Suite] = {
    s.name: s
    for s in (
        Suite("sim-short", "train", ("classic",), _short_routes, "32 one-junction routes, as Town05 Short"),
        Suite("sim-long", "train", ("classic",), _long_routes, "10 routes over 3-5 junctions, as Town05 Long"),
        Suite("val-short", "val", ("lakeside",), lambda: _town_short("val-short", "lakeside"), "the short mix"),
        Suite("test-short", "test", ("harbour",), lambda: _town_short("test-short", "harbour"), "as Town05 Short"),
        Suite("test-long", "test", ("harbour",), lambda: _town_long("test-long", "harbour"), "as Town05 Long"),
    )
}


def get_suite(name: str) -> list[Route]:
    """The routes of suite ``name`` (:data:`SUITES`)."""
    if name not in SUITES:
        raise ValueError(f"unknown route suite {name!r} (known: {', '.join(SUITES)})")
    return SUITES[name].build()


def describe_suites() -> dict[str, dict]:
    """``sim suites --json``: each suite's split, towns, route count and summary."""
    return {
        name: {"split": s.split, "towns": list(s.towns), "routes": len(s.build()), "summary": s.summary}
        for name, s in SUITES.items()
    }


def _town_routes(town: Town) -> list[Route]:
    """Every one-junction route of ``town`` (the classic town: sim-short's), in a fixed
    shuffled order so that any first few mix the scenarios."""
    if town.plan is None:
        return _short_routes()
    moves = junction_movements(get_map(town.name))
    order = np.random.default_rng(town.plan.seed).permutation(len(moves))
    return [_as_route(f"{town.name}_{i:03d}", i, town.name, moves[k], 0, _DENS[i % 3]) for i, k in enumerate(order)]


@cache
def route_pool(split: str, town: Optional[str] = None) -> tuple[Route, ...]:
    """The data routes of ``split``'s towns (or of ``town`` alone), the towns taking turns."""
    towns = [get_town(town)] if town else towns_of_split(split)
    lists = [_town_routes(t) for t in towns]
    return tuple(r for i in range(max(map(len, lists))) for routes in lists if i < len(routes) for r in [routes[i]])


def training_routes(
    n: int,
    seed0: int = TRAFFIC_SEED0["expert"],
    waiting: bool = False,
    start: int = 0,
    split: str = "train",
    town: Optional[str] = None,
) -> list[Route]:
    """Routes ``start`` .. ``start + n - 1`` for data collection, route i on seed ``seed0`` + i
    (a block of :data:`TRAFFIC_SEED0`, disjoint from the suites'), drawn in turn from the
    one-junction routes of ``split``'s towns (:func:`route_pool`; ``town``: that town's only);
    each further lap over them moves every route to the next density.
    ``waiting=True`` gives dense traffic with a timed challenger at the junction, i.e. more
    scenes where the expert yields."""
    base = route_pool(split, town)
    out = []
    for i in range(start, start + n):
        r = base[i % len(base)]
        lap = i // len(base)
        density = "high" if waiting else _DENS[(_DENS.index(r.density) + lap) % 3]
        out.append(
            r.with_(route_id=f"train{'-wait' if waiting else ''}_{i:04d}", index=i, seed=seed0 + i, density=density)
        )
    return out


def data_routes(
    use: str, episodes: int, waiting_episodes: int, block: int = 0, town: Optional[str] = None
) -> list[Route]:
    """The data routes of ``use`` (one of :data:`DATA_USES`, in the towns of its
    :data:`DATA_SPLIT`, or in ``town``, never a test town): ``episodes`` routes, then
    ``waiting_episodes`` waiting ones, each on its own seeds of :data:`TRAFFIC_SEED0`. Block
    ``block`` takes the routes ``block`` x ``episodes`` onwards (and ``block`` x
    ``waiting_episodes`` onwards of the waiting ones): other traffic, other scenarios."""
    if town is not None:
        refuse_test_town(get_town(town), "data, takeovers and calibration drives are collected")
    split = DATA_SPLIT[use]
    return training_routes(
        episodes, seed0=TRAFFIC_SEED0[use], start=block * episodes, split=split, town=town
    ) + training_routes(
        waiting_episodes,
        seed0=TRAFFIC_SEED0[f"{use}-waiting"],
        waiting=True,
        start=block * waiting_episodes,
        split=split,
        town=town,
    )


def repeated(routes: list[Route], repetitions: int) -> list[Route]:
    """Each route ``repetitions`` times with its traffic reseeded (rep 0 is the suite's seed)."""
    out = []
    for rep in range(repetitions):
        for r in routes:
            out.append(
                r
                if rep == 0
                else r.with_(
                    route_id=f"{r.route_id}_rep{rep}",
                    seed=r.seed + REPETITION_SEED_STEP * rep,
                    index=r.index + rep * len(routes),
                    repetition=rep,
                )
            )
    return out
