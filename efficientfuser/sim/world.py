"""The embedded closed-loop simulator: highway-env driven like a CARLA agent is driven.

Coordinates. highway-env's world frame has x to the right of the screen and y down the screen
(metres); a heading of 0 points along +x and headings grow clockwise on screen. The policy
sees CARLA-agent quantities in a north/east frame fixed as

    north = -y,  east = x,  compass = heading + pi/2  (wrapped to [-pi, pi)),

so the compass is measured clockwise from north like CARLA's IMU, and the project's ego frame
(x forward, y left) follows from it exactly as from CARLA's GPS + compass.

Control. The driver returns CARLA controls throttle in [0, 1], steer in [-1, 1] (positive =
right) and brake in [0, 1]. They become highway-env ContinuousAction values as

    acceleration = throttle * sim.max_accel - brake * sim.max_brake        (m/s^2)
    steering     = steer * sim.max_steer_rad                               (front-wheel angle)

highway-env's positive steering turns the car clockwise on screen, i.e. to the right in the
north/east frame, so no sign flip is needed. The ego's speed is kept in [0, sim.max_speed]
(it never reverses). One control is held for 1/policy_frequency s (simulation at 15 Hz).

Episode rules, leaderboard-like (see ``InfractionMonitor``): collisions_vehicle (ends the route
by default: a crashed highway-env car cannot drive on), collisions_layout (each time the ego
leaves the tarmac), outside_route_lanes (distance with the ego's centre outside the planned
lanes, as a percentage of the route), route_dev (farther than sim.route_dev_m from the planned
lanes: ends), route_timeout (ends), vehicle_blocked (slow for sim.blocked_s with no vehicle
ahead: ends). Route completion is the distance along the planned lanes.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Protocol

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import ObservationType
from highway_env.road.regulation import RegulatedRoad
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from efficientfuser.sim import render
from efficientfuser.sim.config import SimConfig
from efficientfuser.sim.maps import RoadMap, get_map
from efficientfuser.sim.routes import RoutePath, RoutePlanner, heading_to_compass, world_to_ne
from efficientfuser.sim.suites import Route, get_suite

COLLISIONS_VEHICLE = "collisions_vehicle"
COLLISIONS_LAYOUT = "collisions_layout"
OUTSIDE_ROUTE_LANES = "outside_route_lanes"
ROUTE_DEV = "route_dev"
ROUTE_TIMEOUT = "route_timeout"
VEHICLE_BLOCKED = "vehicle_blocked"
INFRACTION_KEYS = (COLLISIONS_VEHICLE, COLLISIONS_LAYOUT, OUTSIDE_ROUTE_LANES, ROUTE_DEV,
                   ROUTE_TIMEOUT, VEHICLE_BLOCKED)


# ----------------------------------------------------------------------------------------------
# vehicles

class EgoVehicle(Vehicle):
    """The driven car: highway-env's kinematic bicycle, speed clipped to [0, max]."""

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = float(np.clip(self.speed, 0.0, self.MAX_SPEED))

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        """Constant speed and steering rollout of the bicycle model (highway-env's version
        deep-copies the vehicle, and with it the whole road, on every call)."""
        beta = np.arctan(0.5 * np.tan(float(self.action["steering"])))
        x, y = float(self.position[0]), float(self.position[1])
        h, v, t_prev = float(self.heading), float(self.speed), 0.0
        positions, headings = [], []
        for t in times:
            dt = float(t) - t_prev
            t_prev = float(t)
            x += v * np.cos(h + beta) * dt
            y += v * np.sin(h + beta) * dt
            h += v * np.sin(beta) / (self.LENGTH / 2) * dt
            positions.append(np.array([x, y]))
            headings.append(h)
        return positions, headings


