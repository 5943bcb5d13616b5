"""Summary metrics of route records, as leaderboard 1.0 computes them (pure functions).

Global scores (``driving_score``, ``route_completion``, ``infraction_penalty``) are means over
routes of ``score_composed``, ``score_route`` and ``score_penalty``.

Infractions per km, the leaderboard's definition (``compute_global_statistics``): each route
contributes ``count / km`` where ``km = max(score_route / 100 * route_length / 1000, 0.001)``
(the distance actually driven, floored at 1 m), and the contributions are SUMMED over routes,
not averaged and not pooled. Quirk: this is neither "total infractions / total km" nor a mean
rate; it grows with the number of routes, and a route driven only a few metres dominates it
(one collision after 10 m counts 100 per km). Leaderboard issue #117 reported it; we keep the
leaderboard's number as ``infractions_per_km`` so our files compare with published ones, and
also give the pooled rate ``infractions_per_km_pooled`` = total count / total km driven.

Reading, writing and merging results files: :mod:`efficientfuser.eval.results`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Optional

from efficientfuser.eval.records import (
    INFRACTION_KEYS,
    OUTSIDE_ROUTE_LANES,
    PENALISED_KEYS,
    PENALTY_FACTORS,
    SCORE_KEYS,
    STATUS_COMPLETED,
    parse_outside_lanes_percent,
    penalty_multiplier,
)

MIN_KM = 0.001  # the leaderboard's floor on a route's driven distance


def _mean(values: Sequence[float], n: Optional[int] = None) -> float:
    n = len(values) if n is None else n
    return float(sum(values) / n) if n else 0.0


def route_km(record: dict) -> float:
    """Kilometres driven on one route: the completed share of its length (not floored)."""
    return record["scores"]["score_route"] / 100.0 * record["meta"]["route_length"] / 1000.0


def driven_km(record: dict) -> float:
    """Kilometres driven on one route, as the leaderboard counts them (floored at 1 m)."""
    return max(route_km(record), MIN_KM)


def infraction_counts(records: Sequence[dict]) -> dict[str, int]:
    """Total number of infractions of each kind."""
    return {key: sum(len(r["infractions"].get(key, [])) for r in records) for key in INFRACTION_KEYS}


def infractions_per_km(records: Sequence[dict]) -> dict[str, float]:
    """The leaderboard's infractions per km: sum over routes of count / driven km."""
    return {
        key: float(sum(len(r["infractions"].get(key, [])) / driven_km(r) for r in records)) for key in INFRACTION_KEYS
    }


def infractions_per_km_pooled(records: Sequence[dict]) -> dict[str, float]:
    """Total infractions / total km driven (each route's km unfloored; the total floored at 1 m)."""
    total_km = max(sum(route_km(r) for r in records), MIN_KM)
    return {key: count / total_km for key, count in infraction_counts(records).items()}


def outside_lanes_multiplier(record: dict) -> float:
    """The factor outside-route-lanes applied to this route's penalty.

    Taken from the percentage in the leaderboard's message; when a message lacks it, from what
    is left of ``score_penalty`` after the fixed-factor infractions.
    """
    messages = record["infractions"].get(OUTSIDE_ROUTE_LANES, [])
    if not messages:
        return 1.0
    percent = parse_outside_lanes_percent(messages)
    if percent is not None:
        return max(penalty_multiplier(OUTSIDE_ROUTE_LANES, len(messages), percent), 0.0)
    fixed = 1.0
    for key in PENALTY_FACTORS:
        fixed *= _count_multiplier(record, key)
    return min(record["scores"]["score_penalty"] / fixed, 1.0) if fixed > 0 else 1.0


def _count_multiplier(record: dict, key: str) -> float:
    """The factor of this route's infractions of one fixed-factor kind."""
    return penalty_multiplier(key, len(record["infractions"].get(key, [])))


def route_multipliers(record: dict) -> dict[str, float]:
    """Per penalised infraction kind, the factor it applied to this route's penalty."""
    out = {}
    for key in PENALISED_KEYS:
        out[key] = outside_lanes_multiplier(record) if key == OUTSIDE_ROUTE_LANES else _count_multiplier(record, key)
    return out


