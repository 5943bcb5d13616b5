"""Road maps of the embedded simulator, built with highway-env's road-network API: the
``RoadMap``, its junction builders (4-way intersections at right angles, 4-arm roundabouts,
the ramp merge), spurs, roads and stop lines. ``classic_maps.py`` builds the first maps from
them and ``town_builder.py`` the generated towns, with junctions at any angle and curved roads.

Every map is made of *junctions* joined by two-way roads, one lane each way, right-hand
traffic. Coordinates are
highway-env's world frame (x to the right of the screen, y down the screen, metres; a heading
of 0 points along +x and headings grow clockwise on screen). ``world.py`` maps them to the
north/east frame the driving policy sees.

Node names: ``J:i{k}`` is where arm k's incoming lane enters junction J, ``J:x{k}`` where its
outgoing lane leaves it (arms: 0 south, 1 west, 2 north, 3 east, i.e. screen down, left, up,
right; a generated junction's arm k points near that way, at ``RoadMap.arm_angles``). An
arm that is not joined to another junction ends in a spur: ``J:s{k}`` (spur start, traffic
enters there) -> ``J:i{k}`` and ``J:x{k}`` -> ``J:t{k}`` (spur end, traffic leaves).
Lanes inside a junction are tagged in ``RoadMap.junction_of`` so that commands
(LEFT/RIGHT/STRAIGHT) can be derived from the route's heading change across the junction.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane

from efficientfuser.sim.road_network import FastRoadNetwork, LaneIndex
from efficientfuser.sim.town_look import Scenery, TownLook

LANE_WIDTH = 4.0
ROAD_SPEED = 9.0  # m/s, speed limit of every lane (traffic's target speed)
N, C, S = LineType.NONE, LineType.CONTINUOUS, LineType.STRIPED


@dataclass(frozen=True)
class StopLine:
    """Where a signalised approach stops: the end of ``lane`` (the lane into the junction) at
    ``point``, traffic heading ``heading``; the light that controls it is phase ``group`` of
    ``junction`` (0: arms 0 and 2, 1: arms 1 and 3), its pole at ``pole`` on the far side of the
    junction, its head facing the approach."""

    junction: str
    arm: int
    group: int
    lane: LaneIndex
    point: np.ndarray
    heading: float
    width: float
    pole: np.ndarray

    @property
    def half_span(self) -> float:
        """Half the length of the line: it spans STOP_LINE_SPAN of the lane's width."""
        return STOP_LINE_SPAN * self.width / 2

    @property
    def direction(self) -> np.ndarray:
        return np.array([np.cos(self.heading), np.sin(self.heading)])

    @property
    def name(self) -> str:
        return f"{self.junction}:{self.arm}"


