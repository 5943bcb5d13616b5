"""DrivingPolicy: raw sensor readings in, throttle/steer/brake and diagnostics out.

Every simulator adapter (the CARLA leaderboard agent, the embedded highway-env agent) drives
through this one object, so the route planner, the input pipeline, the waypoint tracker, the
mixing rule and the safety checks are the same everywhere.

One step: check the readings (present, fresh, finite, well-formed) -> position from GPS (or the
given north/east position) -> route planner target and command -> target in the ego frame ->
:func:`efficientfuser.data.features.model_inputs` -> batched model call -> check the outputs ->
control branch (Beta decoding) and waypoint branch (TCP's tracker) -> mix by
``control.mixing`` ("dynamic": Prefer of eq. 4 from the predicted losses with the config's
``model.k_c`` and ``model.k_w``, which ``calibrate-mixing`` sets; "tcp": fixed alpha with the
turning status; "control" or "trajectory": one branch alone).

Safety: a missing or stale reading (one without a time stamp counts as stale), a reading
stamped in the future, a speed that is not a real number within [``control.min_speed``,
``control.max_speed``], NaN/inf in inputs or outputs, a malformed image, a missing route, a
tick whose time is earlier than the previous tick's (a clock that went back), a time stamp that
is not a real number (a string, a bool), a position or a target point beyond the network's
float32 range (a position such as 1e300), or an exception anywhere (the model included) gives a
full brake (throttle 0, steer 0, brake 1),
with the reason logged and in ``diagnostics["reason"]`` (``branch = "safety"``).
``step`` never raises and never returns a control out of range. A NaN compass is read as 0
(CARLA's IMU sends NaN for a few frames at start; TCP does the same); an infinite one brakes.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from efficientfuser.config import Config
from efficientfuser.control.creep import Creep
from efficientfuser.control.mixing import (
    Controls,
    TurningStatus,
    decode_beta_action,
    mix_dynamic,
    mix_one,
    mix_tcp,
    prefer_from_losses,
)
from efficientfuser.control.pid import WaypointTracker
from efficientfuser.control.planner import RoutePlanner, gps_to_local
from efficientfuser.data.features import global_to_ego, model_inputs

log = logging.getLogger(__name__)

__all__ = ["SensorReadings", "Controls", "DrivingPolicy", "TorchModel", "SafetyStop"]

FLOAT32_MAX = float(np.finfo(np.float32).max)
REQUIRED_OUTPUTS = ("waypoints", "alpha", "beta", "pred_loss_control", "pred_loss_waypoint")


@dataclass
class SensorReadings:
    """One tick of raw sensor data. ``stamps`` holds the time each reading was taken (same clock
    as ``timestamp``), by name (``front_rgb``, ``focus_rgb``, ``speed``, ``gps`` or ``position``,
    ``compass``); a reading the policy uses without a stamp, or older than
    ``control.stale_after`` seconds, is stale, and one stamped after ``timestamp`` by more than
    ``control.future_tolerance`` is a clock fault."""

    front_rgb: Optional[np.ndarray] = None  # (H, W, 3) uint8 RGB
    focus_rgb: Optional[np.ndarray] = None  # (H, W, 3) uint8 RGB, narrow camera
    speed: Optional[float] = None  # m/s
    gps: Optional[tuple[float, float]] = None  # (lat, lon) degrees
    position: Optional[tuple[float, float]] = None  # (north, east) metres, used without gps
    compass: Optional[float] = None  # rad, clockwise from north
    timestamp: float = 0.0  # s
    stamps: dict[str, float] = field(default_factory=dict)


class SafetyStop(Exception):
    """Raised inside a step when the policy must brake; the message is the reason."""


class TorchModel:
    """Adapter: a torch module taking ``main, focus, speed, target_point, command`` tensors ->
    a callable on a dict of batched numpy arrays returning a dict of numpy arrays."""

    def __init__(self, module: Any, device: str = "cpu"):
        self.module = module.eval() if hasattr(module, "eval") else module
        self.device = device

    def to(self, device: Optional[str] = None) -> TorchModel:
        """Move the module to ``device`` (default: cuda when available)."""
        import torch

        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        if device != self.device:
            self.module.to(device)
            self.device = device
        return self

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        import torch

        with torch.inference_mode():
            tensors = {
                k: torch.as_tensor(np.asarray(v), dtype=torch.float32, device=self.device) for k, v in inputs.items()
            }
            out = self.module(**tensors)
        return {k: _to_numpy(v) for k, v in out.items()}


def _to_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    return np.asarray(value, dtype=np.float64)


def _finite_number(value: Any, name: str) -> float:
    if value is None:
        raise SafetyStop(f"missing {name}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise SafetyStop(f"{name} is not a number: {value!r}") from None
    if not math.isfinite(number):
        raise SafetyStop(f"{name} is not finite: {number}")
    return number


def _real(value: Any, name: str) -> float:
    """A real number (not a bool, not a string, not None), finite."""
    if value is None:
        raise SafetyStop(f"missing {name}")
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SafetyStop(f"{name} is not a real number: {value!r} ({type(value).__name__})")
    number = float(value)
    if not math.isfinite(number):
        raise SafetyStop(f"{name} is not finite: {number}")
    return number


def _speed(value: Any, low: float, high: float) -> float:
    """A speed reading: a real number (not a bool, not a string), finite, in [low, high]."""
    speed = _real(value, "speed")
    if not low <= speed <= high:
        raise SafetyStop(f"speed {speed} m/s is outside [control.min_speed, control.max_speed] = [{low}, {high}]")
    return speed


def _is_nan(value: Any) -> bool:
    try:
        return math.isnan(float(value))
    except (TypeError, ValueError):
        return False


def _check_image(image: Any, name: str) -> np.ndarray:
    if image is None:
        raise SafetyStop(f"missing {name}")
    if not isinstance(image, np.ndarray):
        raise SafetyStop(f"malformed {name}: not a numpy array ({type(image).__name__})")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise SafetyStop(f"malformed {name}: shape {tuple(image.shape)}, expected (H, W, 3)")
    if image.dtype != np.uint8:
        raise SafetyStop(f"malformed {name}: dtype {image.dtype}, expected uint8")
    return image


def _point(value: Any, name: str) -> np.ndarray:
    if value is None:
        raise SafetyStop(f"missing {name}")
    try:
        p = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SafetyStop(f"{name} is not a pair of numbers: {value!r}") from None
    if p.shape != (2,):
        raise SafetyStop(f"{name} must hold 2 numbers, got {value!r}")
    if not np.all(np.isfinite(p)):
        raise SafetyStop(f"{name} is not finite: {value!r}")
    return p


class DrivingPolicy:
    """Sensor readings -> controls, with TCP's planner and tracker and the configured mix."""

    def __init__(self, model: Callable[[dict], dict], cfg: Config):
        self.model = model
        self.cfg = cfg
        self.planner = RoutePlanner(cfg.agent.planner_min_distance, cfg.agent.planner_max_distance, cfg.data.gps_scale)
        self.tracker = WaypointTracker(cfg.control)
        self.status = TurningStatus()
        c = cfg.control
        self.creep = Creep(c.creep_after_s, c.creep_for_s, c.creep_throttle)
        self.steps = 0
        self._last_reason: Optional[str] = None
        self._last_time: Optional[float] = None

    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(
        cls, path: str | Path, backend: Optional[str] = None, threads: Optional[int] = None
    ) -> DrivingPolicy:
        """A policy for a checkpoint folder (or its weights file), with the ``config.yaml`` beside
        the weights; ``backend`` ("torch" / "onnx") overrides ``control.backend``. The ONNX file
        is ``control.onnx_path`` (relative to the checkpoint folder; a single graph or a two-lane
        folder) or ``model.onnx`` there, refused unless exported from these weights and this
        network; ``threads``: the cores the network may use, onnxruntime's for a single graph or
        torch's (process-wide) in eager mode (default all; the simulator's worker processes take
        one each)."""
        from efficientfuser.checkpoint import resolve_checkpoint
        from efficientfuser.config import BACKENDS, load_config

        weights, config_file = resolve_checkpoint(path)
        cfg = load_config(config_file)
        backend = backend or cfg.control.backend
        if backend not in BACKENDS:
            raise ValueError(f"backend: must be one of {BACKENDS}, got {backend!r}")
        cfg.control.backend = backend
        if backend == "torch":
            import torch

            from efficientfuser.checkpoint import load_checkpoint

            if threads:
                torch.set_num_threads(threads)
            return cls(TorchModel(load_checkpoint(path, cfg)[0]), cfg)
        from efficientfuser.deploy.runtime import open_onnx

        onnx_path = Path(cfg.control.onnx_path) if cfg.control.onnx_path else Path("model.onnx")
        if not onnx_path.is_absolute():
            onnx_path = weights.parent / onnx_path
        return cls(open_onnx(onnx_path, threads, weights=weights, cfg=cfg), cfg)  # of these weights only

    def to(self, device: Optional[str] = None) -> DrivingPolicy:
        """Run the network on the torch ``device`` (default: cuda when available); an ONNX
        backend runs where its session was opened and is left as it is."""
        if isinstance(self.model, TorchModel):
            self.model.to(device)
        return self

    def set_route(self, route: list[tuple[tuple[float, float], int]], gps: bool = False) -> None:
        """Route points in (north, east) metres, or (lat, lon) degrees with ``gps``, each with
        its RoadOption command."""
        self.planner.set_route(route, gps=gps)

    def reset(self) -> None:
        """Forget the controllers' history (PID windows, turning status); the route stays."""
        self.tracker.reset()
        self.status.reset()
        self.creep.reset()
        self.steps = 0
        self._last_reason = None
        self._last_time = None

    # ------------------------------------------------------------------------------------------
    def step(self, readings: SensorReadings) -> tuple[Controls, dict]:
        """Controls for this tick and diagnostics; never raises."""
        self.steps += 1
        diagnostics: dict[str, Any] = {"step": self.steps, "mixing": self.cfg.control.mixing, "reason": None}
        try:
            controls = self._step(readings, diagnostics)
            self._check_controls(controls)
        except SafetyStop as stop:
            return self._brake(str(stop), diagnostics)
        except Exception as exc:  # never let anything out of step()
            return self._brake(f"internal error: {type(exc).__name__}: {exc}", diagnostics)
        self.status.update(controls.steer)
        self._last_reason = None
        return controls, diagnostics

    def _brake(self, reason: str, diagnostics: dict) -> tuple[Controls, dict]:
        if reason != self._last_reason:
            log.warning("safety brake at step %d: %s", self.steps, reason)
        else:
            log.debug("safety brake at step %d: %s", self.steps, reason)
        self._last_reason = reason
        self.status.update(0.0)
        diagnostics.update(reason=reason, branch="safety", control_weight=None)
        return Controls(0.0, 0.0, 1.0), diagnostics

    def _check_controls(self, c: Controls) -> None:
        values = (c.throttle, c.steer, c.brake)
        if not all(math.isfinite(v) for v in values):
            raise SafetyStop(f"non-finite control {values}")
        if not (
            0.0 <= c.throttle <= self.cfg.control.max_throttle and -1.0 <= c.steer <= 1.0 and 0.0 <= c.brake <= 1.0
        ):
            raise SafetyStop(f"control out of range {values}")

    def _check_readings(self, r: SensorReadings) -> tuple[np.ndarray, Optional[np.ndarray], float, np.ndarray, float]:
        front = _check_image(r.front_rgb, "front_rgb")
        # the focus camera is read only when the model was trained with one (agent.focus_camera);
        # otherwise the focus view is cut from the front image, as in training
        focus = _check_image(r.focus_rgb, "focus_rgb") if self.cfg.agent.focus_camera else None
        c = self.cfg.control
        speed = _speed(r.speed, c.min_speed, c.max_speed)
        if r.gps is not None:
            lat, lon = _point(r.gps, "gps")
            position = gps_to_local(lat, lon, self.cfg.data.gps_scale)
        else:
            position = _point(r.position, "position (no gps either)")
        if r.compass is None:
            raise SafetyStop("missing compass")
        compass = _finite_number(r.compass if not _is_nan(r.compass) else 0.0, "compass")
        used = [
            "front_rgb",
            *(["focus_rgb"] if focus is not None else []),
            "speed",
            "gps" if r.gps is not None else "position",
            "compass",
        ]
        self._check_stamps(r, used)
        return front, focus, speed, position, compass

    def _check_stamps(self, r: SensorReadings, used: list[str]) -> None:
        """Every reading used needs a stamp: one without is as good as stale. A stamp older than
        ``control.stale_after`` is stale; one later than the tick's time by more than
        ``control.future_tolerance`` is a clock fault, and so is a tick earlier than the one
        before. All brake; time stamps must be real numbers."""
        c = self.cfg.control
        now = self._tick_time(r.timestamp)
        stamps = r.stamps or {}
        for name in used:
            if name not in stamps:
                raise SafetyStop(f"stale {name}: no time stamp (every reading the policy uses needs one)")
        for name, stamp in stamps.items():
            age = now - _real(stamp, f"stamps[{name!r}]")
            if age > c.stale_after:
                raise SafetyStop(f"stale {name}: {age:.3f} s old (control.stale_after = {c.stale_after} s)")
            if age < -c.future_tolerance:
                raise SafetyStop(
                    f"clock fault: {name} stamped {-age:.3f} s after the tick's time "
                    f"(control.future_tolerance = {c.future_tolerance} s)"
                )

    def _tick_time(self, timestamp: Any) -> float:
        """The tick's time; one earlier than the previous tick's brakes this tick (the next tick
        is compared with this one, and the stall timer starts over)."""
        now = _real(timestamp, "timestamp")
        previous, self._last_time = self._last_time, now
        if previous is not None and now < previous:
            self.creep.reset()
            raise SafetyStop(f"clock fault: time went back from {previous} s to {now} s")
        return now

    def _outputs(self, raw: Any) -> dict[str, np.ndarray]:
        if not isinstance(raw, dict):
            raise SafetyStop(f"model output is not a dict ({type(raw).__name__})")
        out = {}
        for key in REQUIRED_OUTPUTS + ("prefer",):
            if key not in raw:
                if key == "prefer":
                    continue
                raise SafetyStop(f"model output lacks {key!r}")
            try:
                value = _to_numpy(raw[key])
            except (TypeError, ValueError) as exc:
                raise SafetyStop(f"model output {key!r} is not numeric: {exc}") from None
            if value.size == 0 or value.shape[0] != 1:
                raise SafetyStop(f"model output {key!r} has shape {value.shape}, expected batch 1")
            if not np.all(np.isfinite(value)):
                raise SafetyStop(f"model output {key!r} is not finite")
            out[key] = value[0]
        wp = out["waypoints"]
        if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 2:
            raise SafetyStop(f"model output 'waypoints' has shape {(1, *wp.shape)}, expected (1, N>=2, 2)")
        for key in ("alpha", "beta"):
            if out[key].shape != (2,):
                raise SafetyStop(f"model output {key!r} has shape {(1, *out[key].shape)}, expected (1, 2)")
            if np.any(out[key] <= 0):
                raise SafetyStop(f"model output {key!r} must be > 0 (Beta parameters), got {out[key]}")
        return out

    def _target(self, position: np.ndarray, compass: float) -> tuple[np.ndarray, np.ndarray, int]:
        """The route planner's target (world and ego frame) and command at ``position``; a
        position or target point beyond float32 (the network's input) stops the car."""
        if not np.all(np.abs(position) <= FLOAT32_MAX):
            raise SafetyStop(f"position {tuple(position.tolist())} is beyond the network's float32 range")
        target_global, command = self.planner.run_step(position)
        target_ego = global_to_ego(target_global, position, compass)
        if not np.all(np.abs(target_ego) <= FLOAT32_MAX):
            raise SafetyStop(
                f"target point {tuple(target_ego.tolist())} does not fit the network's float32 input "
                f"(position {tuple(position.tolist())})"
            )
        return target_global, target_ego, command

    def _step(self, r: SensorReadings, diagnostics: dict) -> Controls:
        cfg = self.cfg
        front, focus, speed, position, compass = self._check_readings(r)
        if len(self.planner) == 0:
            raise SafetyStop("no route set (call set_route)")
        target_global, target_ego, command = self._target(position, compass)
        diagnostics.update(
            position=tuple(position.tolist()),
            target_global=tuple(target_global.tolist()),
            target_point=tuple(float(v) for v in target_ego),
            command=command,
        )
        try:
            inputs = model_inputs(front, speed, target_ego, command, cfg, focus_rgb=focus)
        except ValueError as exc:
            raise SafetyStop(f"bad input: {exc}") from None
        batch = {k: v[None] for k, v in inputs.items()}
        try:
            raw = self.model(batch)
        except Exception as exc:
            raise SafetyStop(f"model raised {type(exc).__name__}: {exc}") from None
        out = self._outputs(raw)

        ctrl = decode_beta_action(out["alpha"], out["beta"], cfg.control.beta_decode)
        throttle, steer, brake, tracker_meta = self.tracker.step(out["waypoints"], speed, target_ego)
        traj = Controls(throttle, steer, brake)
        loss_c = float(out["pred_loss_control"].reshape(-1)[0])
        loss_w = float(out["pred_loss_waypoint"].reshape(-1)[0])
        # Prefer from the config's k_c, k_w, not the network's own output: a calibration
        # (calibrate-mixing) changes them in config.yaml without exporting the graph again
        prefer = prefer_from_losses(loss_c, loss_w, cfg.model.k_c, cfg.model.k_w)
        mixing, top = cfg.control.mixing, cfg.control.max_throttle
        if mixing == "dynamic":
            controls, info = mix_dynamic(ctrl, traj, prefer, top)
        elif mixing == "tcp":
            controls, info = mix_tcp(ctrl, traj, self.status.turning, cfg.control.tcp_alpha, top)
        else:
            controls, info = mix_one(ctrl, traj, mixing, top)
        creeping = self.creep.active(r.timestamp, speed)
        if creeping:
            controls = self.creep.apply(controls)
        diagnostics.update(
            waypoints=out["waypoints"].tolist(),
            pred_loss_control=loss_c,
            pred_loss_waypoint=loss_w,
            prefer=prefer,
            prefer_network=float(out["prefer"].reshape(-1)[0]) if "prefer" in out else None,
            control_weight=info["control_weight"],
            branch="creep" if creeping else info["branch"],
            turning=self.status.turning,
            ctrl=ctrl.as_dict(),
            traj=traj.as_dict(),
            tracker=tracker_meta,
            speed=speed,
        )
        return controls
