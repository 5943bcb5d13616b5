"""The CARLA leaderboard 1.0 agent: a thin adapter from the leaderboard's sensor dictionary to
:class:`efficientfuser.control.policy.DrivingPolicy` and back to ``carla.VehicleControl``.

Everything that decides how the car drives (route planner, input pipeline, model, tracker,
mixing, safety brake) lives in the policy; this file only translates:

* ``setup(conf)``: ``conf`` is a checkpoint folder (``model.safetensors`` + ``config.yaml``) or
  its weights file; the camera rig and all settings come from the ``config.yaml`` saved there.
* ``sensors()``: the front camera ``rgb`` (``agent.camera_x/y/z``, ``agent.camera_fov``,
  ``data.camera_size``), a narrow camera ``rgb_focus`` only when ``agent.focus_camera``, and
  ``imu``, ``gps`` (GNSS) and ``speed`` (speedometer) with TCP's ids and rates.
* ``set_global_plan``: the base class downsamples the route (50 m, and at every change of
  RoadOption); the GPS points and their RoadOption values go to ``policy.set_route(gps=True)``.
* ``run_step(input_data, timestamp)``: ``input_data[id] = (frame, data)``; cameras are uint8
  HxWx4 BGRA (converted to RGB), GNSS ``[lat, lon, alt]``, IMU ``[acc xyz, gyro xyz, compass]``,
  speedometer ``{'speed': m/s}``. Each reading's time is derived from its frame number (CARLA
  runs the leaderboard at a fixed 20 Hz), so a sensor that stopped updating is stale for the
  policy. The policy runs every tick, as TCP's agent does (``run_every: N`` in a run file holds
  a control for N ticks). A missing, malformed or stale reading gives the policy's full brake;
  nothing here raises during a route.

``carla`` and ``leaderboard`` are imported only when the agent class is built, so this module
imports (and its helpers work) without them. The leaderboard loads the agent from this file's
path, looks up ``get_entry_point()`` and takes that attribute of the module: the module's
``__getattr__`` builds the class then, subclassing
``leaderboard.autoagents.autonomous_agent.AutonomousAgent`` when the leaderboard is importable
and a small stand-in with the same interface otherwise.

The leaderboard hands the agent one string, ``--agent-config``: a checkpoint folder (or its
``model.safetensors``), or a small YAML run file (:class:`RunOptions`) naming the checkpoint and
the options no checkpoint holds: ``backend`` (``torch`` / ``onnx``, overrides
``control.backend``), ``device`` (torch device; default ``cuda`` when available) and
``run_every`` (default 1); the Bench2Drive agent (:mod:`.bench2drive`) also reads
``metric_dir``.
"""

from __future__ import annotations

import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

try:  # the leaderboard imports this file as a top-level module from its own path
    import efficientfuser  # noqa: F401
except ImportError:  # pragma: no cover - depends on how the leaderboard was started
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from efficientfuser.config import Config
from efficientfuser.control.mixing import Controls
from efficientfuser.control.policy import DrivingPolicy, SensorReadings
from efficientfuser.rig import FOCUS_ID, FRONT_ID, camera_rig

log = logging.getLogger("efficientfuser.agents.carla_leaderboard")

__all__ = [
    "ENTRY_POINT",
    "get_entry_point",
    "agent_class",
    "sensor_specs",
    "bgra_to_rgb",
    "route_from_plan",
    "FrameClock",
    "FRAME_RATE",
]

ENTRY_POINT = "EfficientFuserAgent"
FRAME_RATE = 20.0  # Hz: the leaderboard's fixed_delta_seconds is 1/20 s

IMU_ID, GNSS_ID, SPEED_ID = "imu", "gps", "speed"
CAMERA_TYPE, IMU_TYPE, GNSS_TYPE, SPEED_TYPE = (
    "sensor.camera.rgb",
    "sensor.other.imu",
    "sensor.other.gnss",
    "sensor.speedometer",
)


def get_entry_point() -> str:
    """The name of the agent class in this module (the leaderboard's hook)."""
    return ENTRY_POINT


# ----------------------------------------------------------------------------------------------
# pure helpers (no carla, no leaderboard)


