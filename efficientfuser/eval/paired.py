"""Two results files compared drive by drive: the paired difference of their driving scores.

Two policies evaluated on the same routes, repetitions and traffic seeds face the same traffic
on every drive, so the difference of their scores drive by drive cancels most of the spread
between routes: its interval is far narrower than one drawn from the two means alone. A drive
is keyed by :func:`drive_key`, ``(route, repetition, traffic seed)``, read from the record's
``meta.repetition`` and ``meta.traffic_seed``; both files must hold the same drives, each once.

The difference is ``A - B``: the mean over drives of ``score_composed`` of A minus that of B,
with its standard error and the 95 % interval of Student's t for ``n - 1`` degrees of freedom.
"""

from __future__ import annotations

import math
import re
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from efficientfuser.errors import CommandError
from efficientfuser.eval.records import ResultsError
from efficientfuser.eval.results import read_results

# "sim-short_07_rep2": repetition 2 of sim-short_07 (repetition 0 has no suffix)
_REPETITION_SUFFIX = re.compile(r"_rep(\d+)$")
DRIVE_FIELDS: tuple[str, ...] = ("repetition", "traffic_seed")


# ----------------------------------------------------------------------------------------------
# Student's t


def _incomplete_beta(x: float, a: float, b: float) -> float:
    """The regularised incomplete beta function I_x(a, b), by its continued fraction."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1.0) / (a + b + 2.0):  # the fraction converges fast below this point
        return 1.0 - _incomplete_beta(1.0 - x, b, a)
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    tiny, c, d = 1e-300, 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    fraction = d
    for m in range(1, 500):
        for numerator in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            fraction *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return math.exp(log_front) * fraction / a


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with ``df`` degrees of freedom."""
    tail = 0.5 * _incomplete_beta(df / (df + t * t), df / 2.0, 0.5)
    return 1.0 - tail if t > 0 else tail