class TrafficRoad(RegulatedRoad):
    """highway-env's regulated road (the lower-priority car of a predicted conflict stops),
    with each car's 3 s prediction computed once per check and far pairs skipped."""

    HORIZON, STEP = 3.0, 0.25

    def enforce_road_rules(self) -> None:
        for v in self.vehicles:
            if getattr(v, "is_yielding", False):
                if v.yield_timer >= self.YIELD_DURATION * self.REGULATION_FREQUENCY:
                    v.target_speed = v.lane.speed_limit
                    if "color" in v.__dict__:
                        del v.color
                    v.is_yielding = False
                else:
                    v.yield_timer += 1
        times = np.arange(self.STEP, self.HORIZON, self.STEP)
        preds = {}
        vehicles = self.vehicles
        for i in range(len(vehicles) - 1):
            for j in range(i + 1, len(vehicles)):
                a, b = vehicles[i], vehicles[j]
                reach = (a.speed + b.speed) * self.HORIZON + a.LENGTH + b.LENGTH
                if np.linalg.norm(a.position - b.position) > reach:
                    continue
                for v in (a, b):
                    if id(v) not in preds:
                        preds[id(v)] = v.predict_trajectory_constant_speed(times)
                if self._conflict(a, b, preds[id(a)], preds[id(b)]):
                    loser = self.respect_priorities(a, b)
                    if self._inside(loser):     # yield before a junction, never inside it
                        other = b if loser is a else a
                        loser = other if not self._inside(other) else None
                    if isinstance(loser, ControlledVehicle) and not isinstance(loser, MDPVehicle):
                        loser.target_speed = 0
                        loser.is_yielding = True
                        loser.yield_timer = 0

    def step(self, dt: float) -> None:
        """``RegulatedRoad.step`` (the rules every few steps, then every car's step and the
        collision checks), with the pairs of cars farther apart than highway-env's own spherical
        pre-check (``RoadObject._is_colliding``) skipped in one array operation; the close pairs
        go through ``handle_collisions`` in highway-env's order."""
        self.steps += 1
        if self.steps % int(1 / dt / self.REGULATION_FREQUENCY) == 0:
            self.enforce_road_rules()
        vehicles = self.vehicles
        for v in vehicles:
            v.step(dt)
        for i, j in self.close_pairs(dt):
            vehicles[i].handle_collisions(vehicles[j], dt)
        for v in vehicles:
            for other in self.objects:
                v.handle_collisions(other, dt)

    def close_pairs(self, dt: float) -> list[tuple[int, int]]:
        """(i, j), i < j in row order: the pairs of ``vehicles`` within highway-env's spherical
        collision pre-check, (diagonal_i + diagonal_j) / 2 + speed_i dt (a hair wider, so that
        ties are left to highway-env)."""
        vehicles = self.vehicles
        if len(vehicles) < 2:
            return []
        pos = np.array([v.position for v in vehicles], dtype=float)              # (n, 2)
        half = np.array([v.diagonal / 2 for v in vehicles])                       # (n,)
        reach = half[:, None] + half[None, :] + np.array([v.speed * dt for v in vehicles])[:, None]
        dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)         # (n, n)
        close = np.triu(dist <= reach + 1e-6, k=1)
        return [(int(i), int(j)) for i, j in zip(*np.nonzero(close))]

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """highway-env's preceding and following vehicle on ``lane_index`` (default: the
        vehicle's lane), testing only the cars inside the lane's box
        (``FastRoadNetwork.near_lane``); the others cannot be on the lane."""
        if self.neighbour_vehicles_connected_lanes or not hasattr(self.network, "near_lane"):
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        x0, y0, x1, y1 = self.network.near_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = v_front = v_rear = None
        for v in self.vehicles + self.objects:
            x, y = v.position[0], v.position[1]
            if v is vehicle or not (x0 <= x <= x1 and y0 <= y <= y1) or isinstance(v, Landmark):
                continue
            s_v, lat_v = lane.local_coordinates(v.position)
            if not lane.on_lane(v.position, s_v, lat_v, margin=1):
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front, v_front = s_v, v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear, v_rear = s_v, v
        return v_front, v_rear

    def _inside(self, v) -> bool:
        junctions = getattr(self, "junction_of", {})
        return v.lane_index is not None and v.lane_index[:2] in junctions

    @staticmethod
    def _conflict(v1, v2, pred1, pred2) -> bool:
        for p1, h1, p2, h2 in zip(pred1[0], pred1[1], pred2[0], pred2[1]):
            if np.linalg.norm(p2 - p1) > v1.LENGTH:
                continue
            if utils.rotated_rectangles_intersect((p1, 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, h1),
                                                  (p2, 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, h2)):
                return True
        return False


