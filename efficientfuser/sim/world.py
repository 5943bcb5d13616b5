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

The world: ``SimWorld`` (one reusable simulator: ``reset(route)``, ``step(control)``, the views,
the route's score from ``sim.monitor.InfractionMonitor``), ``Observation`` (what a driver is
given each step), and :func:`run_episode`, the one episode loop.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from efficientfuser.config import AgentConfig, Config, SimConfig
from efficientfuser.control.planner import RoutePlanner
from efficientfuser.eval.records import OUTSIDE_ROUTE_LANES, make_record
from efficientfuser.rig import Rig, camera_rig
from efficientfuser.sim import camera, topdown
from efficientfuser.sim.lights import Signals
from efficientfuser.sim.maps import RoadMap
from efficientfuser.sim.monitor import InfractionMonitor
from efficientfuser.sim.routes import RoutePath, heading_to_compass, world_to_ne
from efficientfuser.sim.suites import Route
from efficientfuser.sim.traffic import RouteEnv


@dataclass
class Privileged:
    """Ground truth for the expert only: the road (network + vehicles), the ego and the planned
    route."""

    road: Any
    ego: Vehicle
    path: RoutePath
    road_map: RoadMap
    signals: Optional[Signals] = None


@dataclass
class Observation:
    front_rgb: Optional[np.ndarray]  # (H, W, 3) uint8, front camera or main view (None: not drawn)
    focus_rgb: Optional[np.ndarray]  # (h, w, 3) uint8, narrow camera or zoomed view (None:
    # none, the policy cuts the focus view from the front)
    speed: float  # m/s
    position: tuple[float, float]  # (north, east) m, GPS-like
    compass: float  # rad, clockwise from north
    timestamp: float  # s since the route started
    command: int  # RoadOption of the current target (1..4)
    target_point: tuple[float, float]  # (north, east) m of the current plan target
    privileged: Optional[Privileged] = field(default=None, repr=False)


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
    Observation; ``done``, ``monitor`` and ``result()`` report the route. ``agent``: the route
    planner's distances that pick each observation's target point (the agent's, so that the
    collected data's targets are the ones the agent will pick when it drives). ``rig``: the
    cameras drawn when ``sim.views`` is "camera" (``efficientfuser.rig.camera_rig`` of the
    recipe; default: that of the defaults with this ``sim`` and ``agent``)."""

    def __init__(
        self, cfg: SimConfig | None = None, agent: AgentConfig | None = None, rig: Optional[Rig] = None
    ) -> None:
        self.cfg = cfg or SimConfig()
        self.agent = agent or AgentConfig()
        a_lim = max(self.cfg.max_accel, self.cfg.max_brake)
        self.env = RouteEnv(
            config={
                "sim": self.cfg,
                "simulation_frequency": self.cfg.simulation_frequency,
                "policy_frequency": self.cfg.policy_frequency,
                "action": {
                    "type": "ContinuousAction",
                    "acceleration_range": (-a_lim, a_lim),
                    "steering_range": (-self.cfg.max_steer_rad, self.cfg.max_steer_rad),
                    "speed_range": (0.0, self.cfg.max_speed),
                    "longitudinal": True,
                    "lateral": True,
                    "clip": True,
                },
            }
        )
        self.rig = rig
        if self.cfg.views == "camera":
            if rig is None:
                self.rig = camera_rig(Config(sim=self.cfg, agent=self.agent))
            self.cameras = [camera.CameraView(spec, self.cfg.camera) for spec in self.rig.cameras]
        else:
            self.main_view = topdown.View(self.cfg.main_size, self.cfg.main_range_m, self.cfg.view_center_ahead_m)
            self.focus_view = topdown.View(self.cfg.focus_size, self.cfg.focus_range_m, self.cfg.view_center_ahead_m)
        self.route: Optional[Route] = None
        self.monitor: Optional[InfractionMonitor] = None
        self.t = 0.0
        self.steps = 0
        # id(vehicle) -> (vehicle, its corners at the last sim.trail_steps policy steps, oldest first)
        self._trail: dict[int, tuple[Vehicle, deque]] = {}
        self.draw_views = True  # False: observations carry no images (front_rgb None)

    # -- episode
    def reset(self, route: Route) -> Observation:
        self.route = route
        self.env.configure({"route": route})
        self.env.reset(seed=int(route.seed))
        self.path = self.env.path
        self.plan = self.path.global_plan(self.cfg.plan_spacing_m, self.cfg.plan_ring_points)
        self.planner = RoutePlanner(self.agent.planner_min_distance, self.agent.planner_max_distance)
        self.planner.set_route(self.plan)
        self.monitor = InfractionMonitor(self.path, self.cfg, self.env.signals)
        self.t = 0.0
        self.steps = 0
        self._wall0 = time.perf_counter()
        self._trail = {}
        self._scenery = camera.scenery_boxes(self.env.road_map.scenery) if self.cfg.views == "camera" else []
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
        if self.cfg.trail_steps and self.cfg.views == "topdown":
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
            past.append(topdown.vehicle_corners(v.position, v.heading, v.LENGTH, v.WIDTH))
            trail[id(v)] = (v, past)
        self._trail = trail

    def _drawn_vehicles(self) -> list[Vehicle]:
        ego = self.ego
        return [
            v
            for v in self.env.road.vehicles
            if (v is not ego or self.cfg.draw_ego) and np.linalg.norm(v.position - ego.position) <= 90
        ]

    def views(self) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """(main, focus) images of this step: the rig's front and focus cameras (focus None
        without a focus camera), or the two top-down views."""
        if self.cfg.views == "camera":
            return self._camera_views()
        return self._topdown_views()

    def _camera_views(self) -> tuple[np.ndarray, Optional[np.ndarray]]:
        ego, p = self.ego, self.cfg.camera
        boxes = [camera.vehicle_box(v, p) for v in self.env.road.vehicles if v is not ego]
        signals = self.env.signals
        for stop in signals.stop_lines:
            boxes += camera.light_boxes(stop, signals.state(stop, self.t), self.cfg.lights)
        boxes += self._scenery
        pyramid = camera.get_pyramid(self.route.map_name, p.ground_ppm, p.ground_levels)
        images = [view.render(pyramid, ego.position, ego.heading, boxes) for view in self.cameras]
        return images[0], (images[1] if len(images) > 1 else None)

    def _topdown_views(self) -> tuple[np.ndarray, np.ndarray]:
        """With ``sim.trail_s`` the other vehicles' trails are drawn first (the previous steps'
        boxes), then every vehicle's box on top."""
        ego = self.ego
        boxes = [(c, topdown.TRAIL) for _v, past in self._trail.values() for c in past]
        for v in self._drawn_vehicles():
            color = topdown.EGO if v is ego else topdown.OTHER
            if v.crashed:
                color = topdown.CRASHED
            boxes.append((topdown.vehicle_corners(v.position, v.heading, v.LENGTH, v.WIDTH), color))
        main = self.main_view.render(
            topdown.get_raster(self.route.map_name, self.main_view.ppm), ego.position, ego.heading, boxes
        )
        focus = self.focus_view.render(
            topdown.get_raster(self.route.map_name, self.focus_view.ppm), ego.position, ego.heading, boxes
        )
        return main, focus

    def observe(self) -> Observation:
        ego = self.ego
        main, focus = self.views() if self.draw_views else (None, None)
        ne = world_to_ne(ego.position)
        target, command = self.planner.run_step(ne)
        return Observation(
            front_rgb=main,
            focus_rgb=focus,
            speed=float(ego.speed),
            position=(float(ne[0]), float(ne[1])),
            compass=heading_to_compass(ego.heading),
            timestamp=float(self.t),
            command=int(command),
            target_point=(float(target[0]), float(target[1])),
            privileged=Privileged(self.env.road, ego, self.path, self.env.road_map, self.env.signals),
        )

    def result(self) -> EpisodeResult:
        m = self.monitor
        return EpisodeResult(
            route_id=self.route.route_id,
            index=self.route.index,
            scenario=self.route.scenario,
            infractions={k: list(v) for k, v in m.infractions.items()},
            route_completion=m.route_completion,
            route_length=float(self.path.length),
            duration_game=float(self.t),
            duration_system=float(time.perf_counter() - self._wall0),
            outside_lanes_percent=m.outside_percent,
            completed=m.completed,
            crashed=m.crashed,
            steps=self.steps,
        )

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
    frames: list = field(default_factory=list, repr=False)  # [(front, focus)] if recorded
    controls: list = field(default_factory=list, repr=False)  # [(throttle, steer, brake)]

    def record_kwargs(self) -> dict:
        return dict(
            route_id=self.route_id,
            index=self.index,
            infractions=self.infractions,
            route_completion=self.route_completion,
            route_length=self.route_length,
            duration_game=self.duration_game,
            duration_system=self.duration_system,
            outside_lanes_percent=self.outside_lanes_percent,
        )

    def to_record(self) -> dict:
        kw = self.record_kwargs()
        infractions = dict(kw.pop("infractions"))
        infractions[OUTSIDE_ROUTE_LANES] = []  # make_record writes it from the percentage
        return make_record(infractions=infractions, **kw)


