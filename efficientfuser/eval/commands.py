"""``efficientfuser score``: summarise leaderboard results files."""

from __future__ import annotations

import json as _json
from pathlib import Path
from typing import Optional

from efficientfuser.eval.records import INFRACTION_KEYS, INFRACTION_LABELS
from efficientfuser.eval.results import summarize_files


def format_table(summary: dict) -> str:
    """A plain-text table of a summary."""
    lines = [
        f"routes               {summary['routes']} ({summary['completed']} completed, "
        f"{summary['km_driven']:.3f} km driven)",
        f"driving score        {summary['driving_score']:.3f}",
        f"route completion     {summary['route_completion']:.3f}",
        f"infraction penalty   {summary['infraction_penalty']:.3f}",
        "",
        f"{'infraction':30s} {'count':>6s} {'per km (LB)':>12s} {'per km (pooled)':>16s} {'penalty':>8s}",
    ]
    for key in INFRACTION_KEYS:
        penalty = summary["penalties"].get(key)
        lines.append(
            f"{INFRACTION_LABELS[key]:30s} {summary['infraction_counts'][key]:6d} "
            f"{summary['infractions_per_km'][key]:12.3f} "
            f"{summary['infractions_per_km_pooled'][key]:16.3f} "
            f"{'' if penalty is None else f'{penalty:.3f}':>8s}"
        )
    return "\n".join(lines)


def score_command(files: list[Path], json: bool = False, plot: Optional[Path] = None) -> int:
    """Summarise leaderboard 1.0 results JSON files (several: shards or repetitions, merged).

    Prints driving score, route completion, infraction penalty (means over all records),
    the infraction counts and infractions per km (the leaderboard's definition, and the pooled
    total/km), and the mean penalty incurred per infraction kind. --json prints the summary as
    a JSON object; --plot PNG writes the penalty bar chart.
    """
    summary = summarize_files(files)
    if plot is not None:
        from efficientfuser.eval.plots import plot_infraction_penalties

        summary["plot"] = str(plot_infraction_penalties(summary, plot))
    if json:
        print(_json.dumps(summary, indent=2, sort_keys=True))
    else:
        print(format_table(summary))
        if plot is not None:
            print(f"\nplot written to {summary['plot']}")
    return 0
