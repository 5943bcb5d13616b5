"""TCP's route planner: the next route point to aim for, and its navigation command.

Positions are local metres, x north and y east, as the data's measurements: a GPS reading
(lat, lon) in degrees becomes ``(lat * scale_lat, lon * scale_lon)`` with
``DataConfig.gps_scale`` (CARLA 0.9.10's GNSS origin is at lat = lon = 0).

Each step (TCP ``RoutePlanner.run_step``): walk the route from its second point while the
distance accumulated along the route stays within ``max_distance``; among those points, the
farthest one still within ``min_distance`` of the ego marks how many points to drop from the
front (the route always keeps two); the target is then the route's second point. A route of
one point returns that point.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from efficientfuser.road_option import road_option


def gps_to_local(lat: float, lon: float, gps_scale: Sequence[float]) -> np.ndarray:
    """(lat, lon) degrees -> (north, east) metres."""
    return np.array([float(lat) * gps_scale[0], float(lon) * gps_scale[1]], dtype=np.float64)


class RoutePlanner:
    def __init__(
        self, min_distance: float, max_distance: float, gps_scale: Sequence[float] = (111324.60662786, 111319.490945)
    ):
        if not 0 < min_distance < max_distance:
            raise ValueError(f"RoutePlanner: need 0 < min_distance < max_distance, got {min_distance}, {max_distance}")
        self.min_distance = float(min_distance)
        self.max_distance = float(max_distance)
        self.gps_scale = tuple(float(v) for v in gps_scale)
        self.route: deque[tuple[np.ndarray, int]] = deque()

    def set_route(self, route: Sequence[tuple[Sequence[float], Any]], gps: bool = False) -> None:
        """``route``: ((north, east) metres, or (lat, lon) degrees with ``gps``, command) pairs."""
        self.route.clear()
        for i, (point, command) in enumerate(route):
            p = np.asarray(point, dtype=np.float64).reshape(-1)
            if p.shape != (2,) or not np.all(np.isfinite(p)):
                raise ValueError(f"route point {i}: must be 2 finite numbers, got {point!r}")
            if gps:
                p = gps_to_local(p[0], p[1], self.gps_scale)
            self.route.append((p, road_option(command)))

    def __len__(self) -> int:
        return len(self.route)

    def run_step(self, position: Sequence[float]) -> tuple[np.ndarray, int]:
        """The target (north, east) and its command for the ego at ``position`` (north, east)."""
        if not self.route:
            raise RuntimeError("RoutePlanner.run_step: no route set (call set_route first)")
        if len(self.route) == 1:
            point, command = self.route[0]
            return point.copy(), command
        ego = np.asarray(position, dtype=np.float64).reshape(2)
        to_pop = 0
        farthest = -np.inf
        along = 0.0
        for i in range(1, len(self.route)):
            if along > self.max_distance:
                break
            along += float(np.linalg.norm(self.route[i][0] - self.route[i - 1][0]))
            distance = float(np.linalg.norm(self.route[i][0] - ego))
            if farthest < distance <= self.min_distance:
                farthest = distance
                to_pop = i
        for _ in range(to_pop):
            if len(self.route) > 2:
                self.route.popleft()
        point, command = self.route[1]
        return point.copy(), command
