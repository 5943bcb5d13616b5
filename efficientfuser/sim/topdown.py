"""Ego-centred, heading-up top-down views (RGB uint8), drawn without highway-env's viewer.

The static road is rasterised once per (map, pixels-per-metre) with pygame in the map's look
(``RoadMap.look``: the verge, the road, its markings; the classic look is green, grey and
white); each frame samples that raster along the ego's axes with
numpy (nearest neighbour) and fills the vehicles' rectangles on top. Rows run from ahead (top)
to behind (bottom), columns from the ego's left to its right, so the ego drives "up".
"""

from __future__ import annotations

import os
from functools import lru_cache

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
if os.environ.get("SDL_VIDEODRIVER") == "dummy":  # "dummy" renders black frames
    os.environ["SDL_VIDEODRIVER"] = "offscreen"
import pygame  # noqa: E402
from highway_env.road.lane import LineType  # noqa: E402

from efficientfuser.sim.maps import RoadMap  # noqa: E402
from efficientfuser.sim.town_look import TownLook  # noqa: E402
from efficientfuser.sim.towns import get_map  # noqa: E402

OFFROAD, ROAD, MARKING = TownLook().verge, TownLook().road, TownLook().marking  # the classic look
EGO = (40, 90, 230)
OTHER = (235, 190, 40)
TRAIL = (150, 125, 45)  # where the other vehicles were (SimConfig.trail_s)
CRASHED = (220, 40, 40)
KERB_M = 0.4
STOP_LINE_M = 0.5  # width of a stop line's white band


class RoadRaster:
    """The map drawn world-aligned at ``ppm`` pixels per metre; ``image[row, col]`` with
    row = (y - y0) * ppm, col = (x - x0) * ppm in highway-env world coordinates. ``details``
    (the cameras' ground) adds kerbs along the road's edges and round the roundabout islands,
    and the stop lines of the signalised approaches."""

    def __init__(self, road_map: RoadMap, ppm: float, details: bool = False) -> None:
        self.ppm = float(ppm)
        x0, y0, x1, y1 = road_map.bounds(margin=60.0)
        self.x0, self.y0 = x0, y0
        w, h = int(np.ceil((x1 - x0) * ppm)), int(np.ceil((y1 - y0) * ppm))
        look = self.look = road_map.look
        surf = pygame.Surface((w, h))
        surf.fill(look.verge)
        lanes = road_map.network.lanes_list()
        if details:  # under the road, so that where lanes meet the road covers them
            self._draw_kerbs(surf, lanes, look.kerb)
        for lane in lanes:
            ss = np.linspace(0.0, lane.length, max(2, int(lane.length / 0.5) + 2))
            half = lane.width_at(0) / 2
            left = [self._px(lane.position(s, -half)) for s in ss]
            right = [self._px(lane.position(s, half)) for s in ss]
            pygame.draw.polygon(surf, look.road, left + right[::-1])
        for c, r_in, _ in road_map.junction_discs:  # keep roundabout islands off-road
            pygame.draw.circle(surf, look.verge, self._px(c), r_in * ppm)
            if details:
                pygame.draw.circle(surf, look.kerb, self._px(c), r_in * ppm, max(1, int(round(KERB_M * ppm))))
        lw = max(1, int(round(0.15 * ppm)))
        for lane in lanes:
            half = lane.width_at(0) / 2
            for side, kind in zip((-half, half), lane.line_types):
                self._draw_line(surf, lane, side, kind, look, lw)
        if details:
            for stop in road_map.stop_lines:
                half = stop.half_span
                side = np.array([-stop.direction[1], stop.direction[0]])
                back = stop.point - stop.direction * STOP_LINE_M / 2
                pygame.draw.line(
                    surf,
                    look.marking,
                    self._px(back - side * half),
                    self._px(back + side * half),
                    max(1, int(round(STOP_LINE_M * ppm))),
                )
        self.image = np.ascontiguousarray(pygame.surfarray.array3d(surf).swapaxes(0, 1))
        self.height, self.width = self.image.shape[:2]

    def _draw_line(self, surf, lane, side: float, kind, look: TownLook, lw: int) -> None:
        """One side line of ``lane``: continuous (an edge), or striped (the centre line: dashes
        of the look, continuous where its gap is 0)."""
        if kind == LineType.CONTINUOUS or (kind == LineType.STRIPED and look.gap_m <= 0):
            color = look.marking if kind == LineType.CONTINUOUS else look.centre_marking
            ss = np.linspace(0.0, lane.length, max(2, int(lane.length) + 2))
            pygame.draw.lines(surf, color, False, [self._px(lane.position(s, side)) for s in ss], lw)
        elif kind == LineType.STRIPED:
            for s in np.arange(0.0, lane.length - 1.0, look.dash_m + look.gap_m):
                a = self._px(lane.position(s, side))
                b = self._px(lane.position(min(s + look.dash_m, lane.length), side))
                pygame.draw.line(surf, look.centre_marking, a, b, lw)

    def _draw_kerbs(self, surf, lanes, color) -> None:
        """A kerb band just outside both edges of every lane (the road drawn afterwards covers
        it where lanes meet)."""
        width = max(1, int(round(KERB_M * self.ppm)))
        for lane in lanes:
            half = lane.width_at(0) / 2 + KERB_M / 2
            ss = np.linspace(0.0, lane.length, max(2, int(lane.length) + 2))
            for side in (-half, half):
                pygame.draw.lines(surf, color, False, [self._px(lane.position(s, side)) for s in ss], width)

    def _px(self, p) -> tuple[float, float]:
        return ((float(p[0]) - self.x0) * self.ppm, (float(p[1]) - self.y0) * self.ppm)


