"""The traffic world behind the embedded simulator: highway-env's road, vehicles and env.

``RouteEnv`` is a highway-env environment on one of ``maps``' layouts with the ego on a planned
route and IDM traffic that appears on the entry lanes around it (``Route.traffic``: the initial
count, the spawn rate, a timed challenger at the ego's first junction), stops at the red lights
of the signalised junctions (``sim.lights``) and leaves at the exits.
``TrafficRoad`` is highway-env's regulated road (the lower-priority car of a predicted conflict
stops) with its costly parts computed once per check; ``EgoVehicle`` is the driven car,
``TrafficVehicle`` the others. ``sim.world.SimWorld`` drives it and keeps the score.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import ObservationType
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from efficientfuser.config import SimConfig
from efficientfuser.sim.lights import GREEN, Signals
from efficientfuser.sim.maps import RoadMap
from efficientfuser.sim.suites import Route, get_suite
from efficientfuser.sim.towns import get_map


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
                if getattr(a, "light_stop", False) or getattr(b, "light_stop", False):
                    continue  # it stops at its red light: no conflict
                for v in (a, b):
                    if id(v) not in preds:
                        preds[id(v)] = v.predict_trajectory_constant_speed(times)
                if self._conflict(a, b, preds[id(a)], preds[id(b)]):
                    loser = self.respect_priorities(a, b)
                    if self._inside(loser):  # yield before a junction, never inside it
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
        pos = np.array([v.position for v in vehicles], dtype=float)  # (n, 2)
        half = np.array([v.diagonal / 2 for v in vehicles])  # (n,)
        reach = half[:, None] + half[None, :] + np.array([v.speed * dt for v in vehicles])[:, None]
        dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)  # (n, n)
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
            if utils.rotated_rectangles_intersect(
                (p1, 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, h1), (p2, 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, h2)
            ):
                return True
        return False


class TrafficVehicle(IDMVehicle):
    """Other cars: IDM on their planned lanes, no lane changes (every road has one lane). On a
    signalised approach whose light is yellow or red they stop at the line (IDM behind a car
    standing ``sim.lights.traffic_jam_m`` past it) when they can within
    ``sim.lights.traffic_stop_decel``, else they drive through; ``light_stop`` says they are
    stopping for a light."""

    DISTANCE_WANTED = 6.0
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -4.0

    def __init__(
        self,
        road,
        position,
        heading=0,
        speed=0,
        target_lane_index=None,
        target_speed=None,
        route=None,
        enable_lane_change=False,
        timer=None,
    ):
        super().__init__(
            road,
            position,
            heading,
            speed,
            target_lane_index,
            target_speed,
            route,
            enable_lane_change=False,
            timer=timer,
        )
        self.light_stop = False

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        accel = super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)
        if ego_vehicle is self:
            stop = self._light_stop_gap()
            self.light_stop = stop is not None
            if stop is not None:
                accel = min(accel, self._idm_to_standstill(stop))
        return accel

    def _light_stop_gap(self) -> Optional[float]:
        """Metres from the nose to the stop line this car must stop at now, or None."""
        signals = getattr(self.road, "signals", None)
        if signals is None or self.lane_index is None:
            return None
        stop = signals.stop_ahead(self.lane_index)
        if stop is None or signals.state(stop, self.road.time) == GREEN:
            return None
        gap = self.lane.length - self.lane.local_coordinates(self.position)[0] - self.LENGTH / 2
        v = max(float(self.speed), 0.0)
        if gap < 0 or v * v / (2 * signals.params.traffic_stop_decel) > gap:
            return None  # too late to stop: through on yellow (or a red just begun)
        return float(gap)

    def _idm_to_standstill(self, gap: float) -> float:
        """IDM's acceleration towards a standing obstacle ``gap`` m ahead, kept
        ``sim.lights.traffic_jam_m`` clear."""
        v = max(float(self.speed), 0.0)
        v0 = max(float(self.target_speed or 0.0), 0.1)
        s_star = (
            self.road.signals.params.traffic_jam_m
            + v * self.TIME_WANTED
            + v * v / (2 * np.sqrt(self.COMFORT_ACC_MAX * -self.COMFORT_ACC_MIN))
        )
        return float(self.COMFORT_ACC_MAX * (1 - (v / v0) ** self.DELTA - (s_star / max(gap, 0.05)) ** 2))


class _NullObservation(ObservationType):
    """highway-env's own observations are unused (views are drawn by ``render``)."""

    def space(self) -> spaces.Space:
        return spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return np.zeros(1, dtype=np.float32)


