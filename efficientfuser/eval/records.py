"""CARLA leaderboard 1.0 route records: the vocabulary, building one, checking one.

The layout and the arithmetic follow ``leaderboard/utils/statistics_manager.py`` of leaderboard
1.0 (the CARLA 0.9.10.1 version TCP and the paper were scored with):

* every record holds ``route_id``, ``index``, ``status``, ``infractions`` (one list of messages
  per infraction key), ``scores`` (``score_route``, ``score_penalty``, ``score_composed``) and
  ``meta`` (``route_length`` in metres, ``duration_game`` and ``duration_system`` in seconds);
* each infraction multiplies the route's penalty by its factor (:data:`PENALTY_FACTORS`); an
  outside-route-lanes event multiplies it by ``1 - percent / 100`` instead; route deviation,
  blocking and timeout carry no factor but end the route (the status says why);
* ``score_route`` is the percentage of the route completed (100 when completed) and
  ``score_composed = max(score_route * score_penalty, 0)``.

The embedded simulator builds its records with :func:`make_record`; :func:`validate_record`
checks a record of either, naming the source, the record and the field at fault. The results
files that hold them are read, written and merged in :mod:`efficientfuser.eval.results`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from typing import Any, Optional

from efficientfuser.errors import UserError

# ----------------------------------------------------------------------------------------------
# the leaderboard's vocabulary

COLLISIONS_PEDESTRIAN = "collisions_pedestrian"
COLLISIONS_VEHICLE = "collisions_vehicle"
COLLISIONS_LAYOUT = "collisions_layout"
RED_LIGHT = "red_light"
STOP_INFRACTION = "stop_infraction"
OUTSIDE_ROUTE_LANES = "outside_route_lanes"
ROUTE_DEV = "route_dev"
ROUTE_TIMEOUT = "route_timeout"
VEHICLE_BLOCKED = "vehicle_blocked"

#: Every infraction key, in the order the leaderboard lists them in ``values``/``labels``.
INFRACTION_KEYS: tuple[str, ...] = (
    COLLISIONS_PEDESTRIAN,
    COLLISIONS_VEHICLE,
    COLLISIONS_LAYOUT,
    RED_LIGHT,
    STOP_INFRACTION,
    OUTSIDE_ROUTE_LANES,
    ROUTE_DEV,
    ROUTE_TIMEOUT,
    VEHICLE_BLOCKED,
)

#: The fixed multiplicative penalty of one infraction of each kind.
PENALTY_FACTORS: dict[str, float] = {
    COLLISIONS_PEDESTRIAN: 0.50,
    COLLISIONS_VEHICLE: 0.60,
    COLLISIONS_LAYOUT: 0.65,
    RED_LIGHT: 0.70,
    STOP_INFRACTION: 0.80,
}

#: Infractions that lower the penalty (the fixed ones, and outside lanes by its percentage).
PENALISED_KEYS: tuple[str, ...] = (
    COLLISIONS_PEDESTRIAN,
    COLLISIONS_VEHICLE,
    COLLISIONS_LAYOUT,
    RED_LIGHT,
    STOP_INFRACTION,
    OUTSIDE_ROUTE_LANES,
)

#: Infractions that end the route, with the failure text the leaderboard appends to "Failed - ".
ROUTE_ENDING: dict[str, str] = {
    ROUTE_DEV: "Agent deviated from the route",
    VEHICLE_BLOCKED: "Agent got blocked",
    ROUTE_TIMEOUT: "Agent timed out",
}

#: The human labels the leaderboard writes beside ``values`` (same order as INFRACTION_KEYS).
INFRACTION_LABELS: dict[str, str] = {
    COLLISIONS_PEDESTRIAN: "Collisions with pedestrians",
    COLLISIONS_VEHICLE: "Collisions with vehicles",
    COLLISIONS_LAYOUT: "Collisions with layout",
    RED_LIGHT: "Red lights infractions",
    STOP_INFRACTION: "Stop sign infractions",
    OUTSIDE_ROUTE_LANES: "Off-road infractions",
    ROUTE_DEV: "Route deviations",
    ROUTE_TIMEOUT: "Route timeouts",
    VEHICLE_BLOCKED: "Agent blocked",
}

STATUS_COMPLETED = "Completed"
STATUS_FAILED = "Failed"
STATUS_STARTED = "Started"  # a record the leaderboard never finished
STATUS_DEVIATED = "Failed - Agent deviated from the route"
STATUS_BLOCKED = "Failed - Agent got blocked"
STATUS_TIMED_OUT = "Failed - Agent timed out"
STATUS_AGENT_CRASHED = "Failed - Agent crashed"
STATUS_SIMULATION_CRASHED = "Failed - Simulation crashed"
STATUS_AGENT_SETUP = "Failed - Agent couldn't be set up"

SCORE_KEYS: tuple[str, ...] = ("score_route", "score_penalty", "score_composed")
# score_composed = score_route x score_penalty, as written (full floats) or rounded for display
COMPOSED_RTOL, COMPOSED_ATOL = 1e-6, 1e-3
META_KEYS: tuple[str, ...] = ("route_length", "duration_game", "duration_system")

# "Agent went outside its route lanes for about 12.5 meters (3.1% of the completed route)"
_OUTSIDE_PERCENT = re.compile(r"\(\s*([-+0-9.eE]+)\s*% of the completed route\)")


class ResultsError(UserError, ValueError):
    """A results file or record is malformed; the message names the file, record and field."""


# ----------------------------------------------------------------------------------------------
# building records


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def outside_lanes_message(percent: float, distance: float) -> str:
    """The leaderboard's message for an outside-route-lanes event."""
    return (
        f"Agent went outside its route lanes for about {round(distance, 3)} meters "
        f"({round(percent, 2)}% of the completed route)"
    )