class TrafficVehicle(IDMVehicle):
    """Other cars: IDM on their planned lanes, no lane changes (every road has one lane)."""

    DISTANCE_WANTED = 6.0
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -4.0

    def __init__(self, road, position, heading=0, speed=0, target_lane_index=None,
                 target_speed=None, route=None, enable_lane_change=False, timer=None):
        super().__init__(road, position, heading, speed, target_lane_index, target_speed, route,
                         enable_lane_change=False, timer=timer)


class _NullObservation(ObservationType):
    """highway-env's own observations are unused (views are drawn by ``render``)."""

    def space(self) -> spaces.Space:
        return spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return np.zeros(1, dtype=np.float32)


# ----------------------------------------------------------------------------------------------
# the gymnasium environment

class RouteEnv(AbstractEnv):
    """A highway-env environment on one of ``maps``' layouts, with the ego on a planned route
    and IDM traffic; ``config["route"]`` (a ``Route``) and ``config["sim"]`` choose them. The
    reward is always 0 and the env never terminates by itself: ``SimWorld`` keeps the score."""

    STUCK_S = 10.0     # a traffic car stopped (< 1 m/s) this long is removed (gridlocks of IDM traffic)

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "action": {"type": "ContinuousAction"},
            "simulation_frequency": 15,
            "policy_frequency": 5,
            "route": None,
            "sim": None,
        })
        return config

    def define_spaces(self) -> None:
        self.observation_type = _NullObservation(self)
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def _reward(self, action) -> float:
        return 0.0

    def _is_terminated(self) -> bool:
        return False

    def _is_truncated(self) -> bool:
        return False

    # -- scene
    def _reset(self) -> None:
        self.sim_cfg: SimConfig = self.config["sim"] or SimConfig()
        route: Route = self.config["route"] or get_suite("sim-short")[0]
        self.route = route
        self.road_map: RoadMap = get_map(route.map_name)
        self.path = route.path()
        self.road = TrafficRoad(network=self.road_map.network, np_random=self.np_random,
                                  record_history=False)
        self.road.junction_of = self.road_map.junction_of
        lanes = self.path.lanes
        first = self.road_map.lane(lanes[0])
        ego = EgoVehicle(self.road, first.position(route.start_s, 0.0),
                         heading=first.heading_at(route.start_s), speed=0.0)
        ego.MIN_SPEED, ego.MAX_SPEED = 0.0, float(self.sim_cfg.max_speed)
        ego.speed = float(min(self.np_random.uniform(3.0, 6.0), ego.MAX_SPEED))
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]
        traffic = route.traffic
        self._spawn_lanes = self._entry_lanes()
        if traffic.challenger:
            self._spawn_challenger()
        tries = 0
        while sum(1 for v in self.road.vehicles if v is not ego) < traffic.initial and tries < 60:
            tries += 1
            self._spawn_random(initial=True)

    def _entry_lanes(self) -> list[tuple]:
        """Lanes that lead into a junction and start at a spur or a connecting road."""
        out = []
        for a, to in self.road_map.network.graph.items():
            for b in to:
                if (a, b) in self.road_map.junction_of:
                    continue
                if a in self.road_map.entry_nodes or b.split(":")[-1].startswith("i") \
                        or b in ("M:b", "M:q"):
                    out.append((a, b, 0))
        return out

    def _route_for(self, lane_index: tuple) -> list[tuple]:
        """A random onward route from ``lane_index`` to one of the map's exits (no U-turn)."""
        nodes = self.road_map.exit_nodes
        rng = self.np_random
        start = lane_index[1]
        for _ in range(8):
            goal = nodes[int(rng.integers(len(nodes)))]
            path = self.road_map.shortest_path(start, goal)
            if len(path) < 2:
                continue
            # refuse a U-turn straight back out of the arm we came from
            if goal.endswith(f"t{lane_index[0][-1]}") and goal.split(":")[0] == lane_index[0].split(":")[0] \
                    and len(path) <= 3:
                continue
            return [lane_index] + [(a, b, 0) for a, b in zip(path[:-1], path[1:])]
        return [lane_index]

    def _free(self, position: np.ndarray, radius: float) -> bool:
        return all(np.linalg.norm(v.position - position) >= radius for v in self.road.vehicles)

    def _add_vehicle(self, lane_index: tuple, s: float, speed: float) -> Optional[TrafficVehicle]:
        lane = self.road_map.lane(lane_index)
        pos = lane.position(s, 0.0)
        if not self._free(pos, 12.0):
            return None
        v = TrafficVehicle(self.road, pos, heading=lane.heading_at(s), speed=speed,
                           target_speed=self.road_map.lane(lane_index).speed_limit)
        v.route = self._route_for(lane_index)
        v.target_lane_index = lane_index
        v.randomize_behavior()
        self.road.vehicles.append(v)
        return v

    def _spawn_random(self, initial: bool) -> None:
        ego = self.vehicle
        rng = self.np_random
        lanes = self._spawn_lanes
        if not lanes:
            return
        li = lanes[int(rng.integers(len(lanes)))]
        lane = self.road_map.lane(li)
        if initial:
            s = float(rng.uniform(0.0, max(lane.length - 8.0, 1.0)))
        else:
            s = float(min(lane.length * 0.3, 20.0)) if li[0] not in self.road_map.entry_nodes else 0.0
        pos = lane.position(s, 0.0)
        d = float(np.linalg.norm(pos - ego.position))
        min_d = 25.0 if initial else 60.0
        if d < min_d or d > self.sim_cfg.spawn_radius_m:
            return
        if li == self.path.lanes[0] and initial:   # nobody right behind the ego at the start
            ego_s = self.route.start_s
            if s < ego_s:
                return
        self._add_vehicle(li, s, float(rng.uniform(6.0, 9.0)))

    def _spawn_challenger(self) -> None:
        """One car on another arm of the ego's first junction, timed to arrive with the ego."""
        rng = self.np_random
        ego = self.vehicle
        lanes = self.path.lanes
        jpos = next((i for i, li in enumerate(lanes) if li[:2] in self.road_map.junction_of), None)
        if jpos is None:   # merges: a main-road car near the merge point
            if self.route.map_name == "merge" and lanes[0][0] == "M:r":
                li = ("M:a", "M:b", 0)
                lane = self.road_map.lane(li)
                d_ego = self.path.s[self.path.index_at(1e9)] - 80.0
                s = lane.length - float(d_ego) * rng.uniform(0.7, 1.2)
                self._add_vehicle(li, float(np.clip(s, 0.0, lane.length - 5)), 8.0)
            return
        entry_lane = lanes[jpos - 1]
        d_ego = self.road_map.lane(entry_lane).length - (self.route.start_s if jpos == 1 else 0.0)
        junction = self.road_map.junction_of[lanes[jpos][:2]]
        arms = [li for li in self._spawn_lanes
                if li[1].startswith(junction + ":i") and li[1] != entry_lane[1]]
        if not arms:
            return
        li = arms[int(rng.integers(len(arms)))]
        lane = self.road_map.lane(li)
        speed = float(rng.uniform(7.0, 9.0))
        t_ego = d_ego / max(ego.speed + 2.0, 4.0)
        s = lane.length - speed * t_ego * rng.uniform(0.6, 1.3)
        self._add_vehicle(li, float(np.clip(s, 0.0, lane.length - 3.0)), speed)

    def step(self, action):
        out = super().step(action)
        self._manage_traffic()
        return out

    def _manage_traffic(self) -> None:
        ego = self.vehicle
        keep = []
        for v in self.road.vehicles:
            if v is ego:
                keep.append(v)
                continue
            lane = v.lane
            far = np.linalg.norm(v.position - ego.position) > self.sim_cfg.spawn_radius_m + 20
            at_end = (v.lane_index[1] in self.road_map.exit_nodes
                      and lane.local_coordinates(v.position)[0] > lane.length - 6.0)
            dt = 1.0 / self.config["policy_frequency"]
            v.stopped_for = getattr(v, "stopped_for", 0.0) + dt if v.speed < 1.0 else 0.0
            v.crashed_for = getattr(v, "crashed_for", 0.0) + dt if v.crashed else 0.0
            # a traffic gridlock or a crash between two traffic cars: take the car away
            stuck = v.stopped_for > self.STUCK_S or v.crashed_for > 3.0
            if not (far or at_end or stuck):
                keep.append(v)
        self.road.vehicles = keep
        rate = self.route.traffic.rate
        if rate <= 0:
            return
        p = rate / self.config["policy_frequency"]
        for li in self._spawn_lanes:
            if len(self.road.vehicles) - 1 >= self.sim_cfg.max_vehicles:
                break
            if self.np_random.uniform() < p:
                lane = self.road_map.lane(li)
                s = 0.0 if li[0] in self.road_map.entry_nodes else float(min(lane.length * 0.3, 20.0))
                pos = lane.position(s, 0.0)
                d = float(np.linalg.norm(pos - ego.position))
                if 60.0 <= d <= self.sim_cfg.spawn_radius_m:
                    self._add_vehicle(li, s, float(self.np_random.uniform(6.0, 9.0)))