def sensor_specs(cfg: Config) -> list[dict[str, Any]]:
    """The leaderboard sensor list for ``cfg``: the cameras of its rig
    (:func:`efficientfuser.rig.camera_rig`: front, and the narrow focus camera when
    ``agent.focus_camera``), IMU, GNSS and speedometer (TCP's ids and sampling rates)."""
    specs: list[dict[str, Any]] = [
        {
            "type": CAMERA_TYPE,
            "x": cam.x,
            "y": cam.y,
            "z": cam.z,
            "roll": 0.0,
            "pitch": 0.0,
            "yaw": 0.0,
            "width": cam.width,
            "height": cam.height,
            "fov": cam.fov,
            "id": cam.id,
        }
        for cam in camera_rig(cfg).cameras
    ]
    origin = {"x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0, "pitch": 0.0, "yaw": 0.0}
    specs += [
        {"type": IMU_TYPE, **origin, "sensor_tick": 0.05, "id": IMU_ID},
        {"type": GNSS_TYPE, **origin, "sensor_tick": 0.01, "id": GNSS_ID},
        {"type": SPEED_TYPE, "reading_frequency": 20, "id": SPEED_ID},
    ]
    return specs


def bgra_to_rgb(image: np.ndarray) -> np.ndarray:
    """CARLA's (H, W, 4) uint8 BGRA camera image (or BGR) -> contiguous (H, W, 3) RGB."""
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] not in (3, 4):
        shape = getattr(image, "shape", None)
        raise ValueError(f"expected an (H, W, 4) BGRA image, got {type(image).__name__} with shape {shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {image.dtype}")
    return np.ascontiguousarray(image[:, :, 2::-1])


def route_from_plan(global_plan: Any) -> list[tuple[tuple[float, float], int]]:
    """The leaderboard's ``_global_plan`` (``[({'lat', 'lon', 'z'}, RoadOption), ...]``) as
    ``[((lat, lon), RoadOption value), ...]`` for ``policy.set_route(..., gps=True)``."""
    route = []
    for i, item in enumerate(global_plan or []):
        try:
            point, option = item
            lat, lon = float(point["lat"]), float(point["lon"])
            value = int(getattr(option, "value", option))
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(
                f"global plan point {i}: expected ({{'lat', 'lon', 'z'}}, RoadOption), got {item!r} ({exc})"
            ) from None
        route.append(((lat, lon), value))
    return route


class FrameClock:
    """Simulation time of a sensor frame number.

    The first tick ties its newest frame to its timestamp; every other frame is placed
    ``rate`` frames per second from there. The tie is renewed when the timestamp goes back
    (a new episode) or a frame turns up newer than the clock allows (the first tie was made
    from old data). A sensor that stops updating thus ages with the simulation clock even when
    all sensors stop together.
    """

    def __init__(self, rate: float = FRAME_RATE):
        self.rate = float(rate)
        self.anchor: Optional[tuple[int, float]] = None

    def observe(self, frames: list[int], timestamp: float) -> None:
        if not frames or not math.isfinite(timestamp):
            return
        newest = max(frames)
        if self.anchor is None or timestamp < self.anchor[1] or self.stamp(newest) > timestamp + 1.0 / self.rate:
            self.anchor = (newest, float(timestamp))

    def stamp(self, frame: int) -> float:
        if self.anchor is None:
            raise RuntimeError("FrameClock.stamp before observe")
        f0, t0 = self.anchor
        return t0 + (frame - f0) / self.rate


@dataclass
class PlainControl:
    """Stands in for ``carla.VehicleControl`` where carla is not importable."""

    throttle: float = 0.0
    steer: float = 0.0
    brake: float = 0.0
    hand_brake: bool = False
    reverse: bool = False
    manual_gear_shift: bool = False


def _vehicle_control(controls: Controls) -> Any:
    try:
        import carla

        control = carla.VehicleControl()
    except ImportError:
        control = PlainControl()
    control.throttle = float(min(max(controls.throttle, 0.0), 1.0))
    control.steer = float(min(max(controls.steer, -1.0), 1.0))
    control.brake = float(min(max(controls.brake, 0.0), 1.0))
    control.hand_brake = False
    return control


def _frame_number(frame: Any) -> int:
    value = float(frame)
    if not math.isfinite(value) or value != int(value):
        raise ValueError(f"frame is not an integer: {frame!r}")
    return int(value)


# ----------------------------------------------------------------------------------------------
# the agent


@dataclass
class RunOptions:
    """What ``--agent-config`` names: a checkpoint, or a YAML file with these keys."""

    checkpoint: str
    backend: Optional[str] = None
    device: Optional[str] = None
    run_every: int = 1
    metric_dir: Optional[str] = None  # the Bench2Drive agent's metric_info.json files go here

    @classmethod
    def from_path(cls, path: str) -> RunOptions:
        p = Path(path)
        if p.suffix not in (".yaml", ".yml") or p.name == "config.yaml":
            return cls(checkpoint=str(p))
        from efficientfuser.config.yaml_io import read_yaml

        data = read_yaml(p) or {}
        unknown = sorted(set(data) - {"checkpoint", "backend", "device", "run_every", "metric_dir"})
        if unknown or "checkpoint" not in data:
            raise ValueError(
                f"{p}: a run file holds checkpoint (required), backend, device, run_every, metric_dir; "
                f"got {sorted(data)}"
            )
        ckpt = Path(data["checkpoint"])
        data["checkpoint"] = str(ckpt if ckpt.is_absolute() else p.parent / ckpt)
        return cls(**data)