def t_quantile(p: float, df: float) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom (``t_quantile(0.975, 4)``
    is 2.776), by bisection of :func:`t_cdf` to full float precision."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if not df > 0:
        raise ValueError(f"df must be > 0, got {df}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    low, high = 0.0, 1.0
    while t_cdf(high, df) < p:
        low, high = high, 2.0 * high
    for _ in range(200):
        mid = 0.5 * (low + high)
        if mid in (low, high):
            break
        low, high = (mid, high) if t_cdf(mid, df) < p else (low, mid)
    return 0.5 * (low + high)


# ----------------------------------------------------------------------------------------------
# drives


def drive_key(record: dict, source: str = "records") -> tuple[str, int, int]:
    """``(route, repetition, traffic seed)`` of a record: its route id without a ``_rep<k>``
    suffix, ``meta.repetition`` and ``meta.traffic_seed``. Raises :class:`ResultsError` naming
    ``source``, the record and the field when one is missing or not an integer, or when the
    route id's suffix names another repetition than ``meta.repetition``."""
    route_id = str(record.get("route_id", "?"))
    where = f"{source}: route_id={route_id!r} (index {record.get('index', '?')})"
    meta = record.get("meta")
    meta = meta if isinstance(meta, dict) else {}
    values = []
    for field in DRIVE_FIELDS:
        if field not in meta:
            raise ResultsError(f"{where}: meta.{field}: missing (needed to pair the drives of two files)")
        value = meta[field]
        if not isinstance(value, int) or isinstance(value, bool):
            raise ResultsError(f"{where}: meta.{field}: must be an integer, got {value!r}")
        values.append(value)
    repetition, traffic_seed = values
    match = _REPETITION_SUFFIX.search(route_id)
    if match is not None and int(match.group(1)) != repetition:
        raise ResultsError(
            f"{where}: meta.repetition: {repetition}, but the route id names repetition {int(match.group(1))}"
        )
    base = route_id[: match.start()] if match is not None else route_id
    return base, repetition, traffic_seed


def describe_drive(key: tuple[str, int, int]) -> str:
    """A drive's key in words, as the errors name it."""
    route, repetition, traffic_seed = key
    return f"route {route} repetition {repetition} traffic seed {traffic_seed}"


def _scores_by_drive(records: Sequence[dict], name: str) -> dict[tuple[str, int, int], float]:
    """Each drive's ``score_composed``, in file order; a drive given twice is refused."""
    out: dict[tuple[str, int, int], float] = {}
    first: dict[tuple[str, int, int], int] = {}
    for i, record in enumerate(records):
        key = drive_key(record, name)
        if key in out:
            raise ResultsError(
                f"{name}: record {i} repeats the drive of record {first[key]} ({describe_drive(key)}); "
                "one drive would be counted twice"
            )
        first[key] = i
        out[key] = float(record["scores"]["score_composed"])
    return out


# ----------------------------------------------------------------------------------------------
# the paired difference


@dataclass(frozen=True)
class PairedDifference:
    """``A - B`` over ``n`` paired drives: the mean driving-score difference, its standard error
    and 95 % interval; ``resolved`` when the interval excludes 0."""

    a_name: str
    b_name: str
    n: int
    mean: float
    stderr: float
    ci95: tuple[float, float]
    mean_a: float
    mean_b: float
    resolved: bool

    def to_json(self) -> dict[str, Any]:
        return {
            "a": self.a_name,
            "b": self.b_name,
            "drives": self.n,
            "mean_a": self.mean_a,
            "mean_b": self.mean_b,
            "mean": self.mean,
            "stderr": self.stderr,
            "ci95": [self.ci95[0], self.ci95[1]],
            "resolved": self.resolved,
        }


def paired_difference(
    a_records: Sequence[dict], b_records: Sequence[dict], a_name: str, b_name: str
) -> PairedDifference:
    """The paired difference ``A - B`` of two files' records (see the module docstring).

    Raises :class:`ResultsError` naming the file when a record lacks ``meta.repetition`` or
    ``meta.traffic_seed``, when one file holds a drive twice, when a drive of one file is not in
    the other (the first such drive is named), or when fewer than 2 drives pair up.
    """
    a_scores = _scores_by_drive(a_records, a_name)
    b_scores = _scores_by_drive(b_records, b_name)
    for holder, scores, other, other_name in (
        (a_name, a_scores, b_scores, b_name),
        (b_name, b_scores, a_scores, a_name),
    ):
        missing = next((key for key in scores if key not in other), None)
        if missing is not None:
            raise ResultsError(
                f"{other_name}: no drive {describe_drive(missing)}, which {holder} holds; "
                "both files must hold the same drives (routes, repetitions, traffic seeds)"
            )
    n = len(a_scores)
    if n < 2:
        raise ResultsError(f"{a_name}, {b_name}: {n} paired drive(s); the interval needs at least 2")
    differences = [a_scores[key] - b_scores[key] for key in a_scores]
    mean = statistics.fmean(differences)
    stderr = statistics.stdev(differences) / math.sqrt(n)
    half = t_quantile(0.975, n - 1) * stderr
    low, high = mean - half, mean + half
    return PairedDifference(
        a_name=a_name,
        b_name=b_name,
        n=n,
        mean=mean,
        stderr=stderr,
        ci95=(low, high),
        mean_a=statistics.fmean(a_scores.values()),
        mean_b=statistics.fmean(b_scores.values()),
        resolved=low > 0.0 or high < 0.0,
    )


def compare_files(paths: Sequence[str | Path]) -> PairedDifference:
    """:func:`paired_difference` of two results files, ``A B``, each read and checked."""
    if len(paths) != 2:
        raise CommandError(f"--compare: give two results files, A B; got {len(paths)}")
    a_path, b_path = (str(p) for p in paths)
    return paired_difference(read_results(a_path), read_results(b_path), a_path, b_path)


def format_difference(diff: PairedDifference) -> str:
    """The comparison as a small plain-text table."""
    low, high = diff.ci95
    if diff.resolved:
        verdict = f"yes: {diff.a_name if diff.mean > 0 else diff.b_name} scores higher"
    else:
        verdict = "no: more drives are needed to tell them apart"
    return "\n".join(
        [
            f"drives               {diff.n} (paired by route, repetition and traffic seed)",
            f"DS A                 {diff.mean_a:.3f}  {diff.a_name}",
            f"DS B                 {diff.mean_b:.3f}  {diff.b_name}",
            f"difference A - B     {diff.mean:+.3f}  (stderr {diff.stderr:.3f})",
            f"95 % interval        [{low:+.3f}, {high:+.3f}]",
            f"excludes zero        {verdict}",
        ]
    )