@dataclass
class RoadMap:
    """A built map: the network plus what traffic, routes and rendering need to know."""

    name: str
    network: FastRoadNetwork
    junction_of: dict[tuple[str, str], str] = field(default_factory=dict)
    junction_boxes: list[tuple[str, np.ndarray]] = field(default_factory=list)  # grey polygons
    junction_discs: list[tuple[np.ndarray, float, float]] = field(default_factory=list)  # (c, r_in, r_out)
    entry_nodes: list[str] = field(default_factory=list)  # where traffic appears
    exit_nodes: list[str] = field(default_factory=list)  # where traffic leaves
    junction_centers: dict[str, np.ndarray] = field(default_factory=dict)
    # the nodes where a lane enters each junction (a merge's: where its roads meet the main one)
    entries_of: dict[str, set[str]] = field(default_factory=dict)
    # an ego whose route starts at a node here gets its challenger on that lane (the merge's
    # main road for an ego on the ramp), not on another arm of a junction
    challenger_lane: dict[str, LaneIndex] = field(default_factory=dict)
    signalised: list[str] = field(default_factory=list)  # junctions with traffic lights
    stop_lines: list[StopLine] = field(default_factory=list)
    stop_by_lane: dict[tuple[str, str], StopLine] = field(default_factory=dict)
    # junction -> {arm: angle}: arm k points along _outward_at(angle) (default k x 90 degrees)
    arm_angles: dict[str, dict[int, float]] = field(default_factory=dict)
    junction_half: dict[str, float] = field(default_factory=dict)  # centre to the arms' ports, m
    phase_of: dict[tuple[str, int], int] = field(default_factory=dict)  # (junction, arm) -> light group
    junction_kind: dict[str, str] = field(default_factory=dict)  # intersection, signal, roundabout, merge
    look: TownLook = field(default_factory=TownLook)
    scenery: list[Scenery] = field(default_factory=list)
    green_scale: float = 1.0  # the lights' green times x this (sim.lights' ranges)

    def stop_line_of(self, lane_index) -> Optional[StopLine]:
        """The stop line at the end of the lane ``lane_index`` (None: not a signalised approach)."""
        return self.stop_by_lane.get(tuple(lane_index[:2])) if lane_index else None

    def spawn_lanes(self) -> list[LaneIndex]:
        """Lanes where traffic appears: outside the junctions, those that start at an entry
        node or lead into a junction (spurs, the roads between junctions), in the network's
        order."""
        entries = set().union(*self.entries_of.values()) if self.entries_of else set()
        return [
            (a, b, 0)
            for a, to in self.network.graph.items()
            for b in to
            if (a, b) not in self.junction_of and (a in self.entry_nodes or b in entries)
        ]

    def is_u_turn(self, start: str, goal: str) -> bool:
        """``goal`` is the spur end of the arm that the node ``start`` belongs to: a route from
        there would turn straight back out of the arm it came from."""
        junction, _, arm = start.partition(":")
        return goal == f"{junction}:t{arm[-1:]}"

    def lane(self, index: LaneIndex) -> AbstractLane:
        return self.network.get_lane(index)

    def successors(self, node: str) -> list[str]:
        return list(self.network.graph.get(node, {}).keys())

    def shortest_path(self, start: str, goal: str) -> list[str]:
        """Node path from ``start`` to ``goal`` (breadth first, fewest lanes), [] if none."""
        if start == goal:
            return [start]
        parents = {start: None}
        queue = deque([start])
        while queue:
            node = queue.popleft()
            for nxt in self.successors(node):
                if nxt in parents:
                    continue
                parents[nxt] = node
                if nxt == goal:
                    path = [goal]
                    while parents[path[-1]] is not None:
                        path.append(parents[path[-1]])
                    return path[::-1]
                queue.append(nxt)
        return []

    def expand(self, key_nodes: tuple[str, ...]) -> list[LaneIndex]:
        """Lane sequence through ``key_nodes`` (shortest path between consecutive ones)."""
        nodes = [key_nodes[0]]
        for a, b in zip(key_nodes[:-1], key_nodes[1:]):
            path = self.shortest_path(a, b)
            if not path:
                raise ValueError(f"map {self.name!r}: no path from {a!r} to {b!r}")
            nodes.extend(path[1:])
        return [(a, b, 0) for a, b in zip(nodes[:-1], nodes[1:])]

    def bounds(self, margin: float = 40.0) -> tuple[float, float, float, float]:
        pts = []
        for lane in self.network.lanes_list():
            for s in np.linspace(0, lane.length, 5):
                pts.append(lane.position(s, 0.0))
        pts = np.array(pts)
        lo, hi = pts.min(0) - margin, pts.max(0) + margin
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _rot(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _outward(k: int) -> np.ndarray:
    """Unit vector from a junction's centre along arm k (0 south=+y, 1 west, 2 north, 3 east)."""
    return _outward_at(k * np.pi / 2)


def _outward_at(angle: float) -> np.ndarray:
    """Unit vector along an arm at ``angle`` (0: south, +y; pi / 2: west; ...)."""
    return _rot(angle) @ np.array([0.0, 1.0])


# ----------------------------------------------------------------------------------------------
# junctions: each returns {arm: (entry point, exit point)} in world coordinates


def add_intersection(m: RoadMap, name: str, center, priorities=(1, 3, 1, 3)) -> dict:
    """4-way intersection: right-turn arc r=9 m, left-turn arc r=13 m, box 22 m wide.
    Arms with the higher ``priorities`` have right of way (traffic yields by it)."""
    w, h = LANE_WIDTH, 11.0
    c = np.asarray(center, dtype=float)
    net = m.network
    ports = {}
    for k in range(4):
        a = k * np.pi / 2
        rot = _rot(a)
        entry = c + rot @ np.array([w / 2, h])
        p = priorities[k]
        right, left, straight = (k - 1) % 4, (k + 1) % 4, (k + 2) % 4
        lanes = {
            right: CircularLane(
                c + rot @ np.array([h, h]),
                h - w / 2,
                a + np.pi,
                a + 1.5 * np.pi,
                clockwise=True,
                line_types=[N, N],
                priority=p,
                speed_limit=ROAD_SPEED,
            ),
            left: CircularLane(
                c + rot @ np.array([-h, h]),
                h + w / 2,
                a,
                a - np.pi / 2,
                clockwise=False,
                line_types=[N, N],
                priority=p - 1,
                speed_limit=ROAD_SPEED,
            ),
            straight: StraightLane(
                entry, c + rot @ np.array([w / 2, -h]), line_types=[N, N], priority=p, speed_limit=ROAD_SPEED
            ),
        }
        for dest, lane in lanes.items():
            net.add_lane(f"{name}:i{k}", f"{name}:x{dest}", lane)
            m.junction_of[(f"{name}:i{k}", f"{name}:x{dest}")] = name
        m.entries_of.setdefault(name, set()).add(f"{name}:i{k}")
        exit_pt = c + _rot((k + 1) * np.pi / 2) @ np.array([h, w / 2])
        ports[k] = (entry, exit_pt)
    box = np.array([[-h, -h], [h, -h], [h, h], [-h, h]]) + c
    m.junction_kind.setdefault(name, "intersection")
    m.junction_boxes.append((name, box))
    m.junction_centers[name] = c
    return ports


def add_roundabout(
    m: RoadMap, name: str, center, radius: float = 16.0, rho: float = 10.0, rotation: float = 0.0
) -> dict:
    """4-arm roundabout, one ring lane driven counter-clockwise on screen (right-hand traffic);
    entries and exits are arcs of radius ``rho`` tangent to the arm and to the ring; arm k
    points along k x 90 degrees + ``rotation``."""
    w = LANE_WIDTH
    c = np.asarray(center, dtype=float)
    net = m.network
    off = w / 2 + rho
    yc = float(np.sqrt((radius + rho) ** 2 - off**2))
    th_e = float(np.arctan2(yc, off))  # ring angle of arm 0's entry tangent point
    th_x = np.pi - th_e  # ... and of its exit tangent point
    ports = {}
    for k in range(4):
        a = k * np.pi / 2 + rotation
        rot = _rot(a)
        # entry arc: turns right (clockwise on screen) from the arm onto the ring
        ec = c + rot @ np.array([off, yc])
        end_phase = np.arctan2(-yc, -off) + 2 * np.pi
        net.add_lane(
            f"{name}:i{k}",
            f"{name}:E{k}",
            CircularLane(
                ec, rho, a + np.pi, a + end_phase, clockwise=True, line_types=[N, N], priority=1, speed_limit=ROAD_SPEED
            ),
        )
        # exit arc: from the ring, turning right, onto the outgoing arm
        xc = c + rot @ np.array([-off, yc])
        net.add_lane(
            f"{name}:X{k}",
            f"{name}:x{k}",
            CircularLane(
                xc,
                rho,
                a + np.arctan2(-yc, off),
                a,
                clockwise=True,
                line_types=[N, N],
                priority=3,
                speed_limit=ROAD_SPEED,
            ),
        )
        # ring: across the arm (X_k -> E_k), then on to the next arm counter-clockwise
        net.add_lane(
            f"{name}:X{k}",
            f"{name}:E{k}",
            CircularLane(
                c, radius, a + th_x, a + th_e, clockwise=False, line_types=[C, N], priority=3, speed_limit=ROAD_SPEED
            ),
        )
        nxt = (k - 1) % 4
        net.add_lane(
            f"{name}:E{k}",
            f"{name}:X{nxt}",
            CircularLane(
                c,
                radius,
                a + th_e,
                a + th_x - np.pi / 2,
                clockwise=False,
                line_types=[C, N],
                priority=3,
                speed_limit=ROAD_SPEED,
            ),
        )
        for key in (
            (f"{name}:i{k}", f"{name}:E{k}"),
            (f"{name}:X{k}", f"{name}:x{k}"),
            (f"{name}:X{k}", f"{name}:E{k}"),
            (f"{name}:E{k}", f"{name}:X{nxt}"),
        ):
            m.junction_of[key] = name
        m.entries_of.setdefault(name, set()).add(f"{name}:i{k}")
        ports[k] = (c + rot @ np.array([w / 2, yc]), c + rot @ np.array([-w / 2, yc]))
    m.junction_discs.append((c, radius - w / 2 - 0.3, radius + w / 2))
    m.junction_centers[name] = c
    m.junction_kind[name] = "roundabout"
    return ports


def _road(m: RoadMap, a: str, b: str, start, end, priority: int = 2) -> None:
    m.network.add_lane(a, b, StraightLane(start, end, line_types=[S, C], priority=priority, speed_limit=ROAD_SPEED))


def add_spur(m: RoadMap, name: str, k: int, ports: dict, length: float) -> None:
    entry, exit_pt = ports[k]
    out = _outward(k)
    _road(m, f"{name}:s{k}", f"{name}:i{k}", entry + out * length, entry)
    _road(m, f"{name}:x{k}", f"{name}:t{k}", exit_pt, exit_pt + out * length)
    m.entry_nodes.append(f"{name}:s{k}")
    m.exit_nodes.append(f"{name}:t{k}")


def connect(m: RoadMap, a: str, ka: int, ports_a: dict, b: str, kb: int, ports_b: dict) -> None:
    """Two-way road between arm ``ka`` of junction ``a`` and arm ``kb`` of junction ``b``."""
    _road(m, f"{a}:x{ka}", f"{b}:i{kb}", ports_a[ka][1], ports_b[kb][0])
    _road(m, f"{b}:x{kb}", f"{a}:i{ka}", ports_b[kb][1], ports_a[ka][0])


STOP_LINE_SPAN = 0.8  # share of the lane's width a stop line spans (CARLA's stop waypoints)
JUNCTION_HALF_M = 11.0  # an intersection's centre to its arms' ports (add_intersection's box)


def add_stop_lines(m: RoadMap) -> None:
    """A stop line at every approach of the signalised junctions: the end of the lane into
    each arm's entry node. Its light's pole stands (in the frame of the approach: x to its
    right, y against its travel) beyond the kerb of the road that leaves the junction straight
    ahead, past the junction's far edge (``RoadMap.look``'s ``pole_side_m``, ``pole_beyond_m``),
    so that a car stopped at the line sees its light ahead; at a T junction's stem, where no
    road goes on, at the same place across the junction."""
    for junction in m.signalised:
        angles = m.arm_angles.get(junction, {k: k * np.pi / 2 for k in range(4)})
        for k in angles:
            entry = f"{junction}:i{k}"
            lane_key = next((a, b) for a, to in m.network.graph.items() for b in to if b == entry)
            lane = m.lane((*lane_key, 0))
            stop = StopLine(
                junction,
                k,
                m.phase_of.get((junction, k), k % 2),
                (*lane_key, 0),
                np.asarray(lane.position(lane.length, 0.0)),
                float(lane.heading_at(lane.length)),
                float(lane.width_at(lane.length)),
                _pole(m, junction, k, angles),
            )
            m.stop_lines.append(stop)
            m.stop_by_lane[lane_key] = stop


def _pole(m: RoadMap, junction: str, k: int, angles: dict[int, float]) -> np.ndarray:
    """Where the light of arm ``k``'s approach stands (see :func:`add_stop_lines`)."""
    ahead = -_outward_at(angles[k])
    opposite = [j for j in angles if j != k and float(_outward_at(angles[j]) @ ahead) > np.cos(np.radians(30))]
    if opposite:
        ahead = _outward_at(angles[max(opposite, key=lambda j: float(_outward_at(angles[j]) @ ahead))])
    right = np.array([-ahead[1], ahead[0]])  # right of travel along ahead (screen clockwise)
    look, half = m.look, m.junction_half.get(junction, JUNCTION_HALF_M)
    return m.junction_centers[junction] + ahead * (half + look.pole_beyond_m) + right * (LANE_WIDTH + look.pole_side_m)


def _right_of(heading: float) -> np.ndarray:
    """Unit vector to the right of travel along ``heading`` (highway-env's lateral +)."""
    return np.array([-np.sin(heading), np.cos(heading)])


def add_ramp(
    m: RoadMap, origin, angle: float, beta: float, rho: float, ramp_m: float, before_m: float, after_m: float
) -> None:
    """A main road along ``angle`` (a heading) through ``origin`` (node ``M:b``), joined there
    from its right by a single-lane ramp: ``ramp_m`` straight at ``beta`` to it, then an arc of
    radius ``rho`` ending tangent to it. The ego merges from ``M:r`` or drives the main road
    from ``M:a``; the main road has priority."""
    o, d = np.asarray(origin, dtype=float), np.array([np.cos(angle), np.sin(angle)])
    net = m.network
    _road(m, "M:a", "M:b", o - before_m * d, o, priority=3)
    net.add_lane("M:b", "M:c", StraightLane(o, o + after_m * d, line_types=[C, C], priority=3, speed_limit=ROAD_SPEED))
    center = o + rho * _right_of(angle)
    start_phase = angle - beta - np.pi / 2
    arc_start = center + rho * np.array([np.cos(start_phase), np.sin(start_phase)])
    ramp_start = arc_start - ramp_m * np.array([np.cos(angle - beta), np.sin(angle - beta)])
    net.add_lane(
        "M:r", "M:q", StraightLane(ramp_start, arc_start, line_types=[C, C], priority=0, speed_limit=ROAD_SPEED)
    )
    arc = CircularLane(
        center,
        rho,
        start_phase,
        angle - np.pi / 2,
        clockwise=True,
        line_types=[N, C],
        priority=0,
        speed_limit=ROAD_SPEED,
    )
    net.add_lane("M:q", "M:b", arc)
    m.junction_centers["M"] = o
    m.junction_kind["M"] = "merge"
    m.entry_nodes += ["M:a", "M:r"]
    m.exit_nodes += ["M:c"]
    m.entries_of["M"] = {"M:b", "M:q"}
    m.challenger_lane["M:r"] = ("M:a", "M:b", 0)