class _AgentMixin:
    """The agent's behaviour; combined with the leaderboard's base class by :func:`agent_class`."""

    policy: Optional[DrivingPolicy]
    cfg: Config

    def setup(self, path_to_conf_file: str) -> None:
        self.track = _track_sensors()
        self.options = options = RunOptions.from_path(path_to_conf_file)
        self.checkpoint = Path(options.checkpoint)
        self.policy = DrivingPolicy.from_checkpoint(self.checkpoint, backend=options.backend)
        self.cfg = self.policy.cfg
        self.policy.to(options.device)
        self.run_every = max(1, int(options.run_every))
        self.clock = FrameClock(FRAME_RATE)
        self.step_count = 0
        self.last_controls: Optional[Controls] = None
        self.last_diagnostics: dict[str, Any] = {}
        self.route_error: Optional[str] = None
        log.info(
            "EfficientFuser agent: checkpoint %s (%s backend), run every %d tick(s)",
            self.checkpoint,
            self.cfg.control.backend,
            self.run_every,
        )

    def sensors(self) -> list[dict[str, Any]]:
        return sensor_specs(self.cfg)

    def set_global_plan(self, global_plan_gps, global_plan_world_coord, *args, **kwargs) -> None:
        super().set_global_plan(global_plan_gps, global_plan_world_coord, *args, **kwargs)
        try:
            route = route_from_plan(self._global_plan)
            self.policy.set_route(route, gps=True)
            self.route_error = None
            log.info("route set: %d points after downsampling", len(route))
        except Exception as exc:  # a bad plan must not end the evaluation: brake instead
            self.route_error = f"{type(exc).__name__}: {exc}"
            log.error("could not set the route (%s); the policy will brake", self.route_error)
            if self.policy is not None:
                self.policy.set_route([])

    # ------------------------------------------------------------------------------------------
    def run_step(self, input_data: Any, timestamp: Any) -> Any:
        self.step_count += 1
        try:
            readings, problems = self.readings(input_data, timestamp)
            if self._may_hold(readings, problems):
                controls = self.last_controls
                diagnostics = dict(self.last_diagnostics, held=True, step=self.step_count)
            else:
                if self.policy is None:
                    raise RuntimeError("the agent was destroyed")
                controls, diagnostics = self.policy.step(readings)
                diagnostics["held"] = False
            diagnostics["sensor_problems"] = problems
        except Exception as exc:  # the adapter itself must never end a route
            log.exception("agent step %d failed; full brake", self.step_count)
            controls = Controls(0.0, 0.0, 1.0)
            diagnostics = {
                "step": self.step_count,
                "reason": f"agent error: {type(exc).__name__}: {exc}",
                "branch": "safety",
                "held": False,
                "sensor_problems": [],
            }
        self.last_controls = controls
        self.last_diagnostics = diagnostics
        return _vehicle_control(controls)

    def destroy(self) -> None:
        self.policy = None
        try:
            import torch

            if torch.cuda.is_available():
                torch.cuda.empty_cache()
        except ImportError:  # pragma: no cover - torch is a dependency
            pass

    # ------------------------------------------------------------------------------------------
    def readings(self, input_data: Any, timestamp: Any) -> tuple[SensorReadings, list[str]]:
        """The policy's readings for one tick, and what was wrong with the raw data (a sensor
        that is missing or malformed is left out, so that the policy brakes)."""
        problems: list[str] = []
        try:
            now = float(timestamp)
        except (TypeError, ValueError):
            now = math.nan
        if not isinstance(input_data, dict):
            problems.append(f"input_data is not a dict ({type(input_data).__name__})")
            input_data = {}

        wanted = [(FRONT_ID, "front_rgb"), (IMU_ID, "compass"), (GNSS_ID, "gps"), (SPEED_ID, "speed")]
        if self.cfg.agent.focus_camera:
            wanted.append((FOCUS_ID, "focus_rgb"))
        raw: dict[str, tuple[int, Any]] = {}
        for sensor_id, name in wanted:
            if sensor_id not in input_data:
                problems.append(f"no {sensor_id!r} in input_data")
                continue
            entry = input_data[sensor_id]
            try:
                frame, data = entry
                raw[name] = (_frame_number(frame), data)
            except (TypeError, ValueError) as exc:
                problems.append(f"{sensor_id!r}: expected (frame, data), got {type(entry).__name__} ({exc})")

        self.clock.observe([frame for frame, _ in raw.values()], now)
        values: dict[str, Any] = {}
        stamps: dict[str, float] = {}
        for name, (frame, data) in raw.items():
            try:
                values[name] = _PARSERS[name](data)
            except (TypeError, ValueError, KeyError, IndexError) as exc:
                problems.append(f"malformed {name}: {exc}")
                continue
            if self.clock.anchor is not None:
                stamps[name] = self.clock.stamp(frame)
        if problems:
            log.debug("tick %d sensor problems: %s", self.step_count, "; ".join(problems))
        readings = SensorReadings(
            front_rgb=values.get("front_rgb"),
            focus_rgb=values.get("focus_rgb"),
            speed=values.get("speed"),
            gps=values.get("gps"),
            compass=values.get("compass"),
            timestamp=now,
            stamps=stamps,
        )
        return readings, problems

    def _may_hold(self, readings: SensorReadings, problems: list[str]) -> bool:
        if self.run_every <= 1 or self.last_controls is None or problems:
            return False
        if (self.step_count - 1) % self.run_every == 0:
            return False
        if self.last_diagnostics.get("branch") == "safety":
            return False
        limit = self.cfg.control.stale_after
        return all(readings.timestamp - s <= limit for s in readings.stamps.values())


