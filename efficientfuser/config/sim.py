"""The embedded simulator's section (``sim``): stepping, views, control mapping, the plan, the
episode rules and the traffic. Saved in ``config.yaml`` with the rest, so a checkpoint drives
in the simulator it was trained in; the route planner's distances are the agent's
(``agent.planner_min_distance`` / ``planner_max_distance``), one pair for the CARLA agent and the
simulator alike."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

from efficientfuser.config.validation import ConfigSection, _check


def _sim_check(ok: bool, name: str, message: str) -> None:
    _check(ok, "sim", name, message)


@dataclass
class ExpertParams(ConfigSection):
    """The simulator's privileged expert (``sim.expert``; ``sim.drivers.Expert`` says what it
    does with each). Speeds m/s, distances m, accelerations m/s^2, times s."""

    _section: ClassVar[str] = "sim.expert"
    cruise_speed: float = 8.0
    lookahead_m: float = 2.5  # pure pursuit's look-ahead: lookahead_m + lookahead_s x speed,
    lookahead_s: float = 0.6  # clipped to [lookahead_min_m, lookahead_max_m]
    lookahead_min_m: float = 4.0
    lookahead_max_m: float = 9.0
    curve_lookahead_m: float = 35.0  # the curvature ahead that caps the speed, this far
    lat_accel: float = 2.2  # m/s^2 allowed in curves
    comfort_brake: float = 2.5  # m/s^2 used to plan slowing for curves / stops
    go_accel: float = 2.0  # m/s^2 of the predicted "go" profile
    horizon: float = 5.0  # s of prediction
    pred_dt: float = 0.25
    margin_long: float = 1.5  # m added around cars in the conflict test
    margin_lat: float = 0.6
    stop_buffer: float = 2.0  # m kept between the ego's nose and a conflict
    follow_gap: float = 4.0  # IDM jam distance (m)
    follow_time: float = 1.2  # IDM time headway (s)
    consider_radius: float = 70.0  # m: vehicles farther away are ignored
    time_buffer: float = 1.0  # s: a crossing car within this time of the ego conflicts
    other_accel: float = 2.0  # m/s^2: others are also predicted speeding up at this ...
    other_slow: float = 8.5  # ... when slower than this (m/s)
    speed_gain: float = 1.5  # 1/s: acceleration per m/s below the target speed
    on_route_lateral: float = 2.3  # m and ...
    on_route_heading_deg: float = 50.0  # ... deg from the route: a car on the route (a leader
    # or a follower, not a crossing car)
    idm_accel: float = 3.0  # IDM's maximum acceleration a ...
    idm_decel: float = 4.0  # ... and comfortable deceleration b (m/s^2)
    idm_min_gap: float = 0.1  # m: the gap IDM divides by is at least this ...
    idm_min_speed: float = 0.5  # ... and the desired speed (m/s)
    junction_stop_m: float = 1.0  # m before a junction's entry where a yielding ego stops
    stop_room_min: float = 0.3  # m: with less room than this to the stop, no stop is planned
    brake_reserve: float = 0.95  # a stop may need up to this share of sim.max_brake
    stop_slack_m: float = 0.5  # m short of the stop the approach speed plans for
    approach_gain: float = 2.0  # 1/s: acceleration per m/s over the approach speed
    creep_room_m: float = 3.0  # m: closer to the stop than this, no acceleration
    hard_brake_margin: float = 1.1  # a stop needing more than comfort_brake brakes this much more
    arrive_m: float = 1.0  # m before the route's end: no more acceleration
    hold_speed: float = 0.2  # m/s: slower than this while slowing, brake at least ...
    hold_brake: float = 0.5  # ... this much (stand still)
    light_stop_m: float = 1.0  # m: it stops its nose this far before a red light's line,
    light_lookahead_m: float = 60.0  # m: looking this far ahead for the next line,
    yellow_brake: float = 3.0  # m/s^2: and stops for a yellow that needs at most this
    stop_line_clear_m: float = 1.0  # m: yielding astride a stop line, it plans to stop with its
    # tail this far over (it stops up to stop_slack_m short)

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            _check(getattr(self, f.name) >= 0, self._section, f.name, f"must be >= 0, got {getattr(self, f.name)}")
        _check(
            self.pred_dt > 0 and self.horizon >= self.pred_dt,
            self._section,
            "pred_dt",
            f"must be > 0 and at most sim.expert.horizon, got {self.pred_dt}",
        )


@dataclass
class TrafficParams(ConfigSection):
    """The simulator's other cars (``sim.traffic``): where and how they appear, how they are
    timed against the ego, when they go. Speeds m/s, distances m, times s; (low, high) pairs
    are drawn uniformly."""

    _section: ClassVar[str] = "sim.traffic"
    ego_start_speed: tuple[float, float] = (3.0, 6.0)  # the ego's speed when the route starts
    speed: tuple[float, float] = (6.0, 9.0)  # a new car's speed
    initial_min_distance_m: float = 25.0  # the route's first cars appear at least this far from
    spawn_min_distance_m: float = 60.0  # the ego, later ones this far (out of view)
    initial_end_m: float = 8.0  # a first car's place: anywhere on its lane but the last metres
    initial_tries: int = 60  # draws to place the route's first cars
    spawn_along: float = 0.3  # a later car appears this fraction along a road between
    spawn_along_max_m: float = 20.0  # junctions, at most this far (a spur's: at its start)
    free_radius_m: float = 12.0  # no car appears closer than this to another
    route_tries: int = 8  # draws of an exit for a new car's route
    challenger_speed: tuple[float, float] = (7.0, 9.0)  # the car timed to meet the ego at its
    challenger_timing: tuple[float, float] = (0.6, 1.3)  # first junction, placed this share of
    # its travel time from the ego's arrival ...
    challenger_ego_speed_margin: float = 2.0  # ... reckoned at the ego's speed plus this,
    challenger_ego_speed_min: float = 4.0  # and at least this
    merge_challenger_speed: float = 8.0  # on the merge's main road, for an ego on the ramp,
    merge_challenger_timing: tuple[float, float] = (0.7, 1.2)  # placed so against the ego's
    merge_point_before_end_m: float = 80.0  # distance to the merge point, this far before
    # the route's end
    leave_beyond_m: float = 20.0  # a car farther than sim.spawn_radius_m + this is taken away,
    leave_at_end_m: float = 6.0  # ... and one within this of an exit's end,
    stopped_speed: float = 1.0  # ... and one slower than this for stuck_s (a gridlock of
    stuck_s: float = 10.0  # IDM traffic),
    crashed_s: float = 3.0  # ... and one crashed into another for this long

    def validate(self) -> None:
        s = self._section
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            _check(all(v >= 0 for v in values), s, f.name, f"must be >= 0, got {value}")
            if isinstance(value, tuple):
                _check(value[0] <= value[1], s, f.name, f"must be (low, high), got {list(value)}")
        for name in ("initial_tries", "route_tries"):
            _check(getattr(self, name) >= 1, s, name, f"must be >= 1, got {getattr(self, name)}")


@dataclass
class LightParams(ConfigSection):
    """The traffic lights of the signalised junctions (``sim.lights``). Each junction's two
    phase groups (the north-south and the east-west approaches) take turns: green, yellow,
    then all red; the green times and the all-red are drawn per junction and route seed from
    these (low, high) ranges, and the cycle starts at a drawn offset. Times s, distances m,
    decelerations m/s^2."""

    _section: ClassVar[str] = "sim.lights"
    green_s: tuple[float, float] = (7.0, 11.0)
    yellow_s: float = 3.0  # CARLA's default yellow
    all_red_s: tuple[float, float] = (1.0, 2.0)
    traffic_stop_decel: float = 5.0  # the other cars stop for yellow or red if they can
    # within this deceleration, else drive through
    traffic_jam_m: float = 1.0  # ... their nose this far before the stop line
    red_light_radius_m: float = 15.0  # a red light is run only within this of its stop line
    head_size_m: float = 1.0  # the lit head (sim.maps places its pole): width and
    head_height_m: float = 4.5  # height, and its centre this high

    def validate(self) -> None:
        s = self._section
        for name in ("green_s", "all_red_s"):
            lo, hi = getattr(self, name)
            _check(0 <= lo <= hi, s, name, f"must be (low, high) with 0 <= low <= high, got {[lo, hi]}")
        _check(self.green_s[0] > 0, s, "green_s", "the green time must be > 0")
        for name in ("yellow_s", "traffic_jam_m", "red_light_radius_m"):
            _check(getattr(self, name) >= 0, s, name, f"must be >= 0, got {getattr(self, name)}")
        for name in ("traffic_stop_decel", "head_size_m", "head_height_m"):
            _check(getattr(self, name) > 0, s, name, f"must be > 0, got {getattr(self, name)}")


@dataclass
class CameraParams(ConfigSection):
    """How the simulator draws the rig's cameras (``sim.camera``; ``sim.camera`` module): the
    ground raster, the far fog, what is drawn how far. Distances m."""

    _section: ClassVar[str] = "sim.camera"
    ground_ppm: float = 8.0  # the finest ground raster, pixels per metre; coarser
    ground_levels: int = 7  # ... halvings of it for pixels that cover more ground
    max_range_m: float = 150.0  # ground beyond this, and every object, is not drawn
    fog_m: float = 90.0  # colours fade to the haze over this distance (1/e)
    car_height_m: float = 1.5
    near_m: float = 0.2  # faces nearer the camera than this are clipped

    def validate(self) -> None:
        s = self._section
        for name in ("ground_ppm", "max_range_m", "fog_m", "car_height_m", "near_m"):
            _check(getattr(self, name) > 0, s, name, f"must be > 0, got {getattr(self, name)}")
        _check(1 <= self.ground_levels <= 12, s, "ground_levels", f"must be in [1, 12], got {self.ground_levels}")


VIEWS = ("camera", "topdown")
TOPDOWN_FIELDS = (
    "main_size",
    "main_range_m",
    "focus_size",
    "focus_range_m",
    "view_center_ahead_m",
    "draw_ego",
    "trail_s",
)


@dataclass
class SimConfig(ConfigSection):
    """All times in seconds, distances in metres, speeds in m/s, accelerations in m/s^2."""

    _section: ClassVar[str] = "sim"

    # --- stepping
    policy_frequency: int = 5  # Hz: one observation/control per 1/policy_frequency s
    simulation_frequency: int = 15  # Hz: highway-env integration steps
    # --- what the driver sees: "camera" renders the rig of efficientfuser.rig (the cameras the
    # CARLA agent asks for: agent.camera_*, data.camera_size, agent.focus_camera / focus_fov,
    # model.focus_size) with sim.camera; "topdown" draws two ego-up maps with the fields below
    views: str = "camera"
    camera: CameraParams = field(default_factory=CameraParams)
    # --- top-down views (H, W) in pixels; "range" = metres covered by the view's height
    main_size: tuple[int, int] = (128, 128)
    main_range_m: float = 64.0
    focus_size: tuple[int, int] = (128, 128)
    focus_range_m: float = 32.0
    view_center_ahead_m: float = 16.0  # both views are centred this far ahead of the ego
    draw_ego: bool = True
    trail_s: float = 0.0  # other vehicles are also drawn, in a darker colour, where
    # they were at each policy step of the last trail_s: one
    # frame shows which cars move (Roach's BEV, TCP's expert
    # input, draws past time steps too); 0: off
    # --- control mapping (CARLA throttle/steer/brake -> highway-env acceleration/steering)
    max_accel: float = 4.0  # throttle 1 -> +max_accel
    max_brake: float = 6.0  # brake 1 -> -max_brake
    max_steer_rad: float = 0.785398  # steer 1 -> front-wheel angle (pi/4), positive = right
    max_speed: float = 15.0  # the ego's speed is clipped to [0, max_speed]
    # --- route plan given to the driver (like the leaderboard's global plan)
    plan_spacing_m: float = 50.0  # dense route downsampled to this, keeping command changes
    plan_ring_points: bool = True  # and a point at every arm of a roundabout's ring, as
    # CARLA's roundabouts (a junction at each arm) give one
    # --- episode rules (leaderboard-like)
    timeout_base_s: float = 15.0  # route timeout = base + length * per_m
    timeout_per_m_s: float = 0.4
    route_dev_m: float = 10.0  # farther than this from the planned lanes: route_dev
    blocked_s: float = 20.0  # slower than blocked_speed for this long ...
    blocked_speed: float = 0.5
    blocked_clear_m: float = 20.0  # ... with no vehicle within this distance ahead: blocked
    arrive_tolerance_m: float = 2.0  # completed once this close to the route's end
    stop_on_collision: bool = True  # a crashed highway-env car cannot drive on: end the route
    # --- traffic
    max_vehicles: int = 14  # other vehicles alive at once (nearest to the ego kept)
    spawn_radius_m: float = 140.0  # traffic appears/persists only within this of the ego
    expert: ExpertParams = field(default_factory=ExpertParams)
    traffic: TrafficParams = field(default_factory=TrafficParams)
    lights: LightParams = field(default_factory=LightParams)

    def validate(self) -> None:
        _sim_check(self.views in VIEWS, "views", f"must be one of {', '.join(VIEWS)}, got {self.views!r}")
        for name in ("main_size", "focus_size"):
            size = tuple(int(v) for v in getattr(self, name))
            _sim_check(len(size) == 2 and min(size) >= 16, name, f"must be [height, width] >= 16, got {list(size)}")
            setattr(self, name, size)
        _sim_check(self.policy_frequency >= 1, "policy_frequency", "must be >= 1")
        _sim_check(
            self.simulation_frequency >= self.policy_frequency
            and self.simulation_frequency % self.policy_frequency == 0,
            "simulation_frequency",
            f"must be a multiple of sim.policy_frequency={self.policy_frequency}",
        )
        for name in (
            "main_range_m",
            "focus_range_m",
            "max_accel",
            "max_brake",
            "max_steer_rad",
            "max_speed",
            "plan_spacing_m",
            "route_dev_m",
            "blocked_s",
            "blocked_clear_m",
            "spawn_radius_m",
        ):
            _sim_check(float(getattr(self, name)) > 0, name, f"must be > 0, got {getattr(self, name)}")
        _sim_check(self.max_steer_rad < 1.5, "max_steer_rad", "must be < 1.5 rad")
        _sim_check(self.timeout_base_s >= 0, "timeout_base_s", "must be >= 0")
        _sim_check(self.timeout_per_m_s >= 0, "timeout_per_m_s", "must be >= 0")
        _sim_check(
            self.timeout_base_s + self.timeout_per_m_s > 0,
            "timeout_base_s",
            "sim.timeout_base_s and sim.timeout_per_m_s cannot both be 0",
        )
        _sim_check(self.blocked_speed >= 0, "blocked_speed", "must be >= 0")
        _sim_check(self.trail_s >= 0, "trail_s", f"must be >= 0, got {self.trail_s}")
        _sim_check(self.arrive_tolerance_m >= 0, "arrive_tolerance_m", "must be >= 0")
        _sim_check(self.max_vehicles >= 0, "max_vehicles", "must be >= 0")

    @property
    def dt(self) -> float:
        """Seconds between two observations."""
        return 1.0 / self.policy_frequency

    @property
    def trail_steps(self) -> int:
        """Past policy steps drawn behind each other vehicle (``trail_s`` / ``dt``)."""
        return int(round(self.trail_s * self.policy_frequency))
