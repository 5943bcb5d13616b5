"""``efficientfuser sim towns`` and ``sim suites``: the simulator's towns with their splits, and
the route suites with the split and towns of each."""

from __future__ import annotations

import io
import json as jsonlib
from pathlib import Path
from typing import Optional

from efficientfuser.atomic import write_bytes
from efficientfuser.sim.suites import describe_suites
from efficientfuser.sim.towns import TOWNS, Town, describe_town


def towns_command(json: bool = False, pictures: Optional[Path] = None) -> int:
    """List the towns: name, split (train, val or test), junctions by kind, traffic lights.
    The network is trained in the train towns, choices are made in the val town, and the test
    town is driven only to report. --pictures DIR writes each town's overview, DIR/<town>.png."""
    towns = [describe_town(t) for t in TOWNS]
    if pictures is not None:
        write_pictures(Path(pictures))
    if json:
        print(jsonlib.dumps(towns, indent=2))
        return 0
    print(f"{'town':<10} {'split':<6} {'junctions':>9} {'lights':>6}  kinds")
    for t in towns:
        kinds = ", ".join(f"{n} {k}" for k, n in t["junction_kinds"].items())
        print(f"{t['name']:<10} {t['split']:<6} {t['junctions']:>9} {t['lights']:>6}  {kinds}")
    return 0


def write_pictures(folder: Path) -> None:
    for town in TOWNS:
        write_town_picture(town, folder / f"{town.name}.png")


def write_town_picture(town: Town, path: Path) -> None:
    """``town``'s overview from above (:func:`~efficientfuser.sim.town_picture.town_overview`)."""
    from efficientfuser.sim.town_picture import town_overview

    buffer = io.BytesIO()
    town_overview(town).save(buffer, format="PNG")
    write_bytes(path, buffer.getvalue())


def suites_command(json: bool = False) -> int:
    """List the route suites: split, towns, routes. Test suites are driven only to report."""
    suites = describe_suites()
    if json:
        print(jsonlib.dumps(suites, indent=2))
        return 0
    print(f"{'suite':<11} {'split':<6} {'routes':>6}  towns")
    for name, s in suites.items():
        print(f"{name:<11} {s['split']:<6} {s['routes']:>6}  {', '.join(s['towns'])}  ({s['summary']})")
    return 0