# ----------------------------------------------------------------------------------------------
# what the driver sees

@dataclass
class Privileged:
    """Ground truth for the expert only: the env, its road (network + vehicles), the ego and
    the planned route."""

    env: RouteEnv
    road: Any
    ego: Vehicle
    path: RoutePath
    progress_index: int
    road_map: RoadMap


@dataclass
class Observation:
    front_rgb: Optional[np.ndarray]       # (H, W, 3) uint8, main view (None: not drawn)
    focus_rgb: Optional[np.ndarray]       # (h, w, 3) uint8, zoomed view, same centre
    speed: float                          # m/s
    position: tuple[float, float]         # (north, east) m, GPS-like
    compass: float                        # rad, clockwise from north
    timestamp: float                      # s since the route started
    command: int                          # RoadOption of the current target (1..4)
    target_point: tuple[float, float]     # (north, east) m of the current plan target
    privileged: Optional[Privileged] = field(default=None, repr=False)


class Driver(Protocol):
    """A driver whose ``uses_views`` is False (the expert, the baselines) reads no image, so
    :func:`run_episode` does not draw them: the expert drives sim-short twice in 20-24 s
    instead of 35 s."""

    def reset(self) -> None: ...
    def set_route(self, route_points: list) -> None: ...
    def step(self, observation: Observation): ...