def parse_outside_lanes_percent(messages: Sequence[str]) -> Optional[float]:
    """Sum of the percentages in outside-route-lanes messages; None when one has none."""
    total = 0.0
    for message in messages:
        match = _OUTSIDE_PERCENT.search(str(message))
        if match is None:
            return None
        try:
            total += float(match.group(1))
        except ValueError:
            return None
    return total


def penalty_multiplier(key: str, count: int, outside_percent: float = 0.0) -> float:
    """The factor one infraction kind applies to a route's penalty.

    ``count`` infractions of a fixed-factor kind give ``factor ** count``; outside-route-lanes
    gives ``1 - outside_percent / 100`` (the leaderboard reports it once per route); the
    route-ending kinds give 1.
    """
    if key in PENALTY_FACTORS:
        return PENALTY_FACTORS[key] ** count
    if key == OUTSIDE_ROUTE_LANES:
        return 1.0 - outside_percent / 100.0 if count else 1.0
    if key in INFRACTION_KEYS:
        return 1.0
    raise KeyError(f"unknown infraction key {key!r} (known: {', '.join(INFRACTION_KEYS)})")


def route_status(completed: bool, infractions: dict[str, list[str]]) -> str:
    """The status string the leaderboard writes.

    ``Completed`` when the route was completed; otherwise ``Failed`` with the reason of the
    route-ending infraction appended. The leaderboard sets the timeout reason first and lets a
    deviation or blocking event overwrite it; with several, route deviation wins over blocked.
    """
    if completed:
        return STATUS_COMPLETED
    for key in (ROUTE_DEV, VEHICLE_BLOCKED, ROUTE_TIMEOUT):
        if infractions.get(key):
            return f"{STATUS_FAILED} - {ROUTE_ENDING[key]}"
    return STATUS_FAILED