def _parse_image(data: Any) -> np.ndarray:
    return bgra_to_rgb(data)


def _parse_gnss(data: Any) -> tuple[float, float]:
    values = np.asarray(data, dtype=np.float64).reshape(-1)
    if values.size < 2:
        raise ValueError(f"GNSS needs [lat, lon, alt], got {values.size} values")
    return float(values[0]), float(values[1])


def _parse_imu(data: Any) -> float:
    values = np.asarray(data, dtype=np.float64).reshape(-1)
    if values.size != 7:
        raise ValueError(f"IMU needs 7 values [acc xyz, gyro xyz, compass], got {values.size}")
    return float(values[-1])  # NaN stays NaN: the policy reads it as 0, as TCP does


def _parse_speed(data: Any) -> float:
    if not isinstance(data, dict):
        raise ValueError(f"speedometer data must be {{'speed': m/s}}, got {type(data).__name__}")
    speed = data["speed"]
    if isinstance(speed, (bool, np.bool_)) or not isinstance(speed, (int, float, np.integer, np.floating)):
        raise ValueError(f"speed must be a real number, got {speed!r}")
    return float(speed)


_PARSERS = {
    "front_rgb": _parse_image,
    "focus_rgb": _parse_image,
    "gps": _parse_gnss,
    "compass": _parse_imu,
    "speed": _parse_speed,
}


# ----------------------------------------------------------------------------------------------
# building the class against whatever base is importable


class StandaloneAgent:
    """The leaderboard's ``AutonomousAgent`` interface, for use without the leaderboard
    installed: no downsampling of the plan, no sensor interface."""

    def __init__(self, path_to_conf_file: str):
        self.track = "SENSORS"
        self._global_plan = None
        self._global_plan_world_coord = None
        self.wallclock_t0 = None
        self.setup(path_to_conf_file)

    def setup(self, path_to_conf_file: str) -> None:  # pragma: no cover - overridden
        pass

    def set_global_plan(self, global_plan_gps, global_plan_world_coord, *args, **kwargs) -> None:
        self._global_plan = list(global_plan_gps)
        self._global_plan_world_coord = list(global_plan_world_coord)


def _leaderboard_module() -> Any:
    try:
        from leaderboard.autoagents import autonomous_agent
    except ImportError:
        return None
    return autonomous_agent


def _track_sensors() -> Any:
    module = _leaderboard_module()
    return module.Track.SENSORS if module is not None else "SENSORS"


_CLASSES: dict[tuple[type, type], type] = {}


def build_agent_class(mixin: type, standalone: type, name: str, doc: str, module: str) -> type:
    """``mixin`` over the leaderboard's ``AutonomousAgent`` when it is importable, else over
    ``standalone`` (built once per pair)."""
    leaderboard = _leaderboard_module()
    base = leaderboard.AutonomousAgent if leaderboard is not None else standalone
    cls = _CLASSES.get((mixin, base))
    if cls is None:
        cls = _CLASSES[(mixin, base)] = type(name, (mixin, base), {"__doc__": doc, "__module__": module})
    return cls


def agent_class() -> type:
    """The agent class (:func:`build_agent_class`)."""
    doc = "EfficientFuser on the CARLA leaderboard 1.0 (SENSORS track)."
    return build_agent_class(_AgentMixin, StandaloneAgent, ENTRY_POINT, doc, __name__)


def __getattr__(name: str) -> Any:
    if name == ENTRY_POINT:
        return agent_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