@lru_cache(maxsize=16)
def get_raster(map_name: str, ppm: float, details: bool = False) -> RoadRaster:
    return RoadRaster(get_map(map_name), ppm, details)


class View:
    """One ego-up view: ``size`` (H, W) pixels covering ``range_m`` metres vertically, centred
    ``ahead_m`` in front of the ego."""

    def __init__(self, size: tuple[int, int], range_m: float, ahead_m: float) -> None:
        self.h, self.w = int(size[0]), int(size[1])
        self.ppm = self.h / float(range_m)
        self.ahead = float(ahead_m)
        rows = np.arange(self.h) + 0.5
        cols = np.arange(self.w) + 0.5
        self.fwd = (self.ahead + (self.h / 2 - rows) / self.ppm)[:, None] * np.ones((1, self.w))
        self.right = np.ones((self.h, 1)) * ((cols - self.w / 2) / self.ppm)[None, :]

    def to_pixels(self, pts, ego_xy, heading) -> np.ndarray:
        """World points (..., 2) -> (col, row) float pixel coordinates."""
        d = np.asarray(pts, dtype=float) - np.asarray(ego_xy, dtype=float)
        c, s = np.cos(heading), np.sin(heading)
        fwd = d[..., 0] * c + d[..., 1] * s
        right = -d[..., 0] * s + d[..., 1] * c
        col = right * self.ppm + self.w / 2
        row = (self.ahead - fwd) * self.ppm + self.h / 2
        return np.stack([col, row], axis=-1)

    def render(self, raster: RoadRaster, ego_xy, heading: float, boxes) -> np.ndarray:
        c, s = np.cos(heading), np.sin(heading)
        wx = ego_xy[0] + self.fwd * c - self.right * s
        wy = ego_xy[1] + self.fwd * s + self.right * c
        ci = ((wx - raster.x0) * raster.ppm).astype(np.int32)
        ri = ((wy - raster.y0) * raster.ppm).astype(np.int32)
        np.clip(ci, 0, raster.width - 1, out=ci)
        np.clip(ri, 0, raster.height - 1, out=ri)
        img = raster.image[ri, ci]
        for corners, color in boxes:
            _fill_convex(img, self.to_pixels(corners, ego_xy, heading), color)
        return img


def vehicle_corners(position, heading: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    f = np.array([c, s]) * length / 2
    r = np.array([-s, c]) * width / 2
    p = np.asarray(position, dtype=float)
    return np.array([p + f - r, p + f + r, p - f + r, p - f - r])


def _fill_convex(img: np.ndarray, poly: np.ndarray, color) -> None:
    """Fill a convex polygon given in (col, row) pixel coordinates (pixel centres inside)."""
    h, w = img.shape[:2]
    c0, r0 = np.floor(poly.min(0)).astype(int)
    c1, r1 = np.ceil(poly.max(0)).astype(int)
    c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w - 1), min(r1, h - 1)
    if c0 > c1 or r0 > r1:
        return
    cc, rr = np.meshgrid(np.arange(c0, c1 + 1) + 0.5, np.arange(r0, r1 + 1) + 0.5)
    inside_pos = np.ones(cc.shape, dtype=bool)
    inside_neg = np.ones(cc.shape, dtype=bool)
    n = len(poly)
    for i in range(n):
        (xa, ya), (xb, yb) = poly[i], poly[(i + 1) % n]
        cross = (xb - xa) * (rr - ya) - (yb - ya) * (cc - xa)
        inside_pos &= cross >= 0
        inside_neg &= cross <= 0
    mask = inside_pos | inside_neg
    img[r0 : r1 + 1, c0 : c1 + 1][mask] = color
