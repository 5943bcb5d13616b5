"""A town seen from above: its road raster (the cameras' ground, in the town's look) with the
roadside objects' footprints, the light poles and the junction names, for ``sim render --town``
and the docs."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from efficientfuser.sim.topdown import RoadRaster
from efficientfuser.sim.towns import Town, get_map

POLE_MARK = (30, 30, 32)


def town_overview(town: Town, ppm: float = 2.0) -> Image.Image:
    """The town's maps side by side, north up, ``ppm`` pixels per metre."""
    panels = [_map_overview(name, ppm) for name in town.maps]
    width, height = sum(p.width for p in panels) + 10 * (len(panels) - 1), max(p.height for p in panels)
    out = Image.new("RGB", (width, height), (255, 255, 255))
    x = 0
    for p in panels:
        out.paste(p, (x, 0))
        x += p.width + 10
    return out


def _map_overview(name: str, ppm: float) -> Image.Image:
    road_map = get_map(name)
    raster = RoadRaster(road_map, ppm, details=True)
    image = Image.fromarray(raster.image)
    draw = ImageDraw.Draw(image)

    def px(p) -> tuple[float, float]:
        return ((float(p[0]) - raster.x0) * ppm, (float(p[1]) - raster.y0) * ppm)

    for s in road_map.scenery:
        c, h = np.asarray(s.center), s.heading
        f = np.array([np.cos(h), np.sin(h)]) * s.length / 2
        r = np.array([-np.sin(h), np.cos(h)]) * s.width / 2
        draw.polygon([px(c + f - r), px(c + f + r), px(c - f + r), px(c - f - r)], fill=tuple(s.color))
    for stop in road_map.stop_lines:
        x, y = px(stop.pole)
        draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=POLE_MARK)
    for junction, centre in road_map.junction_centers.items():
        draw.text(px(centre), junction, fill=(0, 0, 0))
    return image
