"""Bench2Drive's results files, read: the leaderboard-2.0 checkpoint files of a run's shards
(:func:`read_folder`, every record checked, the file, record, route and field named on a bad
one), the route XML (:func:`read_routes`) and the agent's ``metric_info.json`` of a record
(:func:`read_metric_info`). The scores are :mod:`.bench2drive_scores`'."""

from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from efficientfuser import safe_json
from efficientfuser.eval.records import ResultsError
from efficientfuser.eval.smoothness import metric_arrays

MERGED_FILE = "merged.json"  # the merged records written beside the shards, never read as one
METRIC_FILE = "metric_info.json"  # <metric dir>/<record save_name>/metric_info.json
MIN_SPEED = "min_speed_infractions"
STOP_INFRACTION = "stop_infraction"
RED_LIGHT = "red_light"
INFRACTION_KEYS: tuple[str, ...] = (
    "collisions_layout",
    "collisions_pedestrian",
    "collisions_vehicle",
    RED_LIGHT,
    STOP_INFRACTION,
    "outside_route_lanes",
    MIN_SPEED,
    "yield_emergency_vehicle_infractions",
    "scenario_timeouts",
    "route_dev",
    "vehicle_blocked",
    "route_timeout",
)
SCORE_KEYS = ("score_route", "score_penalty", "score_composed")

ROUTE_ID = re.compile(r"RouteScenario_(\d+)_rep(\d+)")
PERCENT = re.compile(r"\b\d+\.?\d*%")  # the first "<number>%" of a min-speed message


@dataclass
class Results:
    """The merged records of a folder of shards, with the file each came from."""

    folder: Path
    files: list[Path]
    records: list[dict]
    sources: list[str] = field(default_factory=list)  # "<file>: record <i>" of each record

    def duplicated(self) -> dict[str, list[str]]:
        """route_id -> the sources of its records, for each route given more than once."""
        counts = Counter(r["route_id"] for r in self.records)
        out: dict[str, list[str]] = {}
        for record, source in zip(self.records, self.sources):
            if counts[record["route_id"]] > 1:
                out.setdefault(record["route_id"], []).append(source)
        return out


@dataclass(frozen=True)
class RouteSpec:
    """One route of a route XML: its id, town, scenario type and keypoints (x, y, z)."""

    route_id: str
    town: str
    scenario_type: str
    keypoints: tuple[tuple[float, float, float], ...]


# ----------------------------------------------------------------------------------------------
# reading


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_record(record: Any, source: str) -> dict:
    """A leaderboard-2.0 route record, checked; a copy whose infractions hold every known key
    (absent ones empty) and whose scores are floats. Raises :class:`ResultsError` naming
    ``source`` (``<file>: record <i>``), the route and the field."""

    def fail(name: str, problem: str) -> ResultsError:
        rid = record.get("route_id", "?") if isinstance(record, dict) else "?"
        return ResultsError(f"{source} (route_id={rid!r}): {name}: {problem}")

    if not isinstance(record, dict):
        raise fail("record", f"must be a mapping, got {type(record).__name__}")
    for key in ("route_id", "status", "infractions", "scores"):
        if key not in record:
            raise fail(key, "missing")
    if not isinstance(record["route_id"], str) or not ROUTE_ID.fullmatch(record["route_id"]):
        raise fail("route_id", f"must read RouteScenario_<id>_rep<n>, got {record['route_id']!r}")
    if not isinstance(record["status"], str):
        raise fail("status", f"must be a string, got {record['status']!r}")
    infractions = record["infractions"]
    if not isinstance(infractions, dict):
        raise fail("infractions", f"must be a mapping, got {type(infractions).__name__}")
    lists = {key: [] for key in INFRACTION_KEYS}
    for key, messages in infractions.items():
        if not isinstance(messages, list) or not all(isinstance(m, str) for m in messages):
            raise fail(f"infractions.{key}", "must be a list of messages")
        lists[key] = list(messages)
    for message in lists[MIN_SPEED]:
        if not PERCENT.search(message):
            raise fail(f"infractions.{MIN_SPEED}", f"no percentage in {message!r}")
    scores = record["scores"]
    if not isinstance(scores, dict):
        raise fail("scores", f"must be a mapping, got {type(scores).__name__}")
    for key in SCORE_KEYS:
        if not _number(scores.get(key)):
            raise fail(f"scores.{key}", f"must be a finite number, got {scores.get(key)!r}")
    for key, high in (("score_route", 100.0), ("score_composed", 100.0)):
        if not -1e-6 <= scores[key] <= high + 1e-6:
            raise fail(f"scores.{key}", f"must be in [0, {high:g}], got {scores[key]}")
    if "save_name" in record and not isinstance(record["save_name"], str):
        raise fail("save_name", f"must be a string, got {record['save_name']!r}")
    return {**record, "infractions": lists, "scores": {k: float(scores[k]) for k in SCORE_KEYS}}


