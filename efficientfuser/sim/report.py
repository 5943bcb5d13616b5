"""A Markdown report of closed-loop runs: score table, infraction chart, a GIF of one route."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from efficientfuser.atomic import write_text
from efficientfuser.eval.plots import plot_infraction_penalties
from efficientfuser.sim.driver_factory import DriverSpec
from efficientfuser.sim.route_gif import route_gif


def score_table(summaries: dict[str, dict]) -> str:
    """Markdown table of the summaries; DS with its standard error over the routes driven."""
    lines = [
        "| policy | DS ± s.e. | RC | penalty | routes | vehicle collisions / km | red lights / km |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in summaries.items():
        per_km = s.get("infractions_per_km_pooled", {})
        se = s.get("driving_score_stderr")
        ds = f"{s['driving_score']:.1f}" + (f" ± {se:.1f}" if se is not None else "")
        lines.append(
            f"| {name} | {ds} | {s['route_completion']:.1f} | {s['infraction_penalty']:.3f} | "
            f"{s['routes']} | {per_km.get('collisions_vehicle', 0.0):.2f} | {per_km.get('red_light', 0.0):.2f} |"
        )
    return "\n".join(lines)


def write_report(
    folder: Path, summaries: dict[str, dict], suite: str, gif_driver: Optional[DriverSpec] = None, notes: str = ""
) -> Path:
    """``folder/report.md``: the score table, each policy's infraction chart and, with
    ``gif_driver``, a GIF of the suite's first route driven by it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    parts = [f"# Closed-loop results on `{suite}`", "", score_table(summaries), ""]
    for name, s in summaries.items():
        png = plot_infraction_penalties(s, folder / f"infractions_{name}.png", title=f"{name}: penalties incurred")
        parts += [f"![{name} infractions]({png.name})", ""]
    if gif_driver is not None:
        gif = route_gif(gif_driver, folder / "route.gif", suite)
        parts += [f"One route driven by `{gif_driver.name}` (front | focus camera):", "", f"![route]({gif.name})", ""]
    if notes:
        parts += [notes, ""]
    path = folder / "report.md"
    write_text(path, "\n".join(parts))
    return path
