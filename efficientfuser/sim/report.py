"""A Markdown report of closed-loop runs: score table, infraction chart, a GIF of one route."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from efficientfuser.atomic import write_text


def score_table(summaries: dict[str, dict]) -> str:
    """Markdown table of the summaries; DS with its standard error over the routes driven."""
    lines = ["| policy | DS ± s.e. | RC | penalty | routes | vehicle collisions / km | red lights / km |",
             "|---|---|---|---|---|---|---|"]
    for name, s in summaries.items():
        per_km = s.get("infractions_per_km_pooled", {})
        se = s.get("driving_score_stderr")
        ds = f"{s['driving_score']:.1f}" + (f" ± {se:.1f}" if se is not None else "")
        lines.append(f"| {name} | {ds} | {s['route_completion']:.1f} | {s['infraction_penalty']:.3f} | "
                     f"{s['routes']} | {per_km.get('collisions_vehicle', 0.0):.2f} | {per_km.get('red_light', 0.0):.2f} |")
    return "\n".join(lines)


def route_gif(driver: str, checkpoint: Optional[str], out: Path, suite: str, route_index: int = 0) -> Path:
    """Drive one route of ``suite`` and save its front and focus images side by side as a GIF
    (the front alone when the focus view is cut from it)."""
    import imageio.v2 as imageio

    from efficientfuser.config import Config
    from efficientfuser.rig import camera_rig
    from efficientfuser.sim.commands import EvalJob, checkpoint_config, make_driver
    from efficientfuser.sim.suites import get_suite
    from efficientfuser.sim.world import SimWorld, run_episode

    cfg = checkpoint_config(checkpoint) if checkpoint else Config()
    job = EvalJob(driver, checkpoint, cfg.sim, None, agent=cfg.agent, rig=camera_rig(cfg))
    world = SimWorld(cfg.sim, cfg.agent, job.rig)
    try:
        result = run_episode(get_suite(suite)[route_index], make_driver(job), world=world, record_frames=True)
    finally:
        world.close()
    frames = [side_by_side(front, focus) for front, focus in result.frames[::2]]
    imageio.mimsave(out, frames, duration=0.2, loop=0)
    return out


def side_by_side(front: np.ndarray, focus: Optional[np.ndarray]) -> np.ndarray:
    """The front image, a 4-pixel gap and the focus image (top-aligned); the front alone when
    ``focus`` is None."""
    if focus is None:
        return front
    h = max(front.shape[0], focus.shape[0])
    pad = lambda im: np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)))
    return np.concatenate([pad(front), np.zeros((h, 4, 3), np.uint8), pad(focus)], axis=1)


def write_report(folder: Path, summaries: dict[str, dict], suite: str,
                 gif_driver: Optional[tuple[str, Optional[str]]] = None, notes: str = "") -> Path:
    from efficientfuser.eval.plots import plot_infraction_penalties

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    parts = [f"# Closed-loop results on `{suite}`", "", score_table(summaries), ""]
    for name, s in summaries.items():
        png = plot_infraction_penalties(s, folder / f"infractions_{name}.png", title=f"{name}: penalties incurred")
        parts += [f"![{name} infractions]({png.name})", ""]
    if gif_driver is not None:
        gif = route_gif(gif_driver[0], gif_driver[1], folder / "route.gif", suite)
        parts += [f"One route driven by `{gif_driver[0]}` (front | focus camera):", "", f"![route]({gif.name})", ""]
    if notes:
        parts += [notes, ""]
    path = folder / "report.md"
    write_text(path, "\n".join(parts))
    return path