def make_record(
    route_id: str,
    index: int,
    infractions: dict[str, list[str]],
    route_completion: float,
    route_length: float,
    duration_game: float,
    duration_system: float,
    outside_lanes_percent: float = 0.0,
    status: Optional[str] = None,
) -> dict:
    """One route's record, scored as the leaderboard scores it.

    ``infractions`` maps infraction keys to their messages (missing keys are empty lists);
    ``route_completion`` is the percentage of the route driven (>= 100 means completed, and
    scores 100); ``outside_lanes_percent`` is the percentage of the driven distance spent
    outside the route lanes (an outside-lanes message is added if there is none). ``status``
    overrides the derived one (e.g. :data:`STATUS_SIMULATION_CRASHED`).
    """
    where = f"make_record(route_id={route_id!r})"
    _check_record_inputs(
        where,
        infractions,
        route_completion=route_completion,
        route_length=route_length,
        duration_game=duration_game,
        duration_system=duration_system,
        outside_lanes_percent=outside_lanes_percent,
    )
    lists = {key: [str(m) for m in infractions.get(key, [])] for key in INFRACTION_KEYS}
    outside = lists[OUTSIDE_ROUTE_LANES]
    if outside_lanes_percent > 0 and not outside:
        driven = route_length * min(route_completion, 100.0) / 100.0
        outside.append(outside_lanes_message(outside_lanes_percent, driven * outside_lanes_percent / 100.0))
    elif outside and outside_lanes_percent == 0:
        outside_lanes_percent = _outside_percent_or_fail(outside, where)

    completed = route_completion >= 100.0
    score_route = 100.0 if completed else float(route_completion)
    score_penalty = 1.0
    for key in PENALISED_KEYS:
        score_penalty *= penalty_multiplier(key, len(lists[key]), outside_lanes_percent)
    return {
        "route_id": str(route_id),
        "index": int(index),
        "status": status if status is not None else route_status(completed, lists),
        "infractions": lists,
        "scores": {
            "score_route": score_route,
            "score_penalty": score_penalty,
            "score_composed": max(score_route * score_penalty, 0.0),
        },
        "meta": {
            "route_length": float(route_length),
            "duration_game": float(duration_game),
            "duration_system": float(duration_system),
        },
    }