RUN_ON_CONTROL = (0.0, 0.0, 0.0)  # past the route's end: coast straight on


def run_episode(
    route: Route,
    driver,
    sim_cfg: SimConfig | None = None,
    record_frames: bool = False,
    on_step: Optional[Callable] = None,
    world: Optional[SimWorld] = None,
    views: Optional[bool] = None,
    run_on: int = 0,
) -> EpisodeResult:
    """Drive ``route`` with ``driver`` (``reset()``, ``set_route(plan)``, ``step(obs) ->
    (throttle, steer, brake)``) until the route ends: the one episode loop of evaluation and
    data collection. ``on_step(obs, control, world)`` is called after each control, before the
    world steps (the recorders of ``sim.collect`` write there); pass ``world`` to reuse one
    simulator across routes. ``views``: draw the images (default: unless the driver's
    ``uses_views`` is False, as the expert's and the baselines' are, and no frames are
    recorded); the episode is the same either way. ``run_on``: after a completed route, up to
    this many more steps coasting on with :data:`RUN_ON_CONTROL` (stopped by a crash), each
    also passed to ``on_step`` (``world.done`` is then True); the result does not count them."""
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
        for _ in range(run_on if world.monitor.completed else 0):
            if world.ego.crashed:
                break
            if on_step is not None:
                on_step(obs, RUN_ON_CONTROL, world)
            obs = world.step(RUN_ON_CONTROL)
        return result
    finally:
        world.draw_views = True
        if own:
            world.close()
