"""Fake ``carla``, ``leaderboard``, ``srunner`` and ``agents`` modules: just enough of CARLA
0.9.10.1 and leaderboard 1.0 for the EfficientFuser agent to be loaded and driven in tests.

``install(monkeypatch)`` puts them into ``sys.modules`` (undone after the test); the
``fake_leaderboard`` fixture does that and returns this package's namespace. Import the fixture
into a test module with ``from tests.fakes import fake_leaderboard  # noqa: F401``.

What is faked, and how faithfully:

* ``carla.Location/Rotation/Transform/VehicleControl`` (attributes only; ``Location.distance``).
* ``agents.navigation.local_planner.RoadOption`` with CARLA's values.
* ``leaderboard.utils.route_manipulation.downsample_route``: keeps the first point, every
  point where the RoadOption changes, lane changes, a point after more than ``sample_factor``
  metres, and the last point (the leaderboard's rule).
* ``leaderboard.autoagents.autonomous_agent``: ``Track`` and ``AutonomousAgent`` (``__init__``
  calls ``setup``; ``set_global_plan`` downsamples at 50 m; ``__call__`` reads the sensor
  interface and ``GameTime`` and clears ``manual_gear_shift``).
* ``leaderboard.autoagents.agent_wrapper.AgentWrapper.validate_sensor_configuration``: the
  checks the leaderboard makes of ``sensors()`` (types per track, unique ids, mount radius).
* ``FakeVehicle``: the ``input_data`` CARLA's sensors give for a car at a (north, east)
  position and compass heading: BGRA uint8 cameras, GNSS ``[lat, lon, alt]``, 7-value IMU,
  speedometer ``{'speed': m/s}``, each as ``(frame, data)``.
"""

from __future__ import annotations

import datetime
import math
import sys
import types
from enum import Enum
from typing import Any, Optional

import numpy as np
import pytest

GPS_SCALE = (111324.60662786, 111319.490945)  # deg -> m (lat, lon), as data.gps_scale


# ----------------------------------------------------------------------------------------------
# carla


class Location:
    def __init__(self, x: float = 0.0, y: float = 0.0, z: float = 0.0):
        self.x, self.y, self.z = float(x), float(y), float(z)

    def distance(self, other: Location) -> float:
        return math.sqrt((self.x - other.x) ** 2 + (self.y - other.y) ** 2 + (self.z - other.z) ** 2)

    def __repr__(self) -> str:
        return f"Location(x={self.x:.2f}, y={self.y:.2f}, z={self.z:.2f})"


class Rotation:
    def __init__(self, pitch: float = 0.0, yaw: float = 0.0, roll: float = 0.0):
        self.pitch, self.yaw, self.roll = float(pitch), float(yaw), float(roll)


class Transform:
    def __init__(self, location: Optional[Location] = None, rotation: Optional[Rotation] = None):
        self.location = location or Location()
        self.rotation = rotation or Rotation()


class VehicleControl:
    def __init__(
        self,
        throttle: float = 0.0,
        steer: float = 0.0,
        brake: float = 0.0,
        hand_brake: bool = False,
        reverse: bool = False,
        manual_gear_shift: bool = False,
        gear: int = 0,
    ):
        self.throttle, self.steer, self.brake = throttle, steer, brake
        self.hand_brake, self.reverse = hand_brake, reverse
        self.manual_gear_shift, self.gear = manual_gear_shift, gear


# ----------------------------------------------------------------------------------------------
# agents.navigation.local_planner


class RoadOption(Enum):
    VOID = -1
    LEFT = 1
    RIGHT = 2
    STRAIGHT = 3
    LANEFOLLOW = 4
    CHANGELANELEFT = 5
    CHANGELANERIGHT = 6


# ----------------------------------------------------------------------------------------------
# leaderboard


class Track(Enum):
    SENSORS = "SENSORS"
    MAP = "MAP"


_LANE_CHANGES = (RoadOption.CHANGELANELEFT, RoadOption.CHANGELANERIGHT)


def downsample_route(route: list, sample_factor: float) -> list[int]:
    """Indices of the route points the leaderboard keeps."""
    keep: list[int] = []
    previous = None
    travelled = 0.0
    for i, (transform, option) in enumerate(route):
        if option in _LANE_CHANGES:
            keep.append(i)
            travelled = 0.0
        elif option != previous and previous not in _LANE_CHANGES:
            keep.append(i)
            travelled = 0.0
        elif travelled > sample_factor:
            keep.append(i)
            travelled = 0.0
        elif i == len(route) - 1:
            keep.append(i)
            travelled = 0.0
        else:
            travelled += transform.location.distance(route[i - 1][0].location)
        previous = option
    return keep