def _check_record_inputs(where: str, infractions: dict, **numbers: float) -> None:
    """:func:`make_record`'s inputs: known infraction keys, finite numbers, and the ranges."""
    unknown = sorted(set(infractions) - set(INFRACTION_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown infraction key {unknown[0]!r} (known: {', '.join(INFRACTION_KEYS)})")
    for name, value in numbers.items():
        if not _finite(value):
            raise ValueError(f"{where}: {name} must be a finite number, got {value!r}")
    if not 0.0 <= numbers["route_completion"] <= 100.0 + 1e-9:
        raise ValueError(
            f"{where}: route_completion must be a percentage in [0, 100], got {numbers['route_completion']}"
        )
    if numbers["route_length"] < 0:
        raise ValueError(f"{where}: route_length must be >= 0 m, got {numbers['route_length']}")
    if not 0.0 <= numbers["outside_lanes_percent"] <= 100.0:
        raise ValueError(f"{where}: outside_lanes_percent must be in [0, 100], got {numbers['outside_lanes_percent']}")


def _outside_percent_or_fail(messages: Sequence[str], where: str) -> float:
    percent = parse_outside_lanes_percent(messages)
    if percent is None:
        raise ValueError(
            f"{where}: infractions.outside_route_lanes: no '(P% of the completed "
            f"route)' in {list(messages)!r}; pass outside_lanes_percent"
        )
    return percent


# ----------------------------------------------------------------------------------------------
# checking


def validate_record(record: Any, source: str, index: int) -> dict:
    """Check one record; return a normalised copy (missing infraction keys become [], ints
    become floats). Raises :class:`ResultsError` naming ``source``, the record and the field."""

    def fail(field: str, message: str) -> ResultsError:
        rid = record.get("route_id", "?") if isinstance(record, dict) else "?"
        return ResultsError(f"{source}: record {index} (route_id={rid!r}): {field}: {message}")

    if not isinstance(record, dict):
        raise fail("record", f"must be a mapping, got {type(record).__name__}")
    for key in ("route_id", "index", "status", "infractions", "scores", "meta"):
        if key not in record:
            raise fail(key, "missing")
    if not isinstance(record["route_id"], (str, int)) or isinstance(record["route_id"], bool):
        raise fail("route_id", f"must be a string, got {record['route_id']!r}")
    if not isinstance(record["index"], int) or isinstance(record["index"], bool):
        raise fail("index", f"must be an integer, got {record['index']!r}")
    status = record["status"]
    if not isinstance(status, str):
        raise fail("status", f"must be a string, got {status!r}")
    if status == STATUS_STARTED:
        raise fail("status", "'Started': the route never finished (partial file)")

    out = dict(record)
    out.update(
        infractions=_checked_infractions(record["infractions"], fail),
        scores=_checked_scores(record["scores"], fail),
        meta=_checked_meta(record["meta"], fail),
    )
    return out


def _checked_infractions(infractions: Any, fail: Callable[[str, str], ResultsError]) -> dict:
    """A record's infractions: every key's list of messages (an absent key: none)."""
    if not isinstance(infractions, dict):
        raise fail("infractions", f"must be a mapping, got {type(infractions).__name__}")
    unknown = sorted(set(infractions) - set(INFRACTION_KEYS))
    if unknown:
        raise fail(f"infractions.{unknown[0]}", "unknown infraction key")
    lists: dict[str, list[str]] = {}
    for key in INFRACTION_KEYS:
        value = infractions.get(key, [])  # older leaderboards lack vehicle_blocked
        if not isinstance(value, list):
            raise fail(f"infractions.{key}", f"must be a list of messages, got {value!r}")
        lists[key] = [str(m) for m in value]
    return lists


def _checked_scores(scores: Any, fail: Callable[[str, str], ResultsError]) -> dict:
    """A record's scores: finite, in range, and score_composed = score_route x score_penalty."""
    if not isinstance(scores, dict):
        raise fail("scores", f"must be a mapping, got {type(scores).__name__}")
    clean_scores = {}
    for key in SCORE_KEYS:
        if key not in scores:
            raise fail(f"scores.{key}", "missing")
        if not _finite(scores[key]):
            raise fail(f"scores.{key}", f"must be a finite number, got {scores[key]!r}")
        clean_scores[key] = float(scores[key])
    if not -1e-6 <= clean_scores["score_route"] <= 100.0 + 1e-6:
        raise fail("scores.score_route", f"must be in [0, 100], got {clean_scores['score_route']}")
    if not -1e-6 <= clean_scores["score_penalty"] <= 1.0 + 1e-6:
        raise fail("scores.score_penalty", f"must be in [0, 1], got {clean_scores['score_penalty']}")
    if not -1e-6 <= clean_scores["score_composed"] <= 100.0 + 1e-6:
        raise fail("scores.score_composed", f"must be in [0, 100], got {clean_scores['score_composed']}")
    composed = max(clean_scores["score_route"] * clean_scores["score_penalty"], 0.0)
    if not math.isclose(clean_scores["score_composed"], composed, rel_tol=COMPOSED_RTOL, abs_tol=COMPOSED_ATOL):
        raise fail(
            "scores.score_composed",
            f"{clean_scores['score_composed']} is not score_route x "
            f"score_penalty = {clean_scores['score_route']} x {clean_scores['score_penalty']} = {composed:.6g}",
        )
    return clean_scores


def _checked_meta(meta: Any, fail: Callable[[str, str], ResultsError]) -> dict:
    """A record's meta: its route length (needed for per-km rates) and durations, as floats."""
    if not isinstance(meta, dict):
        raise fail("meta", f"must be a mapping, got {type(meta).__name__}")
    if "route_length" not in meta:
        raise fail("meta.route_length", "missing (needed for infractions per km)")
    clean_meta = dict(meta)
    for key in META_KEYS:
        if key in meta:
            if not _finite(meta[key]):
                raise fail(f"meta.{key}", f"must be a finite number, got {meta[key]!r}")
            clean_meta[key] = float(meta[key])
    if clean_meta["route_length"] < 0:
        raise fail("meta.route_length", f"must be >= 0, got {clean_meta['route_length']}")
    return clean_meta


def without_fields(value: Any, names) -> Any:
    """``value`` (records, a results file, any JSON) with every mapping's keys in ``names``
    left out, at any depth: what two runs that differ only in those fields share (wall-clock
    times, the node that drove)."""
    if isinstance(value, dict):
        return {k: without_fields(v, names) for k, v in value.items() if k not in names}
    if isinstance(value, list):
        return [without_fields(v, names) for v in value]
    return value
