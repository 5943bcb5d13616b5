"""A driver for tests: replays fixed controls."""

from __future__ import annotations

from collections.abc import Sequence


class ScriptedDriver:
    """Replays a fixed list of controls (then holds the last one); for tests and probes."""

    def __init__(self, controls: Sequence[Sequence[float]]) -> None:
        self.controls = [tuple(float(v) for v in c) for c in controls]
        self.i = 0

    def reset(self) -> None:
        self.i = 0

    def set_route(self, route_points) -> None:
        pass

    def step(self, obs):
        c = self.controls[min(self.i, len(self.controls) - 1)]
        self.i += 1
        return c