def penalties_incurred(records: Sequence[dict]) -> dict[str, float]:
    """Per penalised infraction kind, the mean over routes of ``1 - factor`` it applied: the
    share of a route's score that kind took away on average (0 = never happened). This is
    what the bar chart of the paper's Figure 4 shows."""
    if not records:
        return {key: 0.0 for key in PENALISED_KEYS}
    per_route = [route_multipliers(r) for r in records]
    return {key: _mean([1.0 - m[key] for m in per_route]) for key in PENALISED_KEYS}


def score_std_dev(records: Sequence[dict], total_routes: Optional[int] = None) -> dict[str, float]:
    """Sample standard deviation of each score over routes (NaN for a single route)."""
    n = len(records) if total_routes is None else total_routes
    out = {}
    for key in SCORE_KEYS:
        if n <= 1:
            out[key] = math.nan
            continue
        mean = _mean([r["scores"][key] for r in records], n)
        out[key] = math.sqrt(sum((r["scores"][key] - mean) ** 2 for r in records) / (n - 1))
    return out


def status_counts(records: Sequence[dict]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in records:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    return counts


def summarize(records: Sequence[dict]) -> dict:
    """The summary of a set of route records.

    Keys: ``driving_score``, ``route_completion``, ``infraction_penalty`` (means over routes,
    0-100, 0-100 and 0-1), ``routes``, ``completed``, ``km_driven``, ``infraction_counts``,
    ``infractions_per_km`` (leaderboard definition, see the module docstring),
    ``infractions_per_km_pooled``, ``penalties`` (mean share of score lost per penalised kind),
    ``std_dev`` (sample std of each score), ``driving_score_stderr`` (the standard error of
    the mean DS: std / sqrt(routes); None for one route) and ``statuses``.
    """
    records = list(records)
    std = {k: (None if math.isnan(v) else v) for k, v in score_std_dev(records).items()}
    return {
        "driving_score": _mean([r["scores"]["score_composed"] for r in records]),
        "route_completion": _mean([r["scores"]["score_route"] for r in records]),
        "infraction_penalty": _mean([r["scores"]["score_penalty"] for r in records]),
        "routes": len(records),
        "completed": sum(1 for r in records if r["status"] == STATUS_COMPLETED),
        "km_driven": float(sum(route_km(r) for r in records)),
        "infraction_counts": infraction_counts(records),
        "infractions_per_km": infractions_per_km(records),
        "infractions_per_km_pooled": infractions_per_km_pooled(records),
        "penalties": penalties_incurred(records),
        "std_dev": std,
        "driving_score_stderr": (
            None if std["score_composed"] is None else std["score_composed"] / math.sqrt(len(records))
        ),
        "statuses": status_counts(records),
    }


def leaderboard_global_record(records: Sequence[dict], total_routes: Optional[int] = None) -> dict:
    """The ``_checkpoint.global_record`` the leaderboard writes: scores averaged over
    ``total_routes`` (default: the records; missing routes thus count as 0), infractions per km
    (leaderboard definition), sample std of the scores ('NaN' for one route), and the routes
    that did not complete under ``meta.exceptions``."""
    n = len(records) if total_routes is None else int(total_routes)
    if n <= 0:
        raise ValueError("leaderboard_global_record: total_routes must be >= 1")
    scores = {key: _mean([r["scores"][key] for r in records], n) for key in SCORE_KEYS}
    std = score_std_dev(records, n)
    exceptions = [[r["route_id"], r["index"], r["status"]] for r in records if r["status"] != STATUS_COMPLETED]
    failed = bool(exceptions)
    return {
        "route_id": -1,
        "index": -1,
        "status": "Failed" if failed else STATUS_COMPLETED,
        "infractions": infractions_per_km(records),
        "scores": scores,
        "scores_std_dev": {k: ("NaN" if math.isnan(v) else v) for k, v in std.items()},
        "meta": {"exceptions": exceptions} if failed else {},
    }
