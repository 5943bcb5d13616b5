"""A planned route as the simulator and the drivers see it.

``RoutePath`` is the dense centre line of the planned lanes (one point per metre, highway-env
world frame), each point tagged with CARLA's RoadOption: LANEFOLLOW on roads, and inside a
junction LEFT / RIGHT / STRAIGHT from the heading change between the junction's entry and exit
(|change| < 30 deg: STRAIGHT; highway-env headings grow clockwise, so a positive change is a
right turn). ``global_plan`` downsamples it the way the leaderboard downsamples its global plan:
keep every point where the option changes and otherwise one point every ``spacing`` metres.
A sim roundabout is one junction, where CARLA's (Town03's) has a junction at every arm with
road between them, so its plan has a point at each arm of the ring; here that is the
``junction_lanes`` option: a point at every lane boundary inside a junction (the ring's arcs
from arm to arm; an intersection turn is one lane and gains none).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from efficientfuser.road_option import LANEFOLLOW, LEFT, RIGHT, STRAIGHT
from efficientfuser.sim.maps import LaneIndex, RoadMap


def wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def world_to_ne(xy) -> np.ndarray:
    """highway-env (x right, y down) -> (north, east) metres: north = -y, east = x."""
    xy = np.asarray(xy, dtype=float)
    return np.stack([-xy[..., 1], xy[..., 0]], axis=-1)


def heading_to_compass(heading: float) -> float:
    """highway-env heading (from +x, clockwise on screen) -> compass (from north, clockwise),
    wrapped to [-pi, pi) like CARLA's IMU compass after TCP's wrapping."""
    return float(wrap(heading + np.pi / 2))


@dataclass
class Projection:
    s: float  # distance along the route (m)
    lateral: float  # signed offset from the centre line (m, + = right of travel)
    index: int  # dense point index
    lane_pos: int  # index into RoutePath.lanes


class RoutePath:
    """Dense centre line of a lane sequence from ``start_s`` on the first lane to ``end_s`` on
    the last (a negative ``end_s`` counts from that lane's end)."""

    STEP = 1.0

    def __init__(self, road_map: RoadMap, lanes: list[LaneIndex], start_s: float = 0.0, end_s: float = -0.0) -> None:
        self.map = road_map
        self.lanes = list(lanes)
        pts, heads, lane_ids, cmds, widths = [], [], [], [], []
        junction_cmd = self._junction_commands()
        for i, index in enumerate(self.lanes):
            lane = road_map.lane(index)
            lo = start_s if i == 0 else 0.0
            if i == len(self.lanes) - 1:
                hi = end_s if end_s > 0 else lane.length + end_s
            else:
                hi = lane.length
            n = max(2, int(np.ceil((hi - lo) / self.STEP)) + 1)
            ss = np.linspace(lo, hi, n)
            if i > 0:
                ss = ss[1:]
            for s in ss:
                pts.append(lane.position(s, 0.0))
                heads.append(lane.heading_at(s))
                lane_ids.append(i)
                cmds.append(junction_cmd.get(i, LANEFOLLOW))
                widths.append(lane.width_at(s))
        self.xy = np.array(pts)
        self.heading = np.array(heads, dtype=float)
        self.lane_id = np.array(lane_ids)
        self.command = np.array(cmds)
        self.width = np.array(widths)
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])

    def _junction_commands(self) -> dict[int, int]:
        out, i = {}, 0
        while i < len(self.lanes):
            j_name = self.map.junction_of.get(self.lanes[i][:2])
            if j_name is None:
                i += 1
                continue
            j = i
            while j + 1 < len(self.lanes) and self.map.junction_of.get(self.lanes[j + 1][:2]) == j_name:
                j += 1
            first, last = self.map.lane(self.lanes[i]), self.map.lane(self.lanes[j])
            change = float(wrap(last.heading_at(last.length) - first.heading_at(0.0)))
            if abs(change) < np.radians(30):
                cmd = STRAIGHT
            elif abs(change) > np.radians(150):
                cmd = LEFT  # a U-turn is a left turn in right-hand traffic
            else:
                cmd = RIGHT if change > 0 else LEFT
            for k in range(i, j + 1):
                out[k] = cmd
            i = j + 1
        return out

    # -- queries
    def project(self, position, hint: int | None = None, window: tuple[int, int] = (-15, 60)) -> Projection:
        """Closest point of the route to ``position`` (searched near ``hint`` if given)."""
        p = np.asarray(position, dtype=float)
        if hint is None:
            lo, hi = 0, len(self.xy)
        else:
            lo, hi = max(0, hint + window[0]), min(len(self.xy), hint + window[1])
        d = np.sum((self.xy[lo:hi] - p) ** 2, axis=1)
        i = lo + int(np.argmin(d))
        h = self.heading[i]
        t = np.array([np.cos(h), np.sin(h)])
        rel = p - self.xy[i]
        along = float(rel @ t)
        lateral = float(rel[0] * -t[1] + rel[1] * t[0])
        s = float(np.clip(self.s[i] + along, 0.0, self.length))
        return Projection(s=s, lateral=lateral, index=i, lane_pos=int(self.lane_id[i]))

    @functools.cached_property
    def stop_lines(self) -> list:
        """(s, StopLine) of every signalised stop line the route crosses, in order: s is the
        distance along the route of the end of the lane into the junction."""
        out = []
        for i, index in enumerate(self.lanes[:-1]):
            stop = self.map.stop_line_of(index)
            rows = np.nonzero(self.lane_id == i)[0]
            if stop is not None and len(rows):
                out.append((float(self.s[rows[-1]]), stop))
        return out

    def index_at(self, s: float) -> int:
        return int(np.clip(np.searchsorted(self.s, s), 0, len(self.s) - 1))

    def point_at(self, s: float) -> np.ndarray:
        s = float(np.clip(s, 0.0, self.length))
        i = int(np.clip(np.searchsorted(self.s, s) - 1, 0, len(self.s) - 2))
        f = (s - self.s[i]) / max(self.s[i + 1] - self.s[i], 1e-9)
        return self.xy[i] * (1 - f) + self.xy[i + 1] * f

    def command_at(self, s: float) -> int:
        return int(self.command[self.index_at(s)])

    def global_plan(self, spacing: float = 50.0, junction_lanes: bool = False) -> list[tuple[tuple[float, float], int]]:
        """[((north, east), RoadOption), ...] downsampled like the leaderboard's global plan;
        ``junction_lanes``: also the first point of each further lane inside a junction."""
        keep, prev, dist = [], None, 0.0
        last = len(self.xy) - 1
        for i in range(len(self.xy)):
            opt = int(self.command[i])
            if i > 0:
                dist += float(self.s[i] - self.s[i - 1])
            ring = (
                junction_lanes
                and i > 0
                and self.lane_id[i] != self.lane_id[i - 1]
                and opt != LANEFOLLOW
                and int(self.command[i - 1]) != LANEFOLLOW
            )
            if i == 0 or opt != prev or dist > spacing or i == last or ring:
                keep.append(i)
                dist = 0.0
            prev = opt
        ne = world_to_ne(self.xy[keep])
        return [((float(n), float(e)), int(self.command[i])) for (n, e), i in zip(ne, keep)]