class RouteEnv(AbstractEnv):
    """A highway-env environment on one of ``maps``' layouts, with the ego on a planned route
    and IDM traffic; ``config["route"]`` (a ``Route``) and ``config["sim"]`` choose them. The
    reward is always 0 and the env never terminates by itself: ``SimWorld`` keeps the score."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "action": {"type": "ContinuousAction"},
                "simulation_frequency": 15,
                "policy_frequency": 5,
                "route": None,
                "sim": None,
            }
        )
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
        self.road = TrafficRoad(network=self.road_map.network, np_random=self.np_random, record_history=False)
        self.road.junction_of = self.road_map.junction_of
        self.signals = Signals(self.road_map, self.sim_cfg.lights, int(route.seed))
        self.road.signals, self.road.time = self.signals, 0.0
        lanes = self.path.lanes
        first = self.road_map.lane(lanes[0])
        ego = EgoVehicle(
            self.road, first.position(route.start_s, 0.0), heading=first.heading_at(route.start_s), speed=0.0
        )
        t = self.sim_cfg.traffic
        ego.MIN_SPEED, ego.MAX_SPEED = 0.0, float(self.sim_cfg.max_speed)
        ego.speed = float(min(self.np_random.uniform(*t.ego_start_speed), ego.MAX_SPEED))
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]
        traffic = route.traffic
        self._spawn_lanes = self.road_map.spawn_lanes()
        if traffic.challenger:
            self._spawn_challenger()
        tries = 0
        while sum(1 for v in self.road.vehicles if v is not ego) < traffic.initial and tries < t.initial_tries:
            tries += 1
            self._spawn_random(initial=True)

    def _route_for(self, lane_index: tuple) -> list[tuple]:
        """A random onward route from ``lane_index`` to one of the map's exits (no U-turn)."""
        nodes = self.road_map.exit_nodes
        rng = self.np_random
        start = lane_index[1]
        for _ in range(self.sim_cfg.traffic.route_tries):
            goal = nodes[int(rng.integers(len(nodes)))]
            path = self.road_map.shortest_path(start, goal)
            if len(path) < 2:
                continue
            # refuse a U-turn straight back out of the arm we came from
            if self.road_map.is_u_turn(lane_index[0], goal) and len(path) <= 3:
                continue
            return [lane_index] + [(a, b, 0) for a, b in zip(path[:-1], path[1:])]
        return [lane_index]

    def _free(self, position: np.ndarray, radius: float) -> bool:
        return all(np.linalg.norm(v.position - position) >= radius for v in self.road.vehicles)

    def _add_vehicle(self, lane_index: tuple, s: float, speed: float) -> Optional[TrafficVehicle]:
        lane = self.road_map.lane(lane_index)
        pos = lane.position(s, 0.0)
        if not self._free(pos, self.sim_cfg.traffic.free_radius_m):
            return None
        v = TrafficVehicle(
            self.road,
            pos,
            heading=lane.heading_at(s),
            speed=speed,
            target_speed=self.road_map.lane(lane_index).speed_limit,
        )
        v.route = self._route_for(lane_index)
        v.target_lane_index = lane_index
        v.randomize_behavior()
        self.road.vehicles.append(v)
        return v

    def _spawn_random(self, initial: bool) -> None:
        """One car on a random spawn lane: anywhere along it at the start of the route (but not
        right behind the ego on its own lane), else at the lane's spawn point."""
        rng = self.np_random
        lanes = self._spawn_lanes
        if not lanes:
            return
        li = lanes[int(rng.integers(len(lanes)))]
        lane = self.road_map.lane(li)
        if initial:
            s = float(rng.uniform(0.0, max(lane.length - self.sim_cfg.traffic.initial_end_m, 1.0)))
        else:
            s = self._spawn_s(li)
        self._spawn_at(li, s, initial)

    def _spawn_s(self, li: tuple) -> float:
        """Where a car appears on spawn lane ``li``: at the start of a spur (an entry node), a
        little way along a road between junctions."""
        t = self.sim_cfg.traffic
        lane = self.road_map.lane(li)
        return (
            0.0 if li[0] in self.road_map.entry_nodes else float(min(lane.length * t.spawn_along, t.spawn_along_max_m))
        )

    def _spawn_at(self, li: tuple, s: float, initial: bool) -> None:
        """The one spawn rule: a car at ``s`` on ``li`` when that is far enough from the ego (the
        route's first cars may be nearer) and inside the traffic radius, at a drawn speed."""
        t = self.sim_cfg.traffic
        ego = self.vehicle
        pos = self.road_map.lane(li).position(s, 0.0)
        d = float(np.linalg.norm(pos - ego.position))
        min_d = t.initial_min_distance_m if initial else t.spawn_min_distance_m
        if d < min_d or d > self.sim_cfg.spawn_radius_m:
            return
        if initial and li == self.path.lanes[0] and s < self.route.start_s:  # nobody right behind the ego
            return
        self._add_vehicle(li, s, float(self.np_random.uniform(*t.speed)))

    def _spawn_challenger(self) -> None:
        """One car on another arm of the ego's first junction, timed to arrive with the ego;
        for an ego starting where the map names a challenger lane (the merge's ramp), a car on
        that lane near the merge point instead."""
        rng = self.np_random
        t = self.sim_cfg.traffic
        ego = self.vehicle
        lanes = self.path.lanes
        jpos = next((i for i, li in enumerate(lanes) if li[:2] in self.road_map.junction_of), None)
        if jpos is None:
            li = self.road_map.challenger_lane.get(lanes[0][0])
            if li is not None:
                lane = self.road_map.lane(li)
                d_ego = self.path.s[self.path.index_at(1e9)] - t.merge_point_before_end_m
                s = lane.length - float(d_ego) * rng.uniform(*t.merge_challenger_timing)
                self._add_vehicle(li, float(np.clip(s, 0.0, lane.length - 5)), t.merge_challenger_speed)
            return
        entry_lane = lanes[jpos - 1]
        d_ego = self.road_map.lane(entry_lane).length - (self.route.start_s if jpos == 1 else 0.0)
        junction = self.road_map.junction_of[lanes[jpos][:2]]
        entries = self.road_map.entries_of[junction]
        arms = [li for li in self._spawn_lanes if li[1] in entries and li[1] != entry_lane[1]]
        if not arms:
            return
        li = arms[int(rng.integers(len(arms)))]
        lane = self.road_map.lane(li)
        speed = float(rng.uniform(*t.challenger_speed))
        t_ego = d_ego / max(ego.speed + t.challenger_ego_speed_margin, t.challenger_ego_speed_min)
        s = lane.length - speed * t_ego * rng.uniform(*t.challenger_timing)
        self._add_vehicle(li, float(np.clip(s, 0.0, lane.length - 3.0)), speed)

    def step(self, action):
        self.road.time = float(self.time)  # the lights' clock during this step
        out = super().step(action)
        self.road.time = float(self.time)
        self._manage_traffic()
        return out

    def _manage_traffic(self) -> None:
        """Take away the cars that are far, at a route's end, stuck in a gridlock (standing, but
        not at a red light) or crashed into each other; then new cars at each spawn lane's spawn
        point, ``Route.traffic.rate`` a second per lane on average, up to ``sim.max_vehicles``."""
        t = self.sim_cfg.traffic
        ego = self.vehicle
        keep = []
        for v in self.road.vehicles:
            if v is ego:
                keep.append(v)
                continue
            lane = v.lane
            far = np.linalg.norm(v.position - ego.position) > self.sim_cfg.spawn_radius_m + t.leave_beyond_m
            at_end = (
                v.lane_index[1] in self.road_map.exit_nodes
                and lane.local_coordinates(v.position)[0] > lane.length - t.leave_at_end_m
            )
            dt = 1.0 / self.config["policy_frequency"]
            slow = v.speed < t.stopped_speed and not getattr(v, "light_stop", False)  # not waiting for green
            v.stopped_for = getattr(v, "stopped_for", 0.0) + dt if slow else 0.0
            v.crashed_for = getattr(v, "crashed_for", 0.0) + dt if v.crashed else 0.0
            stuck = v.stopped_for > t.stuck_s or v.crashed_for > t.crashed_s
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
                self._spawn_at(li, self._spawn_s(li), initial=False)
