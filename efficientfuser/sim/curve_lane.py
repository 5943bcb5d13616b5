"""A lane along a cubic Bezier curve, for the generated towns' curved roads and the turns of
junctions whose arms meet at any angle.

The curve from ``start`` (heading ``start_heading``) to ``end`` (heading ``end_heading``) has its
inner control points ``handle`` x the chord length along those headings; it is sampled densely
(``STEP`` m) and parametrised by arc length, so ``position``, ``heading_at`` and
``local_coordinates`` follow highway-env's lane conventions: longitudinal s in metres from the
start, lateral positive to the right of travel (the screen's clockwise side), and straight
extrapolation past either end.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import AbstractLane, LineType


class CurveLane(AbstractLane):
    STEP = 0.5  # m between the samples of the centre line

    def __init__(
        self,
        start,
        start_heading: float,
        end,
        end_heading: float,
        handle: float = 0.39,
        width: float = AbstractLane.DEFAULT_WIDTH,
        line_types: tuple[LineType, LineType] = (LineType.NONE, LineType.NONE),
        priority: int = 0,
        speed_limit: float = 20.0,
    ) -> None:
        p0, p3 = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        reach = handle * float(np.linalg.norm(p3 - p0))
        p1 = p0 + reach * np.array([np.cos(start_heading), np.sin(start_heading)])
        p2 = p3 - reach * np.array([np.cos(end_heading), np.sin(end_heading)])
        t = np.linspace(0.0, 1.0, 400)[:, None]
        dense = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3  # (400, 2)
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))]
        self.length = float(arc[-1])
        n = max(2, int(np.ceil(self.length / self.STEP)) + 1)
        self.s = np.linspace(0.0, self.length, n)  # (n,)
        self.points = np.stack([np.interp(self.s, arc, dense[:, 0]), np.interp(self.s, arc, dense[:, 1])], 1)
        seg = np.diff(self.points, axis=0)  # (n - 1, 2)
        self.seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
        self.seg_dir = seg / self.seg_len[:, None]
        self.headings = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))  # (n - 1,) per segment
        self.start_heading, self.end_heading = float(start_heading), float(end_heading)
        self.width = float(width)
        self.line_types = list(line_types)
        self.priority, self.speed_limit, self.forbidden = priority, speed_limit, False

    def _segment(self, longitudinal: float) -> int:
        return int(np.clip(np.searchsorted(self.s, longitudinal, side="right") - 1, 0, len(self.seg_len) - 1))

    def position(self, longitudinal: float, lateral: float) -> np.ndarray:
        i = self._segment(longitudinal)
        d = self.seg_dir[i]
        centre = self.points[i] + d * (float(longitudinal) - self.s[i])
        return centre + float(lateral) * np.array([-d[1], d[0]])

    def heading_at(self, longitudinal: float) -> float:
        if longitudinal <= 0:
            return float(self.headings[0])
        if longitudinal >= self.length:
            return float(self.headings[-1])
        mids = (self.s[:-1] + self.s[1:]) / 2
        return float(np.interp(longitudinal, mids, self.headings))

    def width_at(self, longitudinal: float) -> float:
        return self.width

    def local_coordinates(self, position) -> tuple[float, float]:
        """(s, lateral) of ``position`` from its nearest segment; before the start or past the
        end, along the first or last segment's line."""
        rel = np.asarray(position, dtype=float)[:2] - self.points[:-1]  # (n - 1, 2)
        along = (rel * self.seg_dir).sum(1)
        clamped = np.clip(along, 0.0, self.seg_len)
        off = rel - self.seg_dir * clamped[:, None]
        i = int(np.argmin((off * off).sum(1)))
        t = float(along[i]) if i in (0, len(self.seg_len) - 1) else float(clamped[i])
        if i == 0:
            t = min(t, float(self.seg_len[0]))
        if i == len(self.seg_len) - 1:
            t = max(t, 0.0)
        d = self.seg_dir[i]
        lateral = float(rel[i, 0] * -d[1] + rel[i, 1] * d[0])
        return float(self.s[i] + t), lateral

    def to_config(self) -> dict:
        return {
            "class_name": type(self).__name__,
            "config": {
                "start": self.points[0].tolist(),
                "end": self.points[-1].tolist(),
                "width": self.width,
                "priority": self.priority,
            },
        }
