"""Plots of scoring summaries (matplotlib, Agg canvas: no display needed, no global backend)."""

from __future__ import annotations

from pathlib import Path

from efficientfuser.atomic import atomic_path
from efficientfuser.eval.records import INFRACTION_LABELS, PENALISED_KEYS

_SHORT_LABELS = {
    "collisions_pedestrian": "Pedestrian\ncollisions",
    "collisions_vehicle": "Vehicle\ncollisions",
    "collisions_layout": "Layout\ncollisions",
    "red_light": "Red light",
    "stop_infraction": "Stop sign",
    "outside_route_lanes": "Outside\nlanes",
}


def plot_infraction_penalties(summary: dict, out_png: str | Path, title: str | None = None) -> Path:
    """Bar chart of the penalty incurred per infraction kind (the paper's Figure 4).

    ``summary`` is :func:`efficientfuser.eval.scoring.summarize`'s output; each bar is the mean
    share of a route's score lost to that kind (``summary["penalties"]``).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    penalties = summary.get("penalties")
    if not isinstance(penalties, dict):
        raise ValueError(
            "plot_infraction_penalties: summary has no 'penalties' mapping (pass the output of scoring.summarize)"
        )
    keys = [k for k in PENALISED_KEYS if k in penalties]
    values = [float(penalties[k]) for k in keys]

    fig = Figure(figsize=(7.0, 3.6), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    bars = ax.bar(range(len(keys)), values, color="#4c72b0")
    ax.set_xticks(range(len(keys)))
    ax.set_xticklabels([_SHORT_LABELS.get(k, INFRACTION_LABELS.get(k, k)) for k in keys], fontsize=8)
    ax.set_ylabel("penalty incurred (mean share of score lost)")
    top = max(values + [0.0])
    ax.set_ylim(0.0, max(0.05, top * 1.25))
    for bar, value in zip(bars, values):
        ax.annotate(
            f"{value:.3f}",
            (bar.get_x() + bar.get_width() / 2, value),
            ha="center",
            va="bottom",
            fontsize=7,
            xytext=(0, 2),
            textcoords="offset points",
        )
    routes = summary.get("routes")
    ax.set_title(
        title
        or (
            f"Penalties incurred for infractions ({routes} routes)"
            if routes is not None
            else "Penalties incurred for infractions"
        )
    )
    fig.tight_layout()
    out = Path(out_png)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    return out
