"""The seeded town generator: a road network from a :class:`TownPlan`.

A town is a grid of junction sites (``TownPlan.grid``: rows down the screen, columns east) whose
block lengths, site offsets, arm angles, roundabout radii and roadside objects are drawn from
the plan's seed. Each site is one of

* ``signal`` / ``stop``: a 4-arm intersection, with traffic lights or with a priority road;
* ``signal3`` / ``stop3``: a 3-arm (T or Y) junction, the stem yielding to the through road;
* ``roundabout``: 4 arms, a ring of a drawn radius;

its arms point at the neighbouring sites (so the roads between them bend where the arms do not
line up) or, where there is none, leave on a curved spur. ``TownPlan.ramp`` adds a main road
joined by a ramp beside the grid. Node names follow :mod:`efficientfuser.sim.maps`
(``J{row}{col}:i{k}``, ``:x{k}``, ``:s{k}``, ``:t{k}``; arm k nominally 0 south, 1 west, 2 north,
3 east).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efficientfuser.sim.curve_lane import CurveLane
from efficientfuser.sim.maps import (
    LANE_WIDTH,
    ROAD_SPEED,
    C,
    RoadMap,
    S,
    _outward_at,
    _right_of,
    _rot,
    add_ramp,
    add_roundabout,
    add_stop_lines,
)
from efficientfuser.sim.road_network import FastRoadNetwork
from efficientfuser.sim.routes import wrap
from efficientfuser.sim.town_look import draw_look, draw_scenery

KINDS = ("signal", "stop", "signal3", "stop3", "roundabout")
STRAIGHT_DEG = 30.0  # a movement turning less than this is straight (sim.routes' rule)


@dataclass(frozen=True)
class TownPlan:
    """What a generated town is made of; the seed draws the rest. Lengths in metres."""

    grid: tuple[tuple[str, ...], ...]
    seed: int
    ramp: bool = False
    block_m: tuple[float, float] = (115.0, 160.0)  # centre to centre of neighbouring sites
    site_jitter_m: float = 8.0
    arm_jitter_deg: float = 16.0  # a spur's arm off its nominal direction, at most
    road_jitter_deg: float = 5.0  # a linked arm off the line to its neighbour, at most
    spur_m: tuple[float, float] = (75.0, 95.0)
    spur_bend_deg: float = 30.0
    radii_m: tuple[float, ...] = (12.0, 16.0, 20.0)
    junction_half_m: float = 12.0
    green_scale: tuple[float, float] = (0.75, 1.0)
    scenery_every_m: tuple[float, float] = (14.0, 30.0)
    trees: float = 0.5  # the share of trees among the roadside objects

    def __post_init__(self) -> None:
        for row in self.grid:
            for kind in row:
                if kind not in KINDS:
                    raise ValueError(f"unknown junction kind {kind!r} (known: {', '.join(KINDS)})")


def heading_of(vector) -> float:
    return float(np.arctan2(vector[1], vector[0]))


def add_angled_junction(
    m: RoadMap, name: str, center, angles: dict[int, float], major: tuple[int, ...], half: float
) -> dict:
    """A 3- or 4-arm junction with its arms at ``angles`` (arm -> angle, :func:`_outward_at`),
    each movement a curve from the arm's entry port to the exit port of another arm. The
    ``major`` arms have right of way (priority 3; their left turns 2), the others yield (1, 0)."""
    c = np.asarray(center, dtype=float)
    ports = {}
    for k, a in angles.items():
        rot = _rot(a)
        ports[k] = (c + rot @ np.array([LANE_WIDTH / 2, half]), c + rot @ np.array([-LANE_WIDTH / 2, half]))
    for k, a in angles.items():
        inward = heading_of(-_outward_at(a))
        p = 3 if k in major else 1
        for j, b in angles.items():
            if j == k:
                continue
            outward = heading_of(_outward_at(b))
            left = float(wrap(outward - inward)) < -np.radians(STRAIGHT_DEG)
            lane = CurveLane(
                ports[k][0], inward, ports[j][1], outward, priority=p - 1 if left else p, speed_limit=ROAD_SPEED
            )
            m.network.add_lane(f"{name}:i{k}", f"{name}:x{j}", lane)
            m.junction_of[(f"{name}:i{k}", f"{name}:x{j}")] = name
        m.entries_of.setdefault(name, set()).add(f"{name}:i{k}")
    m.junction_centers[name] = c
    m.junction_half[name] = half
    m.arm_angles[name] = dict(angles)
    return ports


def curved_road(m: RoadMap, a: str, b: str, start, start_heading: float, end, end_heading: float) -> None:
    lane = CurveLane(start, start_heading, end, end_heading, line_types=(S, C), priority=2, speed_limit=ROAD_SPEED)
    m.network.add_lane(a, b, lane)


def add_curved_spur(m: RoadMap, name: str, k: int, ports: dict, angle: float, length: float, bend: float) -> None:
    """Arm ``k``'s spur: both lanes of a road that leaves along ``angle`` and turns by ``bend``
    over ``length``, the incoming one ending at the entry port, the outgoing one starting at
    the exit port."""
    entry, exit_pt = ports[k]
    out = heading_of(_outward_at(angle))
    mouth = (np.asarray(entry) + np.asarray(exit_pt)) / 2
    far = mouth + length * np.array([np.cos(out + bend / 2), np.sin(out + bend / 2)])
    far_heading = out + bend
    side = _right_of(far_heading) * LANE_WIDTH / 2
    curved_road(m, f"{name}:s{k}", f"{name}:i{k}", far - side, far_heading + np.pi, entry, out + np.pi)
    curved_road(m, f"{name}:x{k}", f"{name}:t{k}", exit_pt, out, far + side, far_heading)
    m.entry_nodes.append(f"{name}:s{k}")
    m.exit_nodes.append(f"{name}:t{k}")


def link(m: RoadMap, a: str, ka: int, ports_a: dict, angle_a: float, b: str, kb: int, ports_b: dict, angle_b: float):
    """A two-way road between arm ``ka`` of junction ``a`` and arm ``kb`` of ``b``."""
    out_a, out_b = heading_of(_outward_at(angle_a)), heading_of(_outward_at(angle_b))
    curved_road(m, f"{a}:x{ka}", f"{b}:i{kb}", ports_a[ka][1], out_a, ports_b[kb][0], out_b + np.pi)
    curved_road(m, f"{b}:x{kb}", f"{a}:i{ka}", ports_b[kb][1], out_b, ports_a[ka][0], out_a + np.pi)


# ----------------------------------------------------------------------------------------------
# the plan's town


NEIGHBOUR = {0: (1, 0), 1: (0, -1), 2: (-1, 0), 3: (0, 1)}  # arm -> (d row, d col)


def _sites(plan: TownPlan, rng: np.random.Generator) -> dict[tuple[int, int], np.ndarray]:
    rows, cols = len(plan.grid), max(len(r) for r in plan.grid)
    ys = np.r_[0.0, np.cumsum(rng.uniform(*plan.block_m, rows - 1))]
    xs = np.r_[0.0, np.cumsum(rng.uniform(*plan.block_m, cols - 1))]
    j = plan.site_jitter_m
    return {
        (r, c): np.array([xs[c], ys[r]]) + rng.uniform(-j, j, 2)
        for r, row in enumerate(plan.grid)
        for c, _ in enumerate(row)
    }


def _arms(plan: TownPlan, sites: dict, rng: np.random.Generator) -> dict[tuple[int, int], dict[int, float]]:
    """Each site's arms (arm -> angle): a 3-arm site drops one arm without a neighbour when it
    has one; a linked arm points at its neighbour, a spur's off its nominal direction."""
    arms = {}
    for (r, c), centre in sites.items():
        kind = plan.grid[r][c]
        linked = {k for k, (dr, dc) in NEIGHBOUR.items() if (r + dr, c + dc) in sites}
        keep = set(range(4))
        if kind.endswith("3"):
            free = sorted(set(range(4)) - linked) or sorted(linked)
            keep.discard(free[int(rng.integers(len(free)))])
        angles = {}
        for k in sorted(keep):
            if k in linked:
                dr, dc = NEIGHBOUR[k]
                v = sites[(r + dr, c + dc)] - centre
                nominal = heading_of(v) - np.pi / 2  # the angle whose outward vector is v
                angles[k] = nominal + np.radians(rng.uniform(-plan.road_jitter_deg, plan.road_jitter_deg))
            else:
                angles[k] = k * np.pi / 2 + np.radians(rng.uniform(-plan.arm_jitter_deg, plan.arm_jitter_deg))
        arms[(r, c)] = angles
    return arms