# ----------------------------------------------------------------------------------------------
# infractions

class InfractionMonitor:
    """Leaderboard-like bookkeeping of one route (see the module docstring)."""

    OFFROAD_MARGIN = 1.0     # m beyond a lane's edge before the centre counts as off the road

    def __init__(self, path: RoutePath, cfg: SimConfig) -> None:
        self.path, self.cfg = path, cfg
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
        far = abs(proj.lateral) > self.cfg.route_dev_m or \
            float(np.linalg.norm(pos - self.path.xy[proj.index])) > self.cfg.route_dev_m + 3.0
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
                f"Agent collided against object with type=static.offroad and id=0 at {self._where(pos)}")
        self.offroad = off
        if ego.crashed and not self.crashed:
            self.crashed = True
            other = next((v for v in road.vehicles if v is not ego and v.crashed), None)
            oid = road.vehicles.index(other) if other is not None else 0   # deterministic
            self.infractions[COLLISIONS_VEHICLE].append(
                f"Agent collided against object with type=vehicle.highway_env and id={oid} "
                f"at {self._where(pos)}")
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


# ----------------------------------------------------------------------------------------------
# the world

def control_to_action(control, cfg: SimConfig) -> np.ndarray:
    """(throttle, steer, brake) -> highway-env ContinuousAction in [-1, 1]^2 (see module doc)."""
    throttle, steer, brake = (float(v) for v in control[:3])
    throttle, brake = float(np.clip(throttle, 0, 1)), float(np.clip(brake, 0, 1))
    steer = float(np.clip(steer, -1, 1))
    a_lim = max(cfg.max_accel, cfg.max_brake)
    accel = throttle * cfg.max_accel - brake * cfg.max_brake
    return np.array([accel / a_lim, steer], dtype=np.float64)


