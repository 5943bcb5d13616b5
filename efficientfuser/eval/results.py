"""Leaderboard results files: reading, writing and merging them.

A results file holds ``_checkpoint`` (``global_record``, ``progress``, ``records``), the
``values``/``labels`` of the global record, ``entry_status``/``eligible`` and ``sensors``, as
leaderboard 1.0's ``statistics_manager.py`` writes it. :func:`write_results` writes the embedded
simulator's records in that layout, so its files read exactly like the leaderboard's;
:func:`read_results` reads either and checks every record (:func:`records.validate_record`),
naming the file, the record and the field at fault.

Merging several files (parallel shards, repetitions): all records are kept, in file order;
records sharing a ``route_id`` (the leaderboard's repetitions, or the same route run on
different shards) are all counted, so every mean is over all records. Giving the same file
twice is refused, since it would silently double every route, and so is a record repeated
within one file (the same ``route_id`` and ``index``: one drive).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Optional

from efficientfuser import safe_json
from efficientfuser.atomic import write_text
from efficientfuser.eval.records import INFRACTION_KEYS, INFRACTION_LABELS, ResultsError, validate_record
from efficientfuser.eval.scoring import leaderboard_global_record, summarize

# ----------------------------------------------------------------------------------------------
# writing


def entry_status(records: Sequence[dict], total_routes: int) -> tuple[str, bool]:
    """The leaderboard's ``(entry_status, eligible)`` for a finished run.

    ``Finished with missing data`` (not eligible) when routes are missing; otherwise
    ``Finished with agent errors`` when any status mentions the agent (note: the leaderboard's
    test is the substring "Agent", so a route deviation or timeout counts too), else
    ``Finished``.
    """
    if len(records) != total_routes:
        return "Finished with missing data", False
    if any("Agent" in str(r.get("status", "")) for r in records):
        return "Finished with agent errors", True
    return "Finished", True


def write_results(
    path: str | Path,
    records: Sequence[dict],
    total_routes: Optional[int] = None,
    sensors: Optional[list] = None,
    entry_status_override: Optional[str] = None,
) -> Path:
    """Write a leaderboard-style results JSON (``_checkpoint`` with global_record, progress and
    records; ``values``/``labels``; ``entry_status``/``eligible``; ``sensors``).

    ``total_routes`` defaults to ``len(records)``; fewer records than that is a partial run
    (``progress`` says so and the entry is ``Finished with missing data``).
    """
    path = Path(path)
    records = [validate_record(r, str(path), i) for i, r in enumerate(records)]
    total = len(records) if total_routes is None else int(total_routes)
    if total < len(records):
        raise ValueError(f"{path}: total_routes={total} is less than the {len(records)} records")
    global_record = leaderboard_global_record(records, total) if records else {}
    status, eligible = entry_status(records, total)
    if entry_status_override is not None:
        status = entry_status_override
    data: dict[str, Any] = {
        "_checkpoint": {
            "global_record": global_record,
            "progress": [len(records), total],
            "records": records,
        },
        "entry_status": status,
        "eligible": eligible,
        "sensors": list(sensors or []),
        "labels": ["Avg. driving score", "Avg. route completion", "Avg. infraction penalty"]
        + [INFRACTION_LABELS[k] for k in INFRACTION_KEYS],
        "values": _values(global_record),
    }
    write_text(path, json.dumps(data, indent=4, sort_keys=True))
    return path


def _values(global_record: dict) -> list[str]:
    if not global_record:
        return []
    scores, infractions = global_record["scores"], global_record["infractions"]
    numbers = [scores["score_composed"], scores["score_route"], scores["score_penalty"]]
    numbers += [infractions[k] for k in INFRACTION_KEYS]
    return [f"{v:.3f}" for v in numbers]


# ----------------------------------------------------------------------------------------------
# reading and merging


def check_repeats(records: Sequence[dict], source: str) -> None:
    """Refuse a route record given twice in one file: within a file (a leaderboard's, a merge of
    its shards, the embedded simulator's) each ``(route_id, index)`` is one drive, repetitions
    included, so a repeat would count one drive twice."""
    first: dict[tuple, int] = {}
    for i, r in enumerate(records):
        key = (r["route_id"], r["index"])
        j = first.setdefault(key, i)
        if j != i:
            raise ResultsError(
                f"{source}: record {i} (route_id={key[0]!r}, index {key[1]}) repeats record {j}; "
                "one drive would be counted twice"
            )


def read_checkpoint(path: str | Path) -> dict:
    """The whole results file, with every record checked (see :func:`read_results`)."""
    path = Path(path)
    if not path.exists():
        raise ResultsError(f"{path}: no such results file")
    if not path.is_file():
        raise ResultsError(f"{path}: not a file (give the results JSON files, e.g. {path}/*.json)")
    try:
        data = safe_json.read_json(path)
    except safe_json.JSONFileError as exc:
        raise ResultsError(str(exc)) from None
    if not isinstance(data, dict) or not isinstance(data.get("_checkpoint"), dict):
        raise ResultsError(f"{path}: _checkpoint: missing; not a leaderboard results file")
    checkpoint = data["_checkpoint"]
    records = checkpoint.get("records")
    if not isinstance(records, list):
        raise ResultsError(f"{path}: _checkpoint.records: missing or not a list")
    checkpoint["records"] = [validate_record(r, str(path), i) for i, r in enumerate(records)]
    check_repeats(checkpoint["records"], str(path))
    progress = checkpoint.get("progress", [])
    if progress and (
        not isinstance(progress, list) or len(progress) != 2 or not all(isinstance(v, int) for v in progress)
    ):
        raise ResultsError(f"{path}: _checkpoint.progress: must be [done, total], got {progress!r}")
    return data


def read_results(path: str | Path) -> list[dict]:
    """The checked route records of one leaderboard (or embedded simulator) results file.

    Raises :class:`ResultsError` for invalid JSON, a missing ``_checkpoint.records``, or a
    record with a missing key, a wrong type, a NaN/inf score or an unfinished (``Started``)
    status; the message names the file, the record index and route id, and the field.
    """
    return read_checkpoint(path)["_checkpoint"]["records"]


def merge_results(paths: Sequence[str | Path]) -> list[dict]:
    """All records of several results files, in order (see the module docstring for the rule)."""
    seen: set[Path] = set()
    records: list[dict] = []
    for p in paths:
        resolved = Path(p).resolve()
        if resolved in seen:
            raise ResultsError(f"{p}: given twice; its routes would be counted twice")
        seen.add(resolved)
        records.extend(read_results(p))
    if not records:
        raise ResultsError(f"{', '.join(str(p) for p in paths) or 'files'}: no route records to score")
    return records


def summarize_files(paths: Sequence[str | Path]) -> dict:
    """:func:`summarize` of the merged records of ``paths``, with ``files`` added."""
    summary = summarize(merge_results(paths))
    summary["files"] = [str(p) for p in paths]
    return summary
