"""Bench2Drive's scores of leaderboard-2.0 results: driving score, success rate, efficiency,
comfort and the five abilities, computed as Bench2Drive's ``tools/`` scripts compute them.

Every score is in percent (0-100), as Bench2Drive's tables print them; Bench2Drive's own
``merged.json`` holds the success rate as a fraction, and its ability tool fractions.

* ``driving_score``: the sum of the records' ``score_composed`` over the benchmark's
  :data:`BENCH2DRIVE_ROUTES` routes; a missing route counts 0.
* ``success_rate``: the share of those routes whose status is ``Completed`` or ``Perfect``
  and whose every infraction list but the min-speed one is empty (:func:`route_succeeded`).
* ``efficiency``: per route with min-speed messages, the mean of the percentages they give
  (the ego's speed against the traffic around it; over :data:`EFFICIENCY_MAXPERCENT` left
  out), then the mean over those routes. A route whose every percentage is left out, where
  Bench2Drive's tool would divide by zero, is left out of the mean with a warning.
* ``comfort``: the mean over records of each route's driving smoothness
  (:mod:`efficientfuser.eval.smoothness`).
* ``ability``: per ability (:data:`ABILITIES`, by the scenario type of the route XML), the
  share of its routes that succeeded; routes without a record are skipped (neither succeeded
  nor counted), and ``mean`` is the unweighted mean of the five. Bench2Drive 0.0.4 also
  credits a failed Traffic_Signs route that drove past its first junction (by
  :data:`JUNCTION_MARGIN` waypoints) without a red-light or stop infraction; that needs
  CARLA's map and route planner (:func:`carla_junction_completion`), and without them the
  credit is left out and the summary says so.

Records are merged as Bench2Drive's merge does: every record of every shard, none dropped, so
a route run twice counts twice (a warning names it); files are read in name order and the
records then sorted by ``route_id``, descending, as its ``merged.json`` lists them.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, Optional

from efficientfuser.atomic import write_text
from efficientfuser.eval.b2d_results import (
    MERGED_FILE,
    MIN_SPEED,
    PERCENT,
    RED_LIGHT,
    STOP_INFRACTION,
    Results,
    RouteSpec,
    read_metric_info,
    read_routes,
)
from efficientfuser.eval.records import ResultsError
from efficientfuser.eval.smoothness import route_smoothness

BENCH2DRIVE_ROUTES = 220  # routes of the benchmark (bench2drive220.xml, bench2drive_0.0.4_val.xml)
EFFICIENCY_MAXPERCENT = 1000.0  # min-speed percentages above this are left out
JUNCTION_MARGIN = 8  # waypoints (1 m apart) past the first junction waypoint
SUCCESS_STATUSES = ("Completed", "Perfect")

# each ability's scenario types, space-separated; a type may serve several abilities
_ABILITY_TYPES = {
    "Overtaking": (
        "Accident AccidentTwoWays ConstructionObstacle ConstructionObstacleTwoWays HazardAtSideLaneTwoWays "
        "HazardAtSideLane ParkedObstacleTwoWays ParkedObstacle VehicleOpensDoorTwoWays"
    ),
    "Merging": (
        "CrossingBicycleFlow EnterActorFlow HighwayExit InterurbanActorFlow HighwayCutIn InterurbanAdvancedActorFlow "
        "MergerIntoSlowTrafficV2 MergerIntoSlowTraffic NonSignalizedJunctionLeftTurn NonSignalizedJunctionRightTurn "
        "NonSignalizedJunctionLeftTurnEnterFlow ParkingExit SequentialLaneChange SignalizedJunctionLeftTurn "
        "SignalizedJunctionRightTurn SignalizedJunctionLeftTurnEnterFlow"
    ),
    "Emergency_Brake": (
        "BlockedIntersection DynamicObjectCrossing HardBreakRoute OppositeVehicleTakingPriority "
        "OppositeVehicleRunningRedLight ParkingCutIn PedestrianCrossing ParkingCrossingPedestrian StaticCutIn "
        "VehicleTurningRoute VehicleTurningRoutePedestrian ControlLoss"
    ),
    "Give_Way": "InvadingTurn YieldToEmergencyVehicle",
    "Traffic_Signs": (
        "BlockedIntersection OppositeVehicleTakingPriority OppositeVehicleRunningRedLight PedestrianCrossing "
        "VehicleTurningRoute VehicleTurningRoutePedestrian EnterActorFlow CrossingBicycleFlow "
        "NonSignalizedJunctionLeftTurn NonSignalizedJunctionRightTurn NonSignalizedJunctionLeftTurnEnterFlow "
        "SignalizedJunctionLeftTurn SignalizedJunctionRightTurn SignalizedJunctionLeftTurnEnterFlow T_Junction "
        "VanillaNonSignalizedTurn VanillaSignalizedTurnEncounterGreenLight VanillaSignalizedTurnEncounterRedLight "
        "VanillaNonSignalizedTurnEncounterStopsign"
    ),
}
ABILITIES: dict[str, tuple[str, ...]] = {name: tuple(types.split()) for name, types in _ABILITY_TYPES.items()}
TRAFFIC_SIGNS = "Traffic_Signs"


# a route's junction completion: the share of its traced waypoints up to JUNCTION_MARGIN past
# its first junction waypoint
JunctionCompletion = Callable[["RouteSpec"], float]


def write_merged(results: Results, path: Optional[Path] = None) -> Path:
    """Bench2Drive's ``merged.json`` of the records (no ``index``), with its ``driving score``,
    ``success rate`` (a fraction, as Bench2Drive writes it) and ``eval num``; Bench2Drive's
    ability and efficiency tools read it."""
    path = Path(path) if path is not None else results.folder / MERGED_FILE
    records = [{k: v for k, v in r.items() if k != "index"} for r in results.records]
    data = {
        "_checkpoint": {"records": records},
        "driving score": driving_score(records),
        "success rate": sum(route_succeeded(r) for r in records) / BENCH2DRIVE_ROUTES,
        "eval num": len(records),
    }
    write_text(path, json.dumps(data, indent=4))
    return path


# ----------------------------------------------------------------------------------------------
# the scores


def route_succeeded(record: dict) -> bool:
    """Completed or Perfect, and no infraction but min-speed ones."""
    return record["status"] in SUCCESS_STATUSES and not any(
        messages for key, messages in record["infractions"].items() if key != MIN_SPEED
    )


def driving_score(records: Sequence[dict], total: int = BENCH2DRIVE_ROUTES) -> float:
    """Sum of ``score_composed`` / ``total`` (0-100): a missing route counts 0."""
    return sum(r["scores"]["score_composed"] for r in records) / total


def success_rate(records: Sequence[dict], total: int = BENCH2DRIVE_ROUTES) -> float:
    """Percentage of the ``total`` routes that succeeded (:func:`route_succeeded`)."""
    return 100.0 * sum(route_succeeded(r) for r in records) / total


def min_speed_percentages(record: dict) -> list[float]:
    """The percentage of each min-speed message, those over the cap left out."""
    values = [float(PERCENT.search(m).group().rstrip("%")) for m in record["infractions"][MIN_SPEED]]
    return [v for v in values if v <= EFFICIENCY_MAXPERCENT]


def efficiency(records: Sequence[dict]) -> tuple[Optional[float], list[str]]:
    """The mean over routes of their mean min-speed percentage (None when no route has one),
    and the routes with messages whose every percentage was over the cap (left out)."""
    means, capped = [], []
    for r in records:
        if not r["infractions"][MIN_SPEED]:
            continue
        values = min_speed_percentages(r)
        if values:
            means.append(sum(values) / len(values))
        else:
            capped.append(r["route_id"])
    return (sum(means) / len(means) if means else None), capped


def comfort(arrays: Iterable[dict]) -> float:
    """The mean over routes of their smoothness, in percent; ``arrays``: one
    :func:`~efficientfuser.eval.smoothness.metric_arrays` per record."""
    values = [route_smoothness(a) for a in arrays]
    return 100.0 * sum(values) / len(values)


def junction_completion(keypoints: Sequence[Any], trace_route: Callable[[Any, Any], Iterable[Any]]) -> float:
    """The share of the route, in traced waypoints, up to :data:`JUNCTION_MARGIN` waypoints
    past its first junction: ``trace_route(a, b)`` gives the ``(waypoint, road option)`` pairs
    between two keypoints (CARLA's ``GlobalRoutePlanner.trace_route``), each waypoint with
    ``is_junction``. Raises ``ValueError`` when no waypoint is in a junction."""
    waypoints = [wp for a, b in zip(keypoints, keypoints[1:]) for wp, _ in trace_route(a, b)]
    for count, wp in enumerate(waypoints, 1):
        if wp.is_junction:
            return (count + JUNCTION_MARGIN) / len(waypoints)
    raise ValueError("no junction on the traced route")


def carla_junction_completion(map_root: Optional[Path] = None) -> Optional[JunctionCompletion]:
    """:func:`junction_completion` of a route on CARLA's OpenDRIVE map of its town (from
    ``map_root``, default ``$CARLA_ROOT/CarlaUE4/Content/Carla/Maps``), traced by CARLA's
    ``GlobalRoutePlanner`` at 1 m; None when ``carla`` or ``agents.navigation`` cannot be
    imported."""
    try:
        import carla
        from agents.navigation.global_route_planner import GlobalRoutePlanner
    except ImportError:
        return None
    root = Path(map_root) if map_root else Path(os.environ.get("CARLA_ROOT", ".")) / "CarlaUE4/Content/Carla/Maps"
    planners: dict[str, Any] = {}

    def completion(route: RouteSpec) -> float:
        if route.town not in planners:
            tried = [root / "OpenDrive" / f"{route.town}.xodr", root / route.town / "OpenDrive" / f"{route.town}.xodr"]
            found = [p for p in tried if p.is_file()]
            if not found:
                raise ResultsError(f"{tried[0]}: no OpenDRIVE map of {route.town} (nor {tried[1]}); set CARLA_ROOT")
            planners.clear()  # one town at a time: the routes come sorted by town
            planners[route.town] = GlobalRoutePlanner(carla.Map(route.town, found[0].read_text()), 1.0)
        locations = [carla.Location(*p) for p in route.keypoints]
        return junction_completion(locations, planners[route.town].trace_route)

    return completion


def ability_scores(
    routes: Sequence[RouteSpec], records: Sequence[dict], junction: Optional[JunctionCompletion] = None
) -> dict:
    """Each ability's success percentage over its routes with a record, and their ``mean``
    (None where an ability has no such route); ``counts`` (successes, routes) per ability,
    ``skipped`` routes without a record, and whether the Traffic_Signs junction credit was
    given (``junction``: see :func:`junction_completion`; None leaves the credit out)."""
    first: dict[str, dict] = {}
    for r in records:
        first.setdefault(r["route_id"].split("_")[1], r)
    counts = {name: [0, 0] for name in ABILITIES}
    skipped, credited = [], 0
    for route in sorted(routes, key=lambda x: x.town):
        record = first.get(route.route_id)
        if record is None:
            skipped.append(route.route_id)
            continue
        ok = route_succeeded(record)
        for name, types in ABILITIES.items():
            if route.scenario_type in types:
                counts[name][0] += ok
                counts[name][1] += 1
        if junction is None or ok or route.scenario_type not in ABILITIES[TRAFFIC_SIGNS]:
            continue
        try:
            passed_at = junction(route)
        except ResultsError:
            raise
        except ValueError as exc:
            raise ResultsError(f"route {route.route_id} ({route.town}): {exc}") from None
        infractions = record["infractions"]
        if record["scores"]["score_route"] / 100.0 > passed_at and not infractions[STOP_INFRACTION]:
            if not infractions[RED_LIGHT]:
                counts[TRAFFIC_SIGNS][0] += 1
                credited += 1
    out: dict[str, Any] = {name: (100.0 * s / n if n else None) for name, (s, n) in counts.items()}
    values = [out[name] for name in ABILITIES]
    out["mean"] = None if None in values else sum(values) / len(values)
    out.update(
        counts={name: {"successes": s, "routes": n} for name, (s, n) in counts.items()},
        skipped=len(skipped),
        skipped_routes=skipped,
        traffic_signs_junction_credit=junction is not None,
        junction_credits=credited,
    )
    return out


# ----------------------------------------------------------------------------------------------
# the summary


def run_comfort(results: Results, metric_dir: Path, warnings: list[str]) -> float:
    """:func:`comfort` over every record of ``results``, from ``metric_dir``; a record never
    driven (no save name: given up after crashes) counts 0, with a warning added."""
    records = results.records
    cache: dict[str, dict] = {}
    driven = [(r, s) for r, s in zip(records, results.sources) if r.get("save_name")]
    for r, s in driven:
        if r["save_name"] not in cache:
            cache[r["save_name"]] = read_metric_info(metric_dir, r, s)
    undriven = len(records) - len(driven)
    if undriven:  # a route recorded without being driven (given up after crashes) was not smooth
        warnings.append(f"comfort: {undriven} records have no save_name (never driven); each counts 0")
    smooth = comfort(cache[r["save_name"]] for r, _ in driven) if driven else 0.0
    return smooth * len(driven) / len(records)


def bench2drive_summary(
    results: Results,
    metric_dir: Optional[Path] = None,
    routes: Optional[Path] = None,
    junction: Optional[JunctionCompletion] = None,
    total: int = BENCH2DRIVE_ROUTES,
) -> dict:
    """Every score of ``results`` (percentages; ``comfort`` None without ``metric_dir``,
    ``ability`` None without ``routes``), the route counts and the ``warnings``. ``total``: the
    routes the run was to drive (the benchmark's 220; a development set's own count), the
    denominator of ``driving_score`` and ``success_rate``."""
    records = results.records
    warnings = []
    for route_id, sources in sorted(results.duplicated().items()):
        warnings.append(
            f"{route_id}: {len(sources)} records ({'; '.join(sources)}); all are counted, as Bench2Drive's merge does"
        )
    distinct = len({r["route_id"] for r in records})
    missing = max(total - distinct, 0)
    if missing:
        warnings.append(
            f"{missing} of the {total} routes are missing from the results; "
            "each counts 0 in driving_score and success_rate"
        )
    elif distinct > total:
        warnings.append(f"{distinct} routes, more than the {total} expected")
    eff, capped = efficiency(records)
    if capped:
        warnings.append(
            f"efficiency: left out {', '.join(capped)}: every min-speed percentage is over {EFFICIENCY_MAXPERCENT:g}"
        )
    if eff is None:
        warnings.append("efficiency: no record has a min-speed message; efficiency is null")
    comfort_value = run_comfort(results, metric_dir, warnings) if metric_dir is not None else None
    ability = None
    if routes is not None:
        ability = ability_scores(read_routes(routes), records, junction)
        ability["routes_file"] = str(routes)
        if ability["skipped"]:
            warnings.append(f"ability: {ability['skipped']} routes of {routes} have no record; skipped")
        if junction is None:
            warnings.append(
                "ability: CARLA (carla, agents.navigation) is not importable: Traffic_Signs is computed "
                "without Bench2Drive 0.0.4's junction credit"
            )
        if ability["mean"] is None:
            warnings.append("ability: an ability has no route with a record; its score and the mean are null")
    return {
        "driving_score": driving_score(records, total),
        "success_rate": success_rate(records, total),
        "efficiency": eff,
        "comfort": comfort_value,
        "ability": ability,
        "records": len(records),
        "routes": distinct,
        "benchmark_routes": total,
        "missing_routes": missing,
        "duplicated_routes": sorted(results.duplicated()),
        "successes": sum(route_succeeded(r) for r in records),
        "efficiency_routes": sum(bool(r["infractions"][MIN_SPEED]) for r in records) - len(capped),
        "files": [str(p) for p in results.files],
        "units": "percent",
        "warnings": warnings,
    }


def _pct(value: Optional[float], unit: str = " %") -> str:
    return f"{value:8.2f}{unit}" if value is not None else f"{'-':>8s}{' ' * len(unit)}"


def format_bench2drive(summary: dict) -> str:
    """A plain-text table of a :func:`bench2drive_summary`."""
    n = summary["benchmark_routes"]
    lines = [
        f"records              {summary['records']} ({summary['routes']} routes, {summary['missing_routes']} of {n} "
        "missing)",
        f"driving score        {_pct(summary['driving_score'], '  ')}  sum of score_composed / {n}",
        f"success rate         {_pct(summary['success_rate'])}  {summary['successes']} of {n}",
        f"efficiency           {_pct(summary['efficiency'])}  over {summary['efficiency_routes']} routes",
        f"comfort              {_pct(summary['comfort'])}" + ("  (no --metric-dir)" * (summary["comfort"] is None)),
    ]
    ability = summary["ability"]
    if ability is None:
        lines.append(f"ability              {_pct(None)}  (no --routes)")
        return "\n".join(lines)
    credit = "with" if ability["traffic_signs_junction_credit"] else "without"
    lines.append(
        f"ability ({Path(ability['routes_file']).name}; {ability['skipped']} routes skipped; "
        f"{credit} the Traffic_Signs junction credit)"
    )
    for name in ABILITIES:
        c = ability["counts"][name]
        lines.append(f"  {name:18s} {_pct(ability[name])}  {c['successes']} of {c['routes']}")
    lines.append(f"  {'mean':18s} {_pct(ability['mean'])}")
    return "\n".join(lines)
