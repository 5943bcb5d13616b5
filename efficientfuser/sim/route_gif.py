"""One route driven with its camera frames kept, and those frames as a GIF (front | focus)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from efficientfuser.atomic import atomic_path
from efficientfuser.rig import camera_rig
from efficientfuser.sim.driver_factory import DriverSpec, make_driver
from efficientfuser.sim.suites import Route, get_suite
from efficientfuser.sim.world import EpisodeResult, SimWorld, run_episode


def recorded_drive(spec: DriverSpec, route: Route) -> EpisodeResult:
    """``route`` driven by ``spec``'s driver in its world, every step's (front, focus) images
    kept in ``frames``."""
    world = SimWorld(spec.cfg.sim, spec.cfg.agent, camera_rig(spec.cfg))
    try:
        return run_episode(route, make_driver(spec), world=world, record_frames=True)
    finally:
        world.close()


def side_by_side(front: np.ndarray, focus: Optional[np.ndarray]) -> np.ndarray:
    """The front image, a 4-pixel gap and the focus image (top-aligned); the front alone when
    ``focus`` is None."""
    if focus is None:
        return front
    h = max(front.shape[0], focus.shape[0])
    pad = lambda im: np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)))  # noqa: E731
    return np.concatenate([pad(front), np.zeros((h, 4, 3), np.uint8), pad(focus)], axis=1)


def route_gif(spec: DriverSpec, out: Path, suite: str, route_index: int = 0) -> Path:
    """Drive one route of ``suite`` and save its front and focus images side by side as a GIF
    (the front alone when the focus view is cut from it), every second step."""
    result = recorded_drive(spec, get_suite(suite)[route_index])
    return write_gif(out, [side_by_side(front, focus) for front, focus in result.frames[::2]], duration=0.2)


def write_gif(out: str | Path, frames: list[np.ndarray], duration: float) -> Path:
    """``frames`` as a looping GIF ``out``, ``duration`` seconds each, written atomically."""
    import imageio.v2 as imageio

    with atomic_path(out) as tmp:
        imageio.mimsave(tmp, frames, duration=duration, loop=0)  # GIF: by the suffix, kept
    return Path(out)


def write_png(out: str | Path, rgb: np.ndarray) -> Path:
    """The image ``rgb`` as the PNG file ``out``, written atomically."""
    from PIL import Image

    with atomic_path(out) as tmp:
        Image.fromarray(rgb).save(tmp, format="PNG")
    return Path(out)
