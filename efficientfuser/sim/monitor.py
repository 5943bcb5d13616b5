"""Leaderboard-like bookkeeping of one route in the embedded simulator.

``InfractionMonitor`` records, with the leaderboard's keys and messages
(``efficientfuser.eval.records``): collisions_vehicle (ends the route by default: a crashed
highway-env car cannot drive on), collisions_layout (each time the ego leaves the tarmac),
outside_route_lanes (distance with the ego's centre outside the planned lanes, as a percentage
of the route), red_light (as leaderboard 1.0 counts it: a point of the car's tail, between 0.8 and 1 half
lengths (+ 1 m) behind its centre, crosses a stop line while that light is red, the car
driving with the lane, within ``sim.lights.red_light_radius_m`` of the line; each light once
until another is crossed), route_dev (farther than ``sim.route_dev_m`` from the planned lanes: ends),
route_timeout (ends) and vehicle_blocked (slow for ``sim.blocked_s`` with no vehicle ahead:
ends). Route completion is the distance along the planned lanes.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from efficientfuser.config import SimConfig
from efficientfuser.eval.records import (
    COLLISIONS_LAYOUT,
    COLLISIONS_VEHICLE,
    INFRACTION_KEYS,
    RED_LIGHT,
    ROUTE_DEV,
    ROUTE_TIMEOUT,
    VEHICLE_BLOCKED,
)
from efficientfuser.sim.lights import RED, Signals, tail_offset
from efficientfuser.sim.routes import RoutePath, world_to_ne


class InfractionMonitor:
    """Leaderboard-like bookkeeping of one route (see the module docstring)."""

    OFFROAD_MARGIN = 1.0  # m beyond a lane's edge before the centre counts as off the road

    def __init__(self, path: RoutePath, cfg: SimConfig, signals: Optional[Signals] = None) -> None:
        self.path, self.cfg, self.signals = path, cfg, signals
        self.last_tail: Optional[np.ndarray] = None
        self.last_light = None  # the stop line of the last red light run
        self.infractions: dict[str, list[str]] = {k: [] for k in INFRACTION_KEYS}
        self.hint = 0
        self.best_s = 0.0
        self.outside_m = 0.0
        self.driven_m = 0.0
        self.offroad = False
        self.slow_for = 0.0
        self.timeout = cfg.timeout_base_s + cfg.timeout_per_m_s * path.length
        self.done = False
        self.completed = False
        self.crashed = False
        self.last_pos: Optional[np.ndarray] = None

    @staticmethod
    def _where(pos) -> str:
        n, e = world_to_ne(pos)
        return f"(x={e:.3f}, y={-n:.3f}, z=0.000)"

    def update(self, ego: Vehicle, road, t: float) -> None:
        if self.done:
            return
        pos = np.array(ego.position, dtype=float)
        step = 0.0 if self.last_pos is None else float(np.linalg.norm(pos - self.last_pos))
        self.last_pos = pos
        self.driven_m += step
        proj = self.path.project(pos, self.hint)
        self.hint = proj.index
        far = (
            abs(proj.lateral) > self.cfg.route_dev_m
            or float(np.linalg.norm(pos - self.path.xy[proj.index])) > self.cfg.route_dev_m + 3.0
        )
        if not far:
            self.best_s = max(self.best_s, proj.s)
        half = self.path.width[proj.index] / 2
        if abs(proj.lateral) > half:
            self.outside_m += step
        # off the tarmac: far from every lane (the closest one is highway-env's ego.lane)
        lane = road.network.get_lane(ego.lane_index)
        ls, ll = lane.local_coordinates(pos)
        off = abs(ll) > lane.width_at(ls) / 2 + self.OFFROAD_MARGIN or ls < -3 or ls > lane.length + 3
        if off and not self.offroad:
            self.infractions[COLLISIONS_LAYOUT].append(
                f"Agent collided against object with type=static.offroad and id=0 at {self._where(pos)}"
            )
        self.offroad = off
        self._check_red_light(ego, pos, t)
        if ego.crashed and not self.crashed:
            self.crashed = True
            other = next((v for v in road.vehicles if v is not ego and v.crashed), None)
            oid = road.vehicles.index(other) if other is not None else 0  # deterministic
            self.infractions[COLLISIONS_VEHICLE].append(
                f"Agent collided against object with type=vehicle.highway_env and id={oid} at {self._where(pos)}"
            )
            if self.cfg.stop_on_collision:
                self.done = True
        if self.best_s >= self.path.length - self.cfg.arrive_tolerance_m:
            self.completed = True
            self.done = True
            return
        if far:
            self.infractions[ROUTE_DEV].append(f"Agent deviated from the route at {self._where(pos)}")
            self.done = True
            return
        if ego.speed < self.cfg.blocked_speed and not self._something_ahead(ego, road):
            self.slow_for += self.cfg.dt
        else:
            self.slow_for = 0.0
        if self.slow_for >= self.cfg.blocked_s:
            self.infractions[VEHICLE_BLOCKED].append(f"Agent got blocked at {self._where(pos)}")
            self.done = True
            return
        if t >= self.timeout:
            self.infractions[ROUTE_TIMEOUT].append("Route timeout.")
            self.done = True

    def _check_red_light(self, ego: Vehicle, pos: np.ndarray, t: float) -> None:
        if self.signals is None:
            return
        fwd = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        tail = pos - fwd * tail_offset(ego.LENGTH)
        last, self.last_tail = self.last_tail, tail
        if last is None:
            return
        p = self.cfg.lights
        for stop in self.signals.stop_lines:
            d = stop.direction
            before, after = float((last - stop.point) @ d), float((tail - stop.point) @ d)
            lateral = float((tail - stop.point) @ np.array([-d[1], d[0]]))
            if not (before < 0.0 <= after) or abs(lateral) > stop.half_span:
                continue
            if stop is self.last_light:
                continue
            self.last_light = None  # another light passed: a red one counts again
            if (
                float(fwd @ d) > 0
                and float(np.linalg.norm(tail - stop.point)) <= p.red_light_radius_m
                and self.signals.state(stop, t) == RED
            ):
                self.infractions[RED_LIGHT].append(f"Agent ran a red light {stop.name} at {self._where(stop.point)}")
                self.last_light = stop

    def _something_ahead(self, ego: Vehicle, road) -> bool:
        h = ego.heading
        fwd = np.array([np.cos(h), np.sin(h)])
        for v in road.vehicles:
            if v is ego:
                continue
            d = v.position - ego.position
            dist = float(np.linalg.norm(d))
            if dist < self.cfg.blocked_clear_m and float(d @ fwd) > -1.0:
                return True
        return False

    @property
    def route_completion(self) -> float:
        if self.completed:
            return 100.0
        return float(np.clip(100.0 * self.best_s / max(self.path.length, 1e-6), 0.0, 100.0))

    @property
    def outside_percent(self) -> float:
        return float(np.clip(100.0 * self.outside_m / max(self.path.length, 1e-6), 0.0, 100.0))
