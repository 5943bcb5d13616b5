"""``efficientfuser score``: summarise leaderboard results files."""

from __future__ import annotations

import json as _json
import sys
from pathlib import Path
from typing import Optional

from efficientfuser.errors import CommandError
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


def score_command(
    files: list[Path],
    json: bool = False,
    plot: Optional[Path] = None,
    bench2drive: bool = False,
    metric_dir: Optional[Path] = None,
    routes: Optional[Path] = None,
) -> int:
    """Summarise leaderboard 1.0 results JSON files (several: shards or repetitions, merged).

    Prints driving score, route completion, infraction penalty (means over all records),
    the infraction counts and infractions per km (the leaderboard's definition, and the pooled
    total/km), and the mean penalty incurred per infraction kind. --json prints the summary as
    a JSON object; --plot PNG writes the penalty bar chart.

    With --bench2drive, the one path is a folder of Bench2Drive (leaderboard 2.0) result shards:
    their records are merged (written to FOLDER/merged.json) and scored as Bench2Drive's tools
    score them, in percent: driving_score, success_rate, efficiency, comfort (with --metric-dir
    DIR: DIR/<save_name>/metric_info.json of every record) and ability (with --routes XML:
    bench2drive220.xml or bench2drive_0.0.4_val.xml). See docs/bench2drive.md.
    """
    if bench2drive:
        return _score_bench2drive(files, json, plot, metric_dir, routes)
    for flag, value in (("--metric-dir", metric_dir), ("--routes", routes)):
        if value is not None:
            raise CommandError(f"{flag}: only with --bench2drive")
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


def _score_bench2drive(
    paths: list[Path], json: bool, plot: Optional[Path], metric_dir: Optional[Path], routes: Optional[Path]
) -> int:
    """``score --bench2drive FOLDER``: the warnings on stderr, the scores as a table or JSON."""
    from efficientfuser.eval import b2d_results
    from efficientfuser.eval import bench2drive_scores as b2d

    if len(paths) != 1:
        raise CommandError(f"--bench2drive: give one folder of result shards, got {len(paths)} paths")
    if plot is not None:
        raise CommandError("--plot: leaderboard 1.0 results only, not with --bench2drive")
    results = b2d_results.read_folder(paths[0])
    junction = b2d.carla_junction_completion() if routes is not None else None
    summary = b2d.bench2drive_summary(results, metric_dir=metric_dir, routes=routes, junction=junction)
    summary["merged_file"] = str(b2d.write_merged(results))
    for line in summary["warnings"]:
        print(f"warning: {line}", file=sys.stderr)
    if json:
        print(_json.dumps(summary, indent=2, sort_keys=True))
    else:
        print(b2d.format_bench2drive(summary))
        print(f"\nmerged records written to {summary['merged_file']}")
    return 0