def _junction(m: RoadMap, plan: TownPlan, name: str, kind: str, centre, angles: dict, rng) -> dict:
    if kind == "roundabout":
        radius = float(plan.radii_m[int(rng.integers(len(plan.radii_m)))])
        rotation = float(np.mean([wrap(a - k * np.pi / 2) for k, a in angles.items()]))
        ports = add_roundabout(m, name, centre, radius=radius, rotation=rotation)
        m.arm_angles[name] = {k: k * np.pi / 2 + rotation for k in range(4)}
        return ports
    ks = sorted(angles)
    if len(ks) == 3:  # the through road: the two arms most nearly opposite
        pairs = [(a, b) for i, a in enumerate(ks) for b in ks[i + 1 :]]
        major = max(pairs, key=lambda p: abs(float(wrap(angles[p[0]] - angles[p[1]]))))
    else:
        major = (1, 3) if rng.uniform() < 0.5 else (0, 2)
    ports = add_angled_junction(m, name, centre, angles, major, plan.junction_half_m)
    m.junction_kind[name] = "signal" if kind.startswith("signal") else "intersection"
    if kind.startswith("signal"):
        m.signalised.append(name)
        for k in ks:
            m.phase_of[(name, k)] = 0 if k in major else 1
    return ports


def build_town(name: str, plan: TownPlan) -> RoadMap:
    """The town ``name`` of ``plan``: junctions, roads, spurs, the ramp, lights, look, scenery."""
    rng = np.random.default_rng(plan.seed)
    m = RoadMap(name=name, network=FastRoadNetwork(), look=draw_look(rng))
    m.green_scale = float(rng.uniform(*plan.green_scale))
    sites = _sites(plan, rng)
    arms = _arms(plan, sites, rng)
    ports = {}
    for (r, c), centre in sites.items():
        ports[(r, c)] = _junction(m, plan, f"J{r}{c}", plan.grid[r][c], centre, arms[(r, c)], rng)
    for r, c in sites:
        jn = f"J{r}{c}"
        angles = m.arm_angles[jn]
        for k in sorted(ports[(r, c)]):
            dr, dc = NEIGHBOUR[k]
            nb = (r + dr, c + dc)
            kb = (k + 2) % 4
            if nb in sites and kb in ports[nb]:
                if k in (0, 3):  # each pair once, from its north / west member
                    nbn = f"J{nb[0]}{nb[1]}"
                    link(m, jn, k, ports[(r, c)], angles[k], nbn, kb, ports[nb], m.arm_angles[nbn][kb])
            else:
                bend = np.radians(rng.uniform(-plan.spur_bend_deg, plan.spur_bend_deg))
                add_curved_spur(m, jn, k, ports[(r, c)], angles[k], float(rng.uniform(*plan.spur_m)), bend)
    if plan.ramp:
        _add_town_ramp(m, sites, rng)
    add_stop_lines(m)
    m.scenery = _scenery(m, plan, rng)
    return m