class SimWorld:
    """One reusable simulator: ``reset(route)`` -> Observation, ``step(control)`` ->
    Observation; ``done``, ``monitor`` and ``result()`` report the route."""

    def __init__(self, cfg: SimConfig | None = None) -> None:
        self.cfg = cfg or SimConfig()
        a_lim = max(self.cfg.max_accel, self.cfg.max_brake)
        self.env = RouteEnv(config={
            "sim": self.cfg,
            "simulation_frequency": self.cfg.simulation_frequency,
            "policy_frequency": self.cfg.policy_frequency,
            "action": {"type": "ContinuousAction", "acceleration_range": (-a_lim, a_lim),
                       "steering_range": (-self.cfg.max_steer_rad, self.cfg.max_steer_rad),
                       "speed_range": (0.0, self.cfg.max_speed), "longitudinal": True,
                       "lateral": True, "clip": True},
        })
        self.main_view = render.View(self.cfg.main_size, self.cfg.main_range_m,
                                     self.cfg.view_center_ahead_m)
        self.focus_view = render.View(self.cfg.focus_size, self.cfg.focus_range_m,
                                      self.cfg.view_center_ahead_m)
        self.route: Optional[Route] = None
        self.monitor: Optional[InfractionMonitor] = None
        self.t = 0.0
        self.steps = 0
        # id(vehicle) -> (vehicle, its corners at the last sim.trail_steps policy steps, oldest first)
        self._trail: dict[int, tuple[Vehicle, deque]] = {}
        self.draw_views = True      # False: observations carry no images (front_rgb None)

    # -- episode
    def reset(self, route: Route) -> Observation:
        self.route = route
        self.env.configure({"route": route})
        self.env.reset(seed=int(route.seed))
        self.path = self.env.path
        self.plan = self.path.global_plan(self.cfg.plan_spacing_m, self.cfg.plan_ring_points)
        self.planner = RoutePlanner(self.plan, self.cfg.planner_min_distance,
                                    self.cfg.planner_max_distance)
        self.monitor = InfractionMonitor(self.path, self.cfg)
        self.t = 0.0
        self.steps = 0
        self._wall0 = time.perf_counter()
        self._trail = {}
        self.monitor.update(self.ego, self.env.road, self.t)
        return self.observe()

    @property
    def ego(self) -> Vehicle:
        return self.env.vehicle

    @property
    def done(self) -> bool:
        return bool(self.monitor is not None and self.monitor.done)

    def step(self, control) -> Observation:
        if self.monitor is None:
            raise RuntimeError("SimWorld.step before reset")
        if self.cfg.trail_steps:
            self._remember()
        self.env.step(control_to_action(control, self.cfg))
        self.t += self.cfg.dt
        self.steps += 1
        self.monitor.update(self.ego, self.env.road, self.t)
        return self.observe()

    def _remember(self) -> None:
        """Before a step: add the other vehicles' boxes to their trails (vehicles gone are
        forgotten; one seen for the first time has no trail yet)."""
        trail = {}
        for v in self._drawn_vehicles():
            if v is self.ego:
                continue
            old = self._trail.get(id(v))
            past = old[1] if old is not None and old[0] is v else deque(maxlen=self.cfg.trail_steps)
            past.append(render.vehicle_corners(v.position, v.heading, v.LENGTH, v.WIDTH))
            trail[id(v)] = (v, past)
        self._trail = trail

    def _drawn_vehicles(self) -> list[Vehicle]:
        ego = self.ego
        return [v for v in self.env.road.vehicles if (v is not ego or self.cfg.draw_ego)
                and np.linalg.norm(v.position - ego.position) <= 90]

    def views(self) -> tuple[np.ndarray, np.ndarray]:
        """(main, focus) views of this step. With ``sim.trail_s`` the other vehicles' trails
        are drawn first (the previous steps' boxes), then every vehicle's box on top."""
        ego = self.ego
        boxes = [(c, render.TRAIL) for _v, past in self._trail.values() for c in past]
        for v in self._drawn_vehicles():
            color = render.EGO if v is ego else render.OTHER
            if v.crashed:
                color = render.CRASHED
            boxes.append((render.vehicle_corners(v.position, v.heading, v.LENGTH, v.WIDTH), color))
        main = self.main_view.render(render.get_raster(self.route.map_name, self.main_view.ppm),
                                     ego.position, ego.heading, boxes)
        focus = self.focus_view.render(render.get_raster(self.route.map_name, self.focus_view.ppm),
                                       ego.position, ego.heading, boxes)
        return main, focus

    def observe(self) -> Observation:
        ego = self.ego
        main, focus = self.views() if self.draw_views else (None, None)
        ne = world_to_ne(ego.position)
        target, command = self.planner.run_step(ne)
        return Observation(
            front_rgb=main, focus_rgb=focus, speed=float(ego.speed),
            position=(float(ne[0]), float(ne[1])), compass=heading_to_compass(ego.heading),
            timestamp=float(self.t), command=int(command),
            target_point=(float(target[0]), float(target[1])),
            privileged=Privileged(self.env, self.env.road, ego, self.path, self.monitor.hint,
                                  self.env.road_map))

    def result(self) -> "EpisodeResult":
        m = self.monitor
        return EpisodeResult(
            route_id=self.route.route_id, index=self.route.index, scenario=self.route.scenario,
            infractions={k: list(v) for k, v in m.infractions.items()},
            route_completion=m.route_completion, route_length=float(self.path.length),
            duration_game=float(self.t), duration_system=float(time.perf_counter() - self._wall0),
            outside_lanes_percent=m.outside_percent, completed=m.completed, crashed=m.crashed,
            steps=self.steps)

    def close(self) -> None:
        self.env.close()


