"""highway-env's road network with a bounding box per lane, for the simulator's frequent
closest-lane and on-lane queries."""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import RoadNetwork

LaneIndex = tuple[str, str, int]


class FastRoadNetwork(RoadNetwork):
    """``RoadNetwork`` with a bounding box per lane (its centre line), for two exact shortcuts:

    * the closest-lane query keeps only the lanes whose box, inflated by ``MARGIN``, holds the
      position (a lane outside it is farther, in highway-env's lane distance, which is at least
      the Euclidean distance, than the margin);
    * :meth:`near_lane` says whether a position can be on a lane in ``AbstractLane.on_lane``'s
      sense with its margin of 1 m (within half the width + 1 m of the centre line, at most a
      vehicle length past either end): what ``TrafficRoad.neighbour_vehicles`` tests first."""

    MARGIN = 6.0

    def __init__(self) -> None:
        super().__init__()
        self._index = None

    def add_lane(self, _from: str, _to: str, lane: AbstractLane) -> None:
        super().add_lane(_from, _to, lane)
        self._index = None

    def _build_index(self) -> None:
        indexes, lanes, boxes, near = [], [], [], {}
        for _from, to_dict in self.graph.items():
            for _to, lane_list in to_dict.items():
                for _id, lane in enumerate(lane_list):
                    s = np.linspace(0.0, lane.length, max(2, int(lane.length) + 2))
                    pts = np.array([lane.position(v, 0.0) for v in s])
                    lo, hi = pts.min(0), pts.max(0)
                    indexes.append((_from, _to, _id))
                    lanes.append(lane)
                    boxes.append((lo[0], lo[1], hi[0], hi[1]))
                    # on_lane: |lateral| <= width / 2 + 1 and a vehicle length past the ends;
                    # + 1 m for the samples' chords
                    pad = lane.width_at(0) / 2 + 2.0 + lane.VEHICLE_LENGTH
                    near[(_from, _to, _id)] = (lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad)
        boxes = np.array(boxes, dtype=float).reshape(-1, 4) + np.array([-1, -1, 1, 1]) * self.MARGIN
        self._index = (indexes, lanes, boxes, near)

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        if self._index is None:
            self._build_index()
        indexes, lanes, boxes, _ = self._index
        x, y = float(position[0]), float(position[1])
        inside = np.nonzero((boxes[:, 0] <= x) & (x <= boxes[:, 2]) & (boxes[:, 1] <= y) & (y <= boxes[:, 3]))[0]
        best, best_d = None, np.inf
        for i in inside:
            d = lanes[i].distance_with_heading(position, heading)
            if d < best_d:
                best, best_d = i, d
        if best is None or best_d > self.MARGIN:
            return super().get_closest_lane_index(position, heading)
        return indexes[best]

    def near_lane(self, lane_index: LaneIndex) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): a position outside this box is on no part of the lane."""
        if self._index is None:
            self._build_index()
        return self._index[3][tuple(lane_index)]
