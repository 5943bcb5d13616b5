"""How a town looks to the cameras: the colours of its road, verge and markings, the marking
style, the sky, the haze and the sun, where its light poles stand, and the roadside boxes
(buildings and trees) along its roads.

``TownLook()`` is the look of the first maps (the ``classic`` town); :func:`draw_look` draws a
generated town's from its seed, every colour within a band around the classic one, so that each
town is a new place of the same kind of world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RGB = tuple[int, int, int]


@dataclass(frozen=True)
class TownLook:
    verge: RGB = (64, 120, 56)  # off the road
    road: RGB = (110, 110, 110)
    marking: RGB = (235, 235, 235)  # edge lines, stop lines
    centre_marking: RGB = (235, 235, 235)  # the line between the two directions
    kerb: RGB = (190, 185, 175)
    dash_m: float = 3.0  # the centre line's dashes and gaps (gap 0: a continuous line)
    gap_m: float = 3.0
    sky_top: RGB = (92, 140, 210)
    sky_horizon: RGB = (196, 212, 228)
    haze: RGB = (178, 190, 200)
    sun: tuple[float, float, float] = (0.35, -0.45, 0.82)  # world x, y, up (normalised where used)
    ambient: float = 0.55
    # the light pole, in the frame of the approach it controls: beyond the kerb of the road
    # straight ahead by pole_side_m, past the junction's far edge by pole_beyond_m
    pole_side_m: float = 1.5
    pole_beyond_m: float = 1.5

    @property
    def sun_direction(self) -> np.ndarray:
        v = np.asarray(self.sun, dtype=float)
        return v / np.linalg.norm(v)


@dataclass(frozen=True)
class Scenery:
    """A static box beside the road (highway-env world frame; heights in metres)."""

    center: tuple[float, float]
    heading: float
    length: float
    width: float
    z0: float
    z1: float
    color: RGB


def _jitter(rng: np.random.Generator, rgb: RGB, spread: float) -> RGB:
    scale = rng.uniform(1 - spread, 1 + spread)
    tint = rng.uniform(-spread, spread, 3) * 60
    return tuple(int(np.clip(c * scale + t, 0, 255)) for c, t in zip(rgb, tint))


VERGES: tuple[RGB, ...] = ((64, 120, 56), (92, 118, 60), (110, 104, 70), (70, 100, 70), (120, 120, 96))
CENTRE_MARKINGS: tuple[RGB, ...] = ((235, 235, 235), (230, 200, 60))


def draw_look(rng: np.random.Generator) -> TownLook:
    """A town's look: colours, marking style, sky and sun, and light-pole placement."""
    grey = int(rng.uniform(88, 132))
    dashed = rng.uniform() < 0.75
    sun = (float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.6, 0.6)), float(rng.uniform(0.6, 0.95)))
    return TownLook(
        verge=_jitter(rng, VERGES[int(rng.integers(len(VERGES)))], 0.1),
        road=(grey, grey, int(np.clip(grey + rng.uniform(-6, 8), 0, 255))),
        marking=_jitter(rng, (235, 235, 235), 0.04),
        centre_marking=CENTRE_MARKINGS[int(rng.integers(len(CENTRE_MARKINGS)))],
        kerb=_jitter(rng, (190, 185, 175), 0.08),
        dash_m=float(rng.uniform(2.0, 4.0)),
        gap_m=float(rng.uniform(2.0, 6.0)) if dashed else 0.0,
        sky_top=_jitter(rng, (92, 140, 210), 0.12),
        sky_horizon=_jitter(rng, (196, 212, 228), 0.06),
        haze=_jitter(rng, (178, 190, 200), 0.06),
        sun=sun,
        ambient=float(rng.uniform(0.45, 0.65)),
        pole_side_m=float(rng.uniform(1.0, 2.5)),
        pole_beyond_m=float(rng.uniform(0.8, 3.0)),
    )


BUILDINGS: tuple[RGB, ...] = ((170, 150, 130), (150, 150, 160), (190, 170, 140), (120, 100, 90), (200, 195, 185))
TRUNK, CROWNS = (90, 70, 50), ((50, 100, 45), (70, 115, 50), (40, 85, 50))


def draw_scenery(rng: np.random.Generator, center, heading: float, trees: float) -> list[Scenery]:
    """One roadside object at ``center``: a tree (probability ``trees``; a trunk and a crown) or
    a building (a box 6-14 m long, 4-12 m tall)."""
    x, y = float(center[0]), float(center[1])
    if rng.uniform() < trees:
        crown = CROWNS[int(rng.integers(len(CROWNS)))]
        size, top = float(rng.uniform(2.5, 4.5)), float(rng.uniform(5.0, 8.0))
        return [
            Scenery((x, y), heading, 0.5, 0.5, 0.0, top - size, TRUNK),
            Scenery((x, y), heading, size, size, top - size, top, crown),
        ]
    color = BUILDINGS[int(rng.integers(len(BUILDINGS)))]
    length, width = float(rng.uniform(6, 14)), float(rng.uniform(5, 9))
    return [Scenery((x, y), heading, length, width, 0.0, float(rng.uniform(4, 12)), color)]