def read_shard(path: Path) -> list[dict]:
    """The checked records of one leaderboard-2.0 checkpoint file (``_checkpoint.records``)."""
    try:
        data = safe_json.read_json(path)
    except safe_json.JSONFileError as exc:
        raise ResultsError(str(exc)) from None
    checkpoint = data.get("_checkpoint") if isinstance(data, dict) else None
    if not isinstance(checkpoint, dict):
        raise ResultsError(f"{path}: _checkpoint: missing; not a leaderboard results file")
    records = checkpoint.get("records")
    if not isinstance(records, list):
        raise ResultsError(f"{path}: _checkpoint.records: missing or not a list")
    return [check_record(r, f"{path}: record {i}") for i, r in enumerate(records)]


def read_folder(folder: Path) -> Results:
    """Every record of every ``*.json`` shard in ``folder`` (not :data:`MERGED_FILE`), merged."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ResultsError(f"{folder}: not a folder (--bench2drive takes the folder of result shards)")
    files = sorted(p for p in folder.glob("*.json") if MERGED_FILE not in p.name and p.is_file())
    if not files:
        raise ResultsError(f"{folder}: no *.json result shards")
    pairs = [(r, f"{p.name}: record {i}") for p in files for i, r in enumerate(read_shard(p))]
    if not pairs:
        raise ResultsError(f"{folder}: no route records in {', '.join(p.name for p in files)}")
    pairs.sort(key=lambda pair: pair[0]["route_id"], reverse=True)
    return Results(folder, files, [r for r, _ in pairs], [s for _, s in pairs])


def read_routes(path: Path) -> list[RouteSpec]:
    """The routes of a Bench2Drive route XML, each with its first scenario's type."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ResultsError(f"{path}: not a route XML ({exc})") from None
    out = []
    for i, route in enumerate(root.iter("route")):
        rid, town = route.get("id"), route.get("town")
        scenario = route.find("scenarios/scenario")
        where = f"{path}: route {i} (id={rid!r})"
        if not rid or not town:
            raise ResultsError(f"{where}: needs id and town attributes")
        if scenario is None or not scenario.get("type"):
            raise ResultsError(f"{where}: scenarios: no <scenario type=...>")
        try:
            points = tuple((float(p.get("x")), float(p.get("y")), float(p.get("z"))) for p in route.iter("position"))
        except (TypeError, ValueError):
            raise ResultsError(f"{where}: waypoints: a <position> without numeric x, y, z") from None
        out.append(RouteSpec(rid, town, scenario.get("type"), points))
    if not out:
        raise ResultsError(f"{path}: no <route> elements")
    return out


def read_metric_info(metric_dir: Path, record: dict, source: str) -> dict:
    """The smoothness arrays of a record's ``<metric_dir>/<save_name>/metric_info.json``."""
    if not record.get("save_name"):
        raise ResultsError(f"{source} (route_id={record['route_id']!r}): save_name: missing (needed with --metric-dir)")
    path = Path(metric_dir) / record["save_name"] / METRIC_FILE
    if not path.is_file():
        raise ResultsError(
            f"{path}: no such file, for {record['route_id']} ({source}); every record needs one for comfort "
            "(leave out --metric-dir to score without it)"
        )
    try:
        return metric_arrays(safe_json.read_json(path), str(path))
    except ValueError as exc:  # JSONFileError included
        raise ResultsError(str(exc)) from None