@dataclass
class EpisodeResult:
    """One route's outcome; ``to_record()`` gives the leaderboard-style record."""

    route_id: str
    index: int
    scenario: str
    infractions: dict[str, list[str]]
    route_completion: float
    route_length: float
    duration_game: float
    duration_system: float
    outside_lanes_percent: float
    completed: bool
    crashed: bool
    steps: int
    frames: list = field(default_factory=list, repr=False)   # [(front, focus)] if recorded
    controls: list = field(default_factory=list, repr=False)  # [(throttle, steer, brake)]

    @property
    def arrived_clean(self) -> bool:
        return self.completed and not self.infractions[COLLISIONS_VEHICLE]

    def record_kwargs(self) -> dict:
        return dict(route_id=self.route_id, index=self.index, infractions=self.infractions,
                    route_completion=self.route_completion, route_length=self.route_length,
                    duration_game=self.duration_game, duration_system=self.duration_system,
                    outside_lanes_percent=self.outside_lanes_percent)

    def to_record(self) -> dict:
        from efficientfuser.eval.records import make_record
        kw = self.record_kwargs()
        infractions = dict(kw.pop("infractions"))
        infractions[OUTSIDE_ROUTE_LANES] = []   # make_record writes it from the percentage
        return make_record(infractions=infractions, **kw)


def run_episode(route: Route, driver, sim_cfg: SimConfig | None = None, record_frames: bool = False,
                on_step: Optional[Callable] = None, world: Optional[SimWorld] = None,
                views: Optional[bool] = None) -> EpisodeResult:
    """Drive ``route`` with ``driver`` (``reset()``, ``set_route(plan)``, ``step(obs) ->
    (throttle, steer, brake)``) until the route ends. ``on_step(obs, control, world)`` is
    called after each control; pass ``world`` to reuse one simulator across routes. ``views``:
    draw the images (default: unless the driver's ``uses_views`` is False and no frames are
    recorded); the episode is the same either way."""
    own = world is None
    world = world or SimWorld(sim_cfg)
    if views is None:
        views = record_frames or getattr(driver, "uses_views", True)
    world.draw_views = bool(views)
    try:
        obs = world.reset(route)
        driver.reset()
        driver.set_route(list(world.plan))
        frames, controls = [], []
        while not world.done:
            control = tuple(float(v) for v in driver.step(obs))[:3]
            if record_frames:
                frames.append((obs.front_rgb, obs.focus_rgb))
            controls.append(control)
            if on_step is not None:
                on_step(obs, control, world)
            obs = world.step(control)
        result = world.result()
        result.frames, result.controls = frames, controls
        return result
    finally:
        world.draw_views = True
        if own:
            world.close()