class GameTime:
    """``srunner.scenariomanager.timer.GameTime``: simulation time and frame, set by tests."""

    _time = 0.0
    _frame = 0

    @classmethod
    def get_time(cls) -> float:
        return cls._time

    @classmethod
    def get_frame(cls) -> int:
        return cls._frame

    @classmethod
    def get_wallclocktime(cls) -> datetime.datetime:
        return datetime.datetime.now()

    @classmethod
    def set(cls, time: float, frame: int) -> None:
        cls._time, cls._frame = float(time), int(frame)


class SensorInterface:
    """Holds the latest ``input_data``; the real one collects it from sensor callbacks."""

    def __init__(self) -> None:
        self.data: dict = {}

    def get_data(self) -> dict:
        return self.data


class AutonomousAgent:
    """leaderboard 1.0's base class, as far as agents see it."""

    def __init__(self, path_to_conf_file: str):
        self.track = Track.SENSORS
        self._global_plan = None
        self._global_plan_world_coord = None
        self.sensor_interface = SensorInterface()
        self.setup(path_to_conf_file)
        self.wallclock_t0 = None

    def setup(self, path_to_conf_file: str) -> None:
        pass

    def sensors(self) -> list:
        return []

    def run_step(self, input_data: dict, timestamp: float) -> VehicleControl:
        return VehicleControl()

    def destroy(self) -> None:
        pass

    def __call__(self) -> VehicleControl:
        input_data = self.sensor_interface.get_data()
        timestamp = GameTime.get_time()
        if not self.wallclock_t0:
            self.wallclock_t0 = GameTime.get_wallclocktime()
        control = self.run_step(input_data, timestamp)
        control.manual_gear_shift = False
        return control

    def set_global_plan(self, global_plan_gps: list, global_plan_world_coord: list) -> None:
        ids = downsample_route(global_plan_world_coord, 50)
        self._global_plan_world_coord = [(global_plan_world_coord[i][0], global_plan_world_coord[i][1]) for i in ids]
        self._global_plan = [global_plan_gps[i] for i in ids]


class SensorConfigurationInvalid(Exception):
    pass


MAX_ALLOWED_RADIUS_SENSOR = 3.0
SENSORS_ALLOWED = {
    "SENSORS": {
        "sensor.camera.rgb",
        "sensor.lidar.ray_cast",
        "sensor.other.radar",
        "sensor.other.gnss",
        "sensor.other.imu",
        "sensor.speedometer",
    },
}
SENSORS_ALLOWED["MAP"] = SENSORS_ALLOWED["SENSORS"] | {"sensor.opendrive_map"}


class AgentWrapper:
    @staticmethod
    def validate_sensor_configuration(sensors: list, agent_track: Track, selected_track: str) -> None:
        if Track(selected_track) != agent_track:
            raise SensorConfigurationInvalid("You are submitting to the wrong track")
        ids = set()
        for sensor in sensors:
            if sensor["id"] in ids:
                raise SensorConfigurationInvalid(f"Duplicated sensor tag [{sensor['id']}]")
            ids.add(sensor["id"])
            if sensor["type"] not in SENSORS_ALLOWED[agent_track.value]:
                raise SensorConfigurationInvalid(f"Illegal sensor {sensor['type']} for {agent_track}")
            if sensor["type"] not in ("sensor.speedometer", "sensor.opendrive_map"):
                radius = math.sqrt(sensor["x"] ** 2 + sensor["y"] ** 2 + sensor["z"] ** 2)
                if radius > MAX_ALLOWED_RADIUS_SENSOR:
                    raise SensorConfigurationInvalid("Illegal sensor extrinsics used for Track")
            if sensor["type"] == "sensor.camera.rgb":
                for key in ("width", "height", "fov", "roll", "pitch", "yaw"):
                    if key not in sensor:
                        raise SensorConfigurationInvalid(f"camera {sensor['id']} lacks {key}")


# ----------------------------------------------------------------------------------------------
# installing the fakes


def _module(name: str, **attrs: Any) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    module.__fake__ = True
    return module


