"""The routes a generated town offers: every movement through one of its junctions (an
intersection's left, straight and right turns, a roundabout's exits, the ramp's merge and its
main road), and drives over several junctions between two of its spurs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efficientfuser.sim.maps import RoadMap
from efficientfuser.sim.routes import wrap

START_BEFORE_M = 45.0  # the ego starts this far before the junction, where the road allows
END_AFTER_M = 40.0  # ... and the route ends this far past it
STRAIGHT_RAD = np.radians(30.0)


@dataclass(frozen=True)
class Movement:
    scenario: str  # signal-left, intersection-straight, roundabout-exit2, merge-ramp, long, ...
    nodes: tuple[str, ...]
    start_s: float
    end_s: float
    junctions: int = 1


def _into(m: RoadMap, node: str) -> str:
    """The node of the road (not a junction lane) that ends at ``node``."""
    return next(a for a, to in m.network.graph.items() for b in to if b == node and (a, b) not in m.junction_of)


def _out_of(m: RoadMap, node: str) -> str:
    return next(b for b in m.network.graph[node] if (node, b) not in m.junction_of)


def _span(m: RoadMap, first: tuple[str, str], last: tuple[str, str]) -> tuple[float, float]:
    l0, l1 = m.lane((*first, 0)).length, m.lane((*last, 0)).length
    return max(2.0, l0 - START_BEFORE_M), min(END_AFTER_M, l1 - 3.0)


def _turn(m: RoadMap, junction: str, k: int, j: int) -> str:
    lane = m.lane((f"{junction}:i{k}", f"{junction}:x{j}", 0))
    change = float(wrap(lane.heading_at(lane.length) - lane.heading_at(0.0)))
    return "straight" if abs(change) < STRAIGHT_RAD else ("right" if change > 0 else "left")


def junction_movements(m: RoadMap) -> list[Movement]:
    """Every one-junction route of the map, junction by junction, arm by arm."""
    out = []
    for junction, kind in m.junction_kind.items():
        if kind == "merge":
            out += _merge_movements(m)
            continue
        arms = sorted(m.arm_angles.get(junction, {k: 0.0 for k in range(4)}))
        for k in arms:
            start = _into(m, f"{junction}:i{k}")
            for j in arms:
                if j == k:
                    continue
                goal = _out_of(m, f"{junction}:x{j}")
                nodes = (start, f"{junction}:i{k}", f"{junction}:x{j}", goal)
                if kind == "roundabout":
                    scenario = f"roundabout-exit{(k - j) % 4}"
                else:
                    scenario = f"{kind}-{_turn(m, junction, k, j)}"
                s0, s1 = _span(m, (start, nodes[1]), (nodes[2], goal))
                out.append(Movement(scenario, nodes, s0, s1))
    return out


def _merge_movements(m: RoadMap) -> list[Movement]:
    main_before, main_after = m.lane(("M:a", "M:b", 0)).length, m.lane(("M:b", "M:c", 0)).length
    end = min(80.0, main_after - 5.0)
    return [
        Movement("merge-ramp", ("M:r", "M:c"), 15.0, end),
        Movement("merge-main", ("M:a", "M:c"), max(2.0, main_before - 75.0), end),
    ]


def long_movements(m: RoadMap, count: int, seed: int, junctions: tuple[int, int] = (3, 5)) -> list[Movement]:
    """``count`` drives from a spur to another over ``junctions`` (low, high) junctions each,
    drawn with ``seed`` among the shortest paths between spur pairs, no two the same."""
    candidates = []
    for start in m.entry_nodes:
        for goal in m.exit_nodes:
            path = m.shortest_path(start, goal)
            crossed = {m.junction_of[(a, b)] for a, b in zip(path[:-1], path[1:]) if (a, b) in m.junction_of}
            if junctions[0] <= len(crossed) <= junctions[1]:
                candidates.append((start, goal, len(crossed)))
    rng = np.random.default_rng(seed)
    picked = [candidates[i] for i in rng.permutation(len(candidates))[:count]]
    return [
        Movement(
            "long", (start, goal), 25.0, min(END_AFTER_M, m.lane((*m.shortest_path(start, goal)[-2:], 0)).length - 3), n
        )
        for start, goal, n in picked
    ]
