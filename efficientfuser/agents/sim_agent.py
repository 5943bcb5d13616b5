"""The embedded simulator's agent: a thin adapter from a sim observation to DrivingPolicy.

It hands the policy exactly what the CARLA agent hands it (camera images, speed, a GPS-like
north/east position, the compass, the route plan); the privileged part of the observation is
never read here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from efficientfuser.control.policy import DrivingPolicy, SensorReadings


class SimAgent:
    def __init__(self, policy: DrivingPolicy):
        self.policy = policy
        self.last_diagnostics: dict = {}

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, backend: Optional[str] = None, threads: Optional[int] = None
    ) -> SimAgent:
        return cls(DrivingPolicy.from_checkpoint(path, backend=backend, threads=threads))

    def reset(self) -> None:
        self.policy.reset()

    def set_route(self, route_points: list) -> None:
        self.policy.set_route([(tuple(p), int(c)) for p, c in route_points])

    def step(self, obs) -> tuple[float, float, float]:
        # every reading of a sim observation is taken at the observation's time
        stamps = {name: obs.timestamp for name in ("front_rgb", "focus_rgb", "speed", "position", "compass")}
        readings = SensorReadings(
            front_rgb=obs.front_rgb,
            focus_rgb=obs.focus_rgb,
            speed=obs.speed,
            gps=None,
            position=tuple(obs.position),
            compass=obs.compass,
            timestamp=obs.timestamp,
            stamps=stamps,
        )
        controls, self.last_diagnostics = self.policy.step(readings)
        return controls.throttle, controls.steer, controls.brake