def install(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    """Put the fake modules into ``sys.modules`` for the duration of a test."""
    modules = {
        "carla": _module(
            "carla", Location=Location, Rotation=Rotation, Transform=Transform, VehicleControl=VehicleControl
        ),
        "agents": _module("agents"),
        "agents.navigation": _module("agents.navigation"),
        "agents.navigation.local_planner": _module("agents.navigation.local_planner", RoadOption=RoadOption),
        "srunner": _module("srunner"),
        "srunner.scenariomanager": _module("srunner.scenariomanager"),
        "srunner.scenariomanager.timer": _module("srunner.scenariomanager.timer", GameTime=GameTime),
        "leaderboard": _module("leaderboard"),
        "leaderboard.utils": _module("leaderboard.utils"),
        "leaderboard.utils.route_manipulation": _module(
            "leaderboard.utils.route_manipulation", downsample_route=downsample_route
        ),
        "leaderboard.envs": _module("leaderboard.envs"),
        "leaderboard.envs.sensor_interface": _module(
            "leaderboard.envs.sensor_interface", SensorInterface=SensorInterface
        ),
        "leaderboard.autoagents": _module("leaderboard.autoagents"),
        "leaderboard.autoagents.autonomous_agent": _module(
            "leaderboard.autoagents.autonomous_agent",
            Track=Track,
            AutonomousAgent=AutonomousAgent,
            GameTime=GameTime,
            downsample_route=downsample_route,
            SensorInterface=SensorInterface,
        ),
        "leaderboard.autoagents.agent_wrapper": _module(
            "leaderboard.autoagents.agent_wrapper",
            AgentWrapper=AgentWrapper,
            SensorConfigurationInvalid=SensorConfigurationInvalid,
        ),
    }
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    for name, module in modules.items():  # packages expose their children as attributes
        parent, _, child = name.rpartition(".")
        if parent:
            setattr(modules[parent], child, module)
    return sys.modules[__name__]


@pytest.fixture
def fake_leaderboard(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    GameTime.set(0.0, 0)
    return install(monkeypatch)


# ----------------------------------------------------------------------------------------------
# routes and sensor data as CARLA gives them


def world_location(north: float, east: float) -> Location:
    """CARLA 0.9.10 world frame: x east, y south."""
    return Location(x=east, y=-north, z=0.0)


def gps_of(north: float, east: float) -> dict:
    """The leaderboard's GPS dict for a (north, east) position (origin at lat = lon = 0)."""
    return {"lat": north / GPS_SCALE[0], "lon": east / GPS_SCALE[1], "z": 0.0}


def dense_route(points_ne: list[tuple[float, float]], options: list[RoadOption]) -> tuple[list, list]:
    """(global_plan_gps, global_plan_world_coord) as the leaderboard hands them to an agent."""
    gps = [(gps_of(n, e), o) for (n, e), o in zip(points_ne, options)]
    world = [(Transform(world_location(n, e)), o) for (n, e), o in zip(points_ne, options)]
    return gps, world


class FakeVehicle:
    """Produces ``input_data`` for the sensors of an agent, for a car at a given pose."""

    def __init__(
        self,
        sensors: list[dict],
        north: float = 0.0,
        east: float = 0.0,
        compass: float = 0.0,
        speed: float = 0.0,
        frame: int = 1000,
        colour=(10, 20, 30),
    ):
        self.sensors = sensors
        self.north, self.east, self.compass, self.speed = north, east, compass, speed
        self.frame = frame
        self.colour = colour  # RGB painted into every camera image

    @property
    def time(self) -> float:
        return self.frame / 20.0

    def tick(self, frames: int = 1) -> None:
        self.frame += frames

    def data(self, sensor: dict) -> Any:
        kind = sensor["type"]
        if kind == "sensor.camera.rgb":
            r, g, b = self.colour
            image = np.empty((sensor["height"], sensor["width"], 4), dtype=np.uint8)
            image[..., 0], image[..., 1], image[..., 2], image[..., 3] = b, g, r, 255
            return image
        if kind == "sensor.other.gnss":
            gps = gps_of(self.north, self.east)
            return np.array([gps["lat"], gps["lon"], 0.0], dtype=np.float64)
        if kind == "sensor.other.imu":
            return np.array([0.0, 0.0, 9.81, 0.0, 0.0, 0.0, self.compass], dtype=np.float64)
        if kind == "sensor.speedometer":
            return {"speed": float(self.speed)}
        raise ValueError(f"FakeVehicle: no data for sensor type {kind}")

    def input_data(self, drop: tuple[str, ...] = (), frame_of: Optional[dict[str, int]] = None) -> dict:
        """``{id: (frame, data)}``; ``drop`` leaves sensors out, ``frame_of`` overrides frames."""
        frame_of = frame_of or {}
        return {s["id"]: (frame_of.get(s["id"], self.frame), self.data(s)) for s in self.sensors if s["id"] not in drop}
