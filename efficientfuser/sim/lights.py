"""Traffic lights of the signalised junctions (``RoadMap.signalised``, their approaches'
``RoadMap.stop_lines``).

Each junction cycles two phase groups, the approaches of arms 0 and 2 and those of arms 1 and
3: group 0 green, yellow, all red, then group 1 green, yellow, all red. The green and all-red
times and the offset into the cycle are drawn per junction from ``sim.lights`` and the route's
seed, so a route's lights are fixed; ``Signals.state(stop, t)`` is a pure function of the time.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from efficientfuser.config.sim import LightParams
from efficientfuser.sim.maps import RoadMap, StopLine

GREEN, YELLOW, RED = "green", "yellow", "red"

# the point of a car's tail whose crossing of a stop line is the crossing: leaderboard 1.0 tests
# the segment from 0.8 to 1.0 half lengths + 1 m behind the centre; at 5 Hz a step can jump that
# segment, so the monitor follows the point in its middle from step to step
TAIL_HALF_LENGTHS, TAIL_EXTRA_M = 0.9, 0.5


def tail_offset(length: float) -> float:
    """Metres from a car's centre back to the point whose crossing of a stop line counts."""
    return TAIL_HALF_LENGTHS * length / 2 + TAIL_EXTRA_M


@dataclass(frozen=True)
class SignalTiming:
    """One junction's cycle: ``green[g]`` s for group g, then ``yellow`` s, then ``all_red`` s,
    starting ``offset`` s into the cycle at t = 0."""

    green: tuple[float, float]
    yellow: float
    all_red: float
    offset: float

    @property
    def cycle(self) -> float:
        return self.green[0] + self.green[1] + 2 * (self.yellow + self.all_red)

    def state(self, group: int, t: float) -> str:
        u = (float(t) + self.offset) % self.cycle
        start = 0.0 if group == 0 else self.green[0] + self.yellow + self.all_red
        into = u - start
        if 0.0 <= into < self.green[group]:
            return GREEN
        if self.green[group] <= into < self.green[group] + self.yellow:
            return YELLOW
        return RED


def draw_timing(params: LightParams, rng: np.random.Generator, green_scale: float = 1.0) -> SignalTiming:
    """A junction's cycle from ``params``' ranges, its green times x ``green_scale`` (the town's)."""
    green = tuple(float(rng.uniform(*params.green_s)) * green_scale for _ in range(2))
    yellow, all_red = float(params.yellow_s), float(rng.uniform(*params.all_red_s))
    cycle = green[0] + green[1] + 2 * (yellow + all_red)
    return SignalTiming(green, yellow, all_red, float(rng.uniform(0.0, cycle)))


class Signals:
    """The lights of one route: a timing per signalised junction of ``road_map``, drawn from
    ``params`` with a generator seeded by (``seed``, the junction's name), the greens scaled by
    the map's ``green_scale``."""

    def __init__(self, road_map: RoadMap, params: LightParams, seed: int) -> None:
        self.road_map, self.params = road_map, params
        self.timing = {
            j: draw_timing(params, np.random.default_rng([int(seed), zlib.crc32(j.encode())]), road_map.green_scale)
            for j in road_map.signalised
        }

    @property
    def stop_lines(self) -> list[StopLine]:
        return self.road_map.stop_lines

    def state(self, stop: StopLine, t: float) -> str:
        return self.timing[stop.junction].state(stop.group, t)

    def stop_ahead(self, lane_index) -> StopLine | None:
        """The stop line at the end of ``lane_index``, if that lane is a signalised approach."""
        return self.road_map.stop_line_of(lane_index)
