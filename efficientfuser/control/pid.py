"""TCP's waypoint tracker: two windowed PID controllers driving towards predicted waypoints.

Frame: the project's ego frame, x forward and y left, in metres (TCP works in a frame whose
component 0 is lateral-right and component 1 forward; the laws below are TCP's, rewritten for
our frame). CARLA's steer is positive to the right, so a point on the left (y > 0) steers
negative.

The laws (TCP ``control_pid``), with the gains and thresholds of :class:`ControlConfig`:

* desired speed = mean length of the segments between consecutive waypoints / waypoint_dt
  (the ego origin is not a segment end);
* aim point: for each consecutive pair, the norm of the pair's midpoint; the aim is the FIRST
  waypoint of the pair whose midpoint norm is closest to ``aim_dist``;
* angles are ``degrees(pi/2 - atan2(forward, right)) / 90``: 0 straight ahead, +1 at 90 deg to
  the right, -1 at 90 deg to the left (points behind the car wrap as in TCP);
* the target point replaces the aim point when its angle is smaller than the aim's, or when it
  disagrees with the last waypoint segment's heading by more than ``angle_thresh`` while it is
  less than ``dist_thresh`` ahead (TCP: "use target point if it has a smaller angle or if
  error is large"; note the config comment's "close in angle" reads the other way);
* steer = clip(turn PID(angle), -1, 1);
* brake when desired speed < ``brake_speed`` or speed / desired > ``brake_ratio``;
* throttle = clip(speed PID(clip(desired - speed, 0, clip_delta)), 0, max_throttle), 0 when
  braking.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from efficientfuser.config import ControlConfig


@dataclass
class PIDController:
    """TCP's PID: the integral is the mean of the last ``n`` errors (the window starts full of
    zeros), the derivative the difference of the last two."""

    k_p: float = 1.0
    k_i: float = 0.0
    k_d: float = 0.0
    n: int = 20
    _window: deque = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"PIDController: window n must be >= 1, got {self.n}")
        self.reset()

    def reset(self) -> None:
        self._window = deque([0.0] * self.n, maxlen=self.n)

    def step(self, error: float) -> float:
        self._window.append(float(error))
        if len(self._window) >= 2:
            integral = sum(self._window) / len(self._window)
            derivative = self._window[-1] - self._window[-2]
        else:
            integral = derivative = 0.0
        return self.k_p * error + self.k_i * integral + self.k_d * derivative


def heading_angle(point_xy: Sequence[float]) -> float:
    """TCP's normalised angle of a point in the ego frame (x forward, y left): 0 ahead,
    +1 at 90 degrees right, -1 at 90 degrees left."""
    forward, right = float(point_xy[0]), -float(point_xy[1])
    return math.degrees(math.pi / 2 - math.atan2(forward, right)) / 90.0


def desired_speed(waypoints: np.ndarray, waypoint_dt: float) -> float:
    """Mean segment length of consecutive waypoints divided by their time step (m/s)."""
    wp = np.asarray(waypoints, dtype=np.float64)
    if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) < 2:
        raise ValueError(f"waypoints must be (N>=2, 2), got shape {wp.shape}")
    return float(np.linalg.norm(np.diff(wp, axis=0), axis=1).mean() / waypoint_dt)


def aim_point(waypoints: np.ndarray, aim_dist: float) -> np.ndarray:
    """The first waypoint of the consecutive pair whose midpoint norm is closest to aim_dist
    (ties keep the earlier pair)."""
    wp = np.asarray(waypoints, dtype=np.float64)
    mid_norms = np.linalg.norm((wp[1:] + wp[:-1]) / 2.0, axis=1)
    best = int(np.argmin(np.abs(aim_dist - mid_norms)))
    return wp[best]


class WaypointTracker:
    """TCP's tracker with the gains of ``ControlConfig``; keeps the PID windows between steps."""

    def __init__(self, cfg: ControlConfig):
        self.cfg = cfg
        self.turn = PIDController(cfg.turn_kp, cfg.turn_ki, cfg.turn_kd, cfg.turn_window)
        self.speed = PIDController(cfg.speed_kp, cfg.speed_ki, cfg.speed_kd, cfg.speed_window)

    def reset(self) -> None:
        self.turn.reset()
        self.speed.reset()

    def step(
        self, waypoints: np.ndarray, speed: float, target_point: Sequence[float]
    ) -> tuple[float, float, float, dict]:
        """(throttle, steer, brake, metadata) for waypoints (N, 2) and the target point, both
        in the ego frame (x forward, y left, m), at ``speed`` m/s. Brake is 0 or 1."""
        cfg = self.cfg
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        target = np.asarray(target_point, dtype=np.float64).reshape(2)
        want = desired_speed(wp, cfg.waypoint_dt)
        aim = aim_point(wp, cfg.aim_dist)

        angle = heading_angle(aim)
        angle_last = heading_angle(wp[-1] - wp[-2])
        angle_target = heading_angle(target)
        use_target = cfg.target_fallback and (
            abs(angle_target) < abs(angle)
            or (abs(angle_target - angle_last) > cfg.angle_thresh and target[0] < cfg.dist_thresh)
        )
        angle_final = angle_target if use_target else angle

        steer = float(np.clip(self.turn.step(angle_final), -1.0, 1.0))
        brake = want < cfg.brake_speed or (speed / want if want > 0 else math.inf) > cfg.brake_ratio
        delta = float(np.clip(want - speed, 0.0, cfg.clip_delta))
        throttle = float(np.clip(self.speed.step(delta), 0.0, cfg.max_throttle))
        if brake:
            throttle = 0.0
        metadata = {
            "desired_speed": want,
            "aim": tuple(float(v) for v in aim),
            "target": tuple(float(v) for v in target),
            "angle": angle,
            "angle_last": angle_last,
            "angle_target": angle_target,
            "angle_final": angle_final,
            "use_target": bool(use_target),
            "delta": delta,
            "speed": float(speed),
        }
        return throttle, steer, float(brake), metadata
