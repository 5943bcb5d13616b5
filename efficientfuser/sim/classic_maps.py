"""The ``classic`` town's maps: the single junctions at right angles of ``sim-short``, the
merge, and the chain and grid of ``sim-long`` (junctions on a square grid, free arms ending in
straight spurs)."""

from __future__ import annotations

from efficientfuser.sim.maps import (
    RoadMap,
    add_intersection,
    add_ramp,
    add_roundabout,
    add_spur,
    add_stop_lines,
    connect,
)
from efficientfuser.sim.road_network import FastRoadNetwork


def _junction(m: RoadMap, kind: str, name: str, center) -> dict:
    if kind in ("intersection", "signal"):
        if kind == "signal":
            m.signalised.append(name)
            m.junction_kind[name] = "signal"
        return add_intersection(m, name, center)
    if kind == "roundabout":
        return add_roundabout(m, name, center)
    raise ValueError(f"unknown junction kind {kind!r}")


def build_grid(name: str, kinds: list[list[str]], spacing: float = 110.0, spur: float = 70.0) -> RoadMap:
    """Junctions on a grid (``kinds[row][col]``), neighbours joined, free arms ending in spurs.
    Junction names are ``J{row}{col}``; rows go down the screen (south), columns east."""
    m = RoadMap(name=name, network=FastRoadNetwork())
    ports = {}
    for r, row in enumerate(kinds):
        for col, kind in enumerate(row):
            ports[(r, col)] = _junction(m, kind, f"J{r}{col}", (col * spacing, r * spacing))
    for (r, col), p in ports.items():
        jn = f"J{r}{col}"
        for k in range(4):
            nb = {0: (r + 1, col), 1: (r, col - 1), 2: (r - 1, col), 3: (r, col + 1)}[k]
            if nb in ports:
                if k in (0, 3):  # connect each pair once, from its west/north member
                    connect(m, jn, k, p, f"J{nb[0]}{nb[1]}", (k + 2) % 4, ports[nb])
            else:
                add_spur(m, jn, k, p, spur)
    add_stop_lines(m)
    return m


def build_merge(name: str = "merge") -> RoadMap:
    """A main road (eastbound, priority) joined from the south-west by a ramp that ends
    tangentially into it at node ``M:b``."""
    m = RoadMap(name=name, network=FastRoadNetwork())
    add_ramp(m, (0.0, 0.0), 0.0, beta=0.2, rho=60.0, ramp_m=90.0, before_m=130.0, after_m=120.0)
    return m


MAP_LAYOUTS: dict[str, object] = {
    "intersection": lambda: build_grid("intersection", [["intersection"]], spur=90.0),
    "roundabout": lambda: build_grid("roundabout", [["roundabout"]], spur=90.0),
    # the intersection with traffic lights at its four approaches
    "signal": lambda: build_grid("signal", [["signal"]], spur=90.0),
    "merge": build_merge,
    # sim-long: several junctions in a row, and a 2x3 grid mixing both junction kinds
    "chain": lambda: build_grid("chain", [["signal", "roundabout", "intersection", "roundabout", "signal"]]),
    "grid": lambda: build_grid(
        "grid", [["intersection", "roundabout", "signal"], ["roundabout", "signal", "roundabout"]]
    ),
}
