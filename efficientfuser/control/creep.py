"""Creeping out of a stall: the agent-level unsticking TransFuser's leaderboard agent uses.

A network that sees one frame cannot tell when the car it waits for has passed, and imitation
teaches it that a car at rest stays at rest. After the car has stood still (speed below
``STAND_SPEED``) for ``control.creep_after_s`` seconds, :class:`Creep` asks for
``control.creep_for_s`` seconds of at least ``control.creep_throttle`` throttle and no brake,
with the policy's own steer; then the network drives again and the wait starts over when the
car stands again. ``creep_after_s = 0`` (the default) turns it off.
"""

from __future__ import annotations

from typing import Optional

from efficientfuser.control.mixing import Controls

STAND_SPEED = 0.1  # m/s: slower than this counts as standing


class Creep:
    def __init__(self, after_s: float, for_s: float, throttle: float):
        self.after_s, self.for_s, self.throttle = float(after_s), float(for_s), float(throttle)
        self.reset()

    def reset(self) -> None:
        self.standing_since: Optional[float] = None
        self.until: Optional[float] = None

    @property
    def enabled(self) -> bool:
        return self.after_s > 0

    def active(self, t: float, speed: float) -> bool:
        """Whether the car creeps at time ``t`` (s), moving at ``speed`` (m/s)."""
        if not self.enabled:
            return False
        if self.until is not None:
            if t < self.until:
                return True
            self.until = None
        if speed >= STAND_SPEED:
            self.standing_since = None
            return False
        if self.standing_since is None or t < self.standing_since:  # a clock that went back
            self.standing_since = t
        if t - self.standing_since >= self.after_s:
            self.standing_since, self.until = None, t + self.for_s
            return True
        return False

    def apply(self, controls: Controls) -> Controls:
        """``controls`` while creeping: the throttle raised to ``creep_throttle``, no brake."""
        return Controls(max(controls.throttle, self.throttle), controls.steer, 0.0)
