"""The Bench2Drive agent: EfficientFuser on leaderboard 2.0 as Bench2Drive runs it (CARLA 0.9.15).

The same :class:`~efficientfuser.control.policy.DrivingPolicy` as the leaderboard 1.0 agent
(:mod:`.carla_leaderboard`), whose behaviour it inherits (sensor parsing, stale and missing
readings braking, ``run_every``); what differs is leaderboard 2.0's and Bench2Drive's interface:

* The evaluator builds the agent as ``Agent(carla_host, carla_port, debug)``, hands it the
  route (``set_global_plan``) and only then calls ``setup(conf)``. ``conf`` is
  ``"<config>+<save_name>"``: Bench2Drive appends ``+<save_name>`` for each route (and keeps
  appending within one process), so the part before the first ``+`` is the agent's config (a
  checkpoint folder, its weights file, or a run file: :class:`~.carla_leaderboard.RunOptions`)
  and the part after the last is the route's save name.
* Positions: the GNSS reading is turned into CARLA world coordinates with the town's
  geo-reference, solved from the route's first point, whose GPS and world coordinates the plan
  gives both (Towns 12 and 13 do not sit at latitude and longitude 0; the leaderboard's
  projection is inverted exactly). The route is the plan's world coordinates. The policy gets
  both as (north, east) = (-y, x), the frame Bench2Drive's training data is read in
  (:mod:`efficientfuser.data.bench2drive`). A plan whose last point the solved reference does
  not put within :data:`GEO_TOLERANCE_M` of its world position brakes for the whole route,
  with the reason.
* Cameras: those of the checkpoint's rig (:func:`~.carla_leaderboard.sensor_specs`), checked
  against leaderboard 2.0's limits in ``setup`` (:func:`check_sensors`). With
  ``agent.jpeg_quality`` > 0 every image is JPEG-encoded at that quality and decoded, as
  Bench2Drive's training images were (quality 20).
* Faults: a NaN compass or a missing speed is a bad reading, and the policy brakes with the
  reason (``last_diagnostics``), as for any fault of the 1.0 agent.
* ``metric_info.json``: each step the base class's ``get_metric_info()`` (Bench2Drive's
  leaderboard has it) is added under the step number and the file
  ``<metric_dir>/<save_name>/metric_info.json`` rewritten, which Bench2Drive's comfort tool and
  ``efficientfuser score --bench2drive --metric-dir`` read. ``metric_dir`` comes from the run
  file, else from ``SAVE_PATH`` (Bench2Drive's evaluation scripts set it); without either,
  nothing is written.

``carla`` and the leaderboard are imported only when the class is built; without them a
stand-in base with leaderboard 2.0's interface is used (tests, tools).
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any, Optional

import numpy as np

try:  # the leaderboard imports this file as a top-level module from its own path
    import efficientfuser  # noqa: F401
except ImportError:  # pragma: no cover - depends on how the leaderboard was started
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from efficientfuser.agents.carla_leaderboard import (
    _AgentMixin,
    build_agent_class,
    sensor_specs,
)
from efficientfuser.atomic import write_text
from efficientfuser.control.policy import SensorReadings

log = logging.getLogger("efficientfuser.agents.bench2drive")

ENTRY_POINT = "EfficientFuserBench2DriveAgent"
EARTH_RADIUS = 6378137.0  # m, the leaderboard's projection
GEO_TOLERANCE_M = 1.0  # the solved geo-reference must put the plan's last point this close
METRIC_FILE = "metric_info.json"
SAVE_PATH_ENV = "SAVE_PATH"  # Bench2Drive's evaluation scripts: where agents write per route

# leaderboard 2.0's limits on the SENSORS track (its agent wrapper)
MAX_SENSORS = {
    "sensor.camera.rgb": 8,
    "sensor.lidar.ray_cast": 2,
    "sensor.other.radar": 4,
    "sensor.other.gnss": 1,
    "sensor.other.imu": 1,
    "sensor.opendrive_map": 1,
    "sensor.speedometer": 1,
}
MAX_SENSOR_RADIUS_M = 3.0


def get_entry_point() -> str:
    """The name of the agent class in this module (the leaderboard's hook)."""
    return ENTRY_POINT


# ----------------------------------------------------------------------------------------------
# pure helpers


def split_conf(conf: str) -> tuple[str, Optional[str]]:
    """Bench2Drive's ``"<config>+<save_name>[+<save_name>...]"``: the config and the last save
    name (None without a ``+``)."""
    parts = str(conf).split("+")
    return parts[0], (parts[-1] if len(parts) > 1 else None)


def check_sensors(specs: list[dict[str, Any]]) -> None:
    """Refuse (ValueError, one line) a sensor list leaderboard 2.0 would reject on the SENSORS
    track: an unknown or map sensor, a repeated id, a mount more than 3 m from the car's origin,
    more sensors of a type than allowed."""
    ids: set[str] = set()
    counts: dict[str, int] = {}
    for spec in specs:
        kind, sensor_id = spec["type"], spec["id"]
        if sensor_id in ids:
            raise ValueError(f"sensor id {sensor_id!r} is used twice")
        ids.add(sensor_id)
        if kind not in MAX_SENSORS or kind == "sensor.opendrive_map":
            raise ValueError(f"sensor {sensor_id!r}: {kind} is not allowed on the SENSORS track")
        if all(k in spec for k in ("x", "y", "z")):
            radius = math.sqrt(spec["x"] ** 2 + spec["y"] ** 2 + spec["z"] ** 2)
            if radius > MAX_SENSOR_RADIUS_M:
                raise ValueError(f"sensor {sensor_id!r}: mounted {radius:.2f} m from the car (at most 3 m)")
        counts[kind] = counts.get(kind, 0) + 1
        if counts[kind] > MAX_SENSORS[kind]:
            raise ValueError(f"more than {MAX_SENSORS[kind]} sensors of type {kind}")


def _mercator(lat: float) -> float:
    return math.log(math.tan((90.0 + lat) * math.pi / 360.0))


def world_to_gps(x: float, y: float, ref: tuple[float, float]) -> tuple[float, float]:
    """The leaderboard's projection of world (x, y) metres to (lat, lon) degrees about the
    town's geo-reference ``ref`` = (lat_0, lon_0)."""
    lat_ref, lon_ref = ref
    scale = math.cos(lat_ref * math.pi / 180.0)
    mx = scale * lon_ref * math.pi * EARTH_RADIUS / 180.0 + x
    my = scale * EARTH_RADIUS * _mercator(lat_ref) - y
    lon = mx * 180.0 / (math.pi * EARTH_RADIUS * scale)
    lat = 360.0 * math.atan(math.exp(my / (EARTH_RADIUS * scale))) / math.pi - 90.0
    return lat, lon


def gps_to_world(lat: float, lon: float, ref: tuple[float, float]) -> tuple[float, float]:
    """The inverse of :func:`world_to_gps`: (lat, lon) degrees to world (x, y) metres."""
    lat_ref, lon_ref = ref
    scale = math.cos(lat_ref * math.pi / 180.0)
    x = lon * math.pi * EARTH_RADIUS * scale / 180.0 - scale * lon_ref * math.pi * EARTH_RADIUS / 180.0
    y = scale * EARTH_RADIUS * _mercator(lat_ref) - scale * EARTH_RADIUS * _mercator(lat)
    return x, y


def solve_geo_reference(lat: float, lon: float, x: float, y: float) -> tuple[float, float]:
    """The geo-reference (lat_0, lon_0) that projects world (x, y) to (lat, lon): latitude by
    fixed-point iteration (y is tiny against the earth's radius, so a few steps reach machine
    precision), then longitude in closed form."""
    target = _mercator(lat)
    lat_ref = lat
    for _ in range(50):
        scale = math.cos(lat_ref * math.pi / 180.0)
        following = 360.0 * math.atan(math.exp(target + y / (EARTH_RADIUS * scale))) / math.pi - 90.0
        if abs(following - lat_ref) < 1e-13:
            lat_ref = following
            break
        lat_ref = following
    scale = math.cos(lat_ref * math.pi / 180.0)
    lon_ref = lon - x * 180.0 / (math.pi * EARTH_RADIUS * scale)
    return lat_ref, lon_ref


def north_east(x: float, y: float) -> tuple[float, float]:
    """CARLA world (x east, y south) as (north, east) metres."""
    return -float(y), float(x)


def jpeg_roundtrip(image: np.ndarray, quality: int) -> np.ndarray:
    """``image`` (H, W, 3 uint8 RGB) encoded as JPEG at ``quality`` and decoded."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=int(quality))
    return np.asarray(Image.open(io.BytesIO(buffer.getvalue())).convert("RGB"))


def plan_route(world_plan: Any, gps_plan: Any) -> tuple[list[tuple[tuple[float, float], int]], tuple[float, float]]:
    """The downsampled plan as ``[((north, east), RoadOption value), ...]`` and the town's
    geo-reference solved from its first point; ValueError when the plan is malformed or the
    reference does not fit its last point."""
    if not world_plan or not gps_plan or len(world_plan) != len(gps_plan):
        raise ValueError(f"the GPS and world plans must be non-empty and of one length (got {world_plan!r})")
    route = []
    for transform, option in world_plan:
        location = getattr(transform, "location", transform)
        route.append((north_east(location.x, location.y), int(getattr(option, "value", option))))
    first, last = gps_plan[0][0], gps_plan[-1][0]
    x0, y0 = world_plan[0][0].location.x, world_plan[0][0].location.y
    ref = solve_geo_reference(float(first["lat"]), float(first["lon"]), x0, y0)
    x1, y1 = gps_to_world(float(last["lat"]), float(last["lon"]), ref)
    miss = math.hypot(x1 - world_plan[-1][0].location.x, y1 - world_plan[-1][0].location.y)
    if not miss <= GEO_TOLERANCE_M:
        raise ValueError(f"no geo-reference fits the plan: its last point lands {miss:.1f} m from its world position")
    return route, ref


# ----------------------------------------------------------------------------------------------
# the agent


class _Bench2DriveMixin(_AgentMixin):
    """leaderboard 2.0's and Bench2Drive's interface over the 1.0 agent's behaviour."""

    policy = None
    route_error: Optional[str] = None
    geo_reference: Optional[tuple[float, float]] = None

    def setup(self, path_to_conf_file: str) -> None:
        config, self.save_name = split_conf(path_to_conf_file)
        super().setup(config)
        check_sensors(self.sensors())
        metric_dir = self.options.metric_dir or os.environ.get(SAVE_PATH_ENV)
        self.metric_file = Path(metric_dir) / self.save_name / METRIC_FILE if metric_dir and self.save_name else None
        self.metric_info: dict[str, Any] = {}
        self._apply_route()

    def set_global_plan(self, global_plan_gps, global_plan_world_coord, *args, **kwargs) -> None:
        super(_AgentMixin, self).set_global_plan(global_plan_gps, global_plan_world_coord, *args, **kwargs)
        if self.policy is not None:  # leaderboard 2.0 sets the plan before setup: applied there
            self._apply_route()

    def _apply_route(self) -> None:
        if getattr(self, "_global_plan_world_coord", None) is None:
            return
        try:
            route, self.geo_reference = plan_route(self._global_plan_world_coord, self._global_plan)
            self.policy.set_route(route, gps=False)
            self.route_error = None
            log.info("route set: %d points; geo-reference %.6f, %.6f", len(route), *self.geo_reference)
        except Exception as exc:  # a bad plan must not end the evaluation: brake instead
            self.route_error = f"{type(exc).__name__}: {exc}"
            self.geo_reference = None
            log.error("could not set the route (%s); the policy will brake", self.route_error)
            self.policy.set_route([])

    def readings(self, input_data: Any, timestamp: Any) -> tuple[SensorReadings, list[str]]:
        readings, problems = super().readings(input_data, timestamp)
        stamps = dict(readings.stamps or {})
        compass = readings.compass
        if compass is not None and math.isnan(compass):
            problems.append("malformed compass: NaN")
            compass = None
        position = None
        if readings.gps is not None and self.geo_reference is not None:
            position = north_east(*gps_to_world(*readings.gps, self.geo_reference))
            if "gps" in stamps:
                stamps["position"] = stamps.pop("gps")
        elif readings.gps is not None:
            problems.append("no geo-reference to place the GNSS reading (the route was not set)")
        quality = self.cfg.agent.jpeg_quality
        images = {}
        for name in ("front_rgb", "focus_rgb"):
            image = getattr(readings, name)
            images[name] = jpeg_roundtrip(image, quality) if image is not None and quality > 0 else image
        return replace(readings, gps=None, position=position, compass=compass, stamps=stamps, **images), problems

    def run_step(self, input_data: Any, timestamp: Any) -> Any:
        control = super().run_step(input_data, timestamp)
        if self.route_error is not None:
            self.last_diagnostics["reason"] = f"no route: {self.route_error}"
        self._record_metrics()
        return control

    def _record_metrics(self) -> None:
        metric = getattr(self, "get_metric_info", None)
        if self.metric_file is None or metric is None:
            return
        try:
            self.metric_info[str(self.step_count)] = metric()
            write_text(self.metric_file, json.dumps(self.metric_info, indent=1))
        except Exception as exc:  # the metrics must never end a route
            log.warning("metric_info not recorded at step %d: %s", self.step_count, exc)


class StandaloneAgent2:
    """leaderboard 2.0's ``AutonomousAgent`` interface, for use without the leaderboard: the
    plan is kept as given (no downsampling), no sensor interface, no metric info."""

    def __init__(self, carla_host: str = "localhost", carla_port: int = 2000, debug: bool = False):
        self.track = "SENSORS"
        self._global_plan = None
        self._global_plan_world_coord = None

    def set_global_plan(self, global_plan_gps, global_plan_world_coord, *args, **kwargs) -> None:
        self._global_plan = list(global_plan_gps)
        self._global_plan_world_coord = list(global_plan_world_coord)


def agent_class() -> type:
    """The agent class (:func:`~.carla_leaderboard.build_agent_class`)."""
    doc = "EfficientFuser on Bench2Drive (leaderboard 2.0, SENSORS track)."
    return build_agent_class(_Bench2DriveMixin, StandaloneAgent2, ENTRY_POINT, doc, __name__)


def __getattr__(name: str) -> Any:
    if name == ENTRY_POINT:
        return agent_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ENTRY_POINT",
    "agent_class",
    "check_sensors",
    "get_entry_point",
    "gps_to_world",
    "jpeg_roundtrip",
    "plan_route",
    "sensor_specs",
    "solve_geo_reference",
    "split_conf",
    "world_to_gps",
]