def _add_town_ramp(m: RoadMap, sites: dict, rng: np.random.Generator) -> None:
    """The ramp's main road below the grid, clear of its southern spurs."""
    lo = np.min(list(sites.values()), axis=0)
    hi = np.max(list(sites.values()), axis=0)
    origin = np.array([(lo[0] + hi[0]) / 2 + rng.uniform(-20, 20), hi[1] + 190.0])
    east = rng.uniform() < 0.5
    add_ramp(
        m,
        origin,
        0.0 if east else np.pi,
        beta=float(rng.uniform(0.15, 0.3)),
        rho=float(rng.uniform(50, 75)),
        ramp_m=float(rng.uniform(75, 100)),
        before_m=float(rng.uniform(120, 140)),
        after_m=float(rng.uniform(110, 130)),
    )


def _scenery(m: RoadMap, plan: TownPlan, rng: np.random.Generator) -> list:
    """Buildings and trees along the roads' right verges, every ``plan.scenery_every_m``, clear
    of every lane (their footprint 4 m beyond the road's edge) and of the junctions."""
    centre_line = np.concatenate(
        [
            np.array([lane.position(s, 0.0) for s in np.linspace(0, lane.length, max(2, int(lane.length) + 1))])
            for lane in m.network.lanes_list()
        ]
    )
    hubs = [(c, m.junction_half.get(j, 30.0) + 14.0) for j, c in m.junction_centers.items()]
    out = []
    for a, to in m.network.graph.items():
        for b, lanes in to.items():
            if (a, b) in m.junction_of:
                continue
            lane = lanes[0]
            s = float(rng.uniform(*plan.scenery_every_m))
            while s < lane.length - 4.0:
                offset = LANE_WIDTH / 2 + float(rng.uniform(8.0, 14.0))
                p = lane.position(s, offset)
                heading = lane.heading_at(s)
                items = draw_scenery(rng, p, heading, plan.trees)
                reach = max(max(i.length, i.width) for i in items) / 2
                clear = np.min(np.linalg.norm(centre_line - p, axis=1)) > LANE_WIDTH + 4.0 + reach
                if clear and all(np.linalg.norm(p - c) > r for c, r in hubs):
                    out += items
                    centre_line = np.vstack([centre_line, p[None]])  # no two objects on one spot
                s += float(rng.uniform(*plan.scenery_every_m))
    return out
