"""Scan a dataset for every problem without training (``efficientfuser data check``).

A dataset is one root or several (:mod:`.roots`), checked one after the other into one report,
which also counts the routes and frames of each town: a route's ``episode.json`` town where it
has one (:func:`.writer.read_episode_meta`), else its CARLA town by its path (:func:`.tcp.town_of`).
Bench2Drive route folders are checked by :func:`.bench2drive.check_route` (its NaN compasses
are warnings).
Validation data (``--val``) is checked into a report of its own, and the two compared: a route
folder or a town in both, and episodes of a validation or test split among the training data,
are warnings (:func:`split_warnings`, :func:`val_warnings`)."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from efficientfuser.config import Config

from .bench2drive import check_route
from .errors import FRAME_GAP, MISSING_FILE, NO_SAMPLES, DataError
from .images import read_rgb
from .roots import DataSpec, data_roots, describe_roots
from .sources import Bench2DriveSource, FolderSource, PackedSource, describe_empty, open_source
from .tcp import (
    FOCUS_DIR,
    NO_TOWN,
    focus_image_path,
    frame_gaps,
    image_path,
    list_frames,
    measurement_path,
    read_measurement,
    read_supervision,
    supervision_path,
    town_of,
)
from .writer import read_episode_meta

HELD_OUT_SPLITS = ("val", "test")  # splits whose episodes do not belong among training data


@dataclass
class CheckReport:
    path: str
    kind: str  # "folders", "bench2drive" or "packed" ("folders+packed" for both, "unknown")
    routes: int = 0
    frames: int = 0
    samples: int = 0
    problems: list[DataError] = field(default_factory=list)
    roots: list[str] = field(default_factory=list)
    town_frames: Counter[str] = field(default_factory=Counter)
    town_routes: Counter[str] = field(default_factory=Counter)
    split_frames: Counter[tuple[str, str]] = field(default_factory=Counter)  # (town, split) -> frames
    route_folders: dict[str, tuple[str, int]] = field(default_factory=dict)  # real path -> (as found, frames)
    warnings: list[str] = field(default_factory=list)
    val: Optional[CheckReport] = None  # the --val data's own report

    @property
    def counts(self) -> dict[str, int]:
        return dict(sorted(Counter(p.kind for p in self.problems).items()))

    @property
    def ok(self) -> bool:
        """No problem here nor in the --val data (warnings do not count)."""
        return not self.problems and (self.val is None or self.val.ok)

    def add_route(self, shown: Path, town: str, frames: int, split: Optional[str]) -> None:
        """One route folder (``shown``: the way it was found) of ``town``, ``frames`` frames."""
        self.town_routes[town] += 1
        self.town_frames[town] += frames
        if split is not None:
            self.split_frames[(town, split)] += frames
        self.route_folders.setdefault(os.path.realpath(shown), (str(shown), frames))

    def sorted_towns(self) -> list[str]:
        """The towns by name, routes without one last."""
        return sorted(self.town_routes, key=lambda town: (town == NO_TOWN, town))

    def splits(self) -> dict[str, int]:
        """Frames of each split, of the episodes that record one."""
        out: Counter[str] = Counter()
        for (_, split), frames in self.split_frames.items():
            out[split] += frames
        return dict(sorted(out.items()))

    def as_dict(self) -> dict[str, Any]:
        towns = self.sorted_towns()
        return {
            "path": self.path,
            "roots": self.roots,
            "source": self.kind,
            "routes": self.routes,
            "frames": self.frames,
            "samples": self.samples,
            "towns": {town: self.town_frames[town] for town in towns},
            "town_routes": {town: self.town_routes[town] for town in towns},
            "splits": self.splits(),
            "ok": self.ok,
            "counts": self.counts,
            "problems": [p.as_dict() for p in self.problems],
            "warnings": self.warnings,
            "val": None if self.val is None else self.val.as_dict(),
        }


def _meta_town(meta: Optional[dict[str, Any]], route: str | Path, root: str | Path) -> tuple[str, Optional[str]]:
    """(town, split) of a route: its ``episode.json``'s where given, else the town by its path."""
    meta = meta or {}
    return meta.get("town") or town_of(route, root), meta.get("split")


def _attempt(report: CheckReport, step: Callable[[], object]) -> bool:
    try:
        step()
        return True
    except DataError as exc:
        report.problems.append(exc)
        return False


def _check_image(path: Path, hw: tuple[int, int] | None, decode: bool, field_name: str) -> None:
    if decode:
        read_rgb(path, hw, field=field_name)
    elif not path.is_file():
        raise DataError(path, field_name, "file is missing", kind=MISSING_FILE)


def _gap_problems(route: Path, frames: list[int]) -> list[DataError]:
    """One problem per place the route's frame numbers skip, naming the frame after it."""
    problems = []
    for a, b in frame_gaps(frames):
        what = f"skip from {a:04d} to {b:04d} ({b - a - 1} missing)" if b > a else f"give {b:04d} twice"
        problems.append(
            DataError(measurement_path(route, b), None, f"frame numbers {what}; no sample spans it", kind=FRAME_GAP)
        )
    return problems


def _check_folders(src: FolderSource, cfg: Config, report: CheckReport, decode: bool) -> None:
    report.routes += len(src.routes)
    dim = cfg.model.feature_dim
    for route in src.routes:
        frames = list_frames(route)
        report.frames += len(frames)
        town, split = _meta_town(read_episode_meta(route), route.relative_to(src.root), src.root)
        report.add_route(route, town, len(frames), split)
        report.problems += _gap_problems(route, frames)
        for frame in frames:
            _attempt(report, lambda: read_measurement(measurement_path(route, frame)))
            _attempt(report, lambda: read_supervision(supervision_path(route, frame), dim))
            _attempt(report, lambda: _check_image(image_path(route, frame), cfg.data.recorded_hw, decode, "rgb"))
            focus = focus_image_path(route, frame)
            if focus is not None:
                _attempt(report, lambda: _check_image(focus, None, decode, FOCUS_DIR))


def _check_packed(src: PackedSource, cfg: Config, report: CheckReport, decode: bool) -> None:
    report.frames += len(src)
    routes: Counter[str] = Counter()  # route -> frames
    for i in range(len(src)):
        raw = None

        def build() -> None:
            nonlocal raw
            routes[src.route_name(i)] += 1
            raw = src.raw(i)

        if not _attempt(report, build) or raw is None:
            continue
        _attempt(report, lambda: _check_image(raw.image, cfg.data.recorded_hw, decode, "front_img"))
        if raw.focus_image is not None:
            _attempt(report, lambda: _check_image(raw.focus_image, None, decode, FOCUS_DIR))
    report.routes += len(routes)  # the image folders above rgb/
    for route, count in routes.items():
        folder = src.base / route  # where the index's images are (its episode.json, if any)
        meta = read_episode_meta(folder) if folder.is_dir() else None
        town, split = _meta_town(meta, route, src.path.parent)
        report.add_route(folder, town, count, split)


def _check_bench2drive(src: Bench2DriveSource, report: CheckReport, decode: bool) -> None:
    report.routes += len(src.routes)
    for route in src.routes:
        found = check_route(src, route, decode)
        report.frames += found.frames
        report.add_route(route, found.town, found.frames, None)
        report.problems += found.problems
        report.warnings += found.warnings


def _check_root(root: Path, cfg: Config, report: CheckReport, decode: bool) -> str:
    """Check one root into ``report``; returns its kind."""
    try:
        src = open_source(root, cfg)
    except DataError as exc:
        report.problems.append(exc)
        return "unknown"
    report.samples += len(src)
    if isinstance(src, PackedSource):
        _check_packed(src, cfg, report, decode)
    elif isinstance(src, Bench2DriveSource):
        _check_bench2drive(src, report, decode)
    else:
        _check_folders(src, cfg, report, decode)
    if len(src) == 0:  # nothing to train on is a problem too
        report.problems.append(DataError(root, None, f"no samples ({describe_empty(src, cfg)})", kind=NO_SAMPLES))
    if isinstance(src, Bench2DriveSource):
        return "bench2drive"
    return "packed" if isinstance(src, PackedSource) else "folders"


def _check_roots(path: DataSpec, cfg: Config, decode_images: bool) -> CheckReport:
    shown = str(path) if isinstance(path, (str, Path)) else describe_roots([Path(p) for p in path])
    try:
        roots = data_roots(path)
    except DataError as exc:
        return CheckReport(path=shown, kind="unknown", problems=[exc])
    report = CheckReport(path=shown, kind="", roots=[str(r) for r in roots])
    kinds = [_check_root(root, cfg, report, decode_images) for root in roots]
    report.kind = "+".join(k for k in ("folders", "bench2drive", "packed", "unknown") if k in kinds)
    return report


def split_warnings(report: CheckReport) -> list[str]:
    """One line for each town whose episodes of a validation or test split are in ``report``
    (training data)."""
    return [
        f"{report.path}: {frames} frames from town {town} (split {split}) among training data"
        for (town, split), frames in sorted(report.split_frames.items())
        if split in HELD_OUT_SPLITS and frames > 0
    ]


def val_warnings(train: CheckReport, val: CheckReport) -> list[str]:
    """One line for each route folder (by its real path) in both the training and the
    validation data, and for each town (of a name: not :data:`.tcp.NO_TOWN`) in both."""
    lines = []
    for real in sorted(set(train.route_folders) & set(val.route_folders)):
        shown, frames = train.route_folders[real]
        lines.append(f"{shown}: route folder in both the training data and --val {val.path} ({frames} frames)")
    for town in train.sorted_towns():
        if town != NO_TOWN and val.town_routes.get(town):
            lines.append(
                f"{train.path}: town {town} is in both the training data ({train.town_frames[town]} frames) "
                f"and --val {val.path} ({val.town_frames[town]} frames)"
            )
    return lines


def check_dataset(
    path: DataSpec, cfg: Config, decode_images: bool = True, val: Optional[DataSpec] = None
) -> CheckReport:
    """Every problem of the dataset at ``path`` (one root, several, list files), each a
    :class:`DataError` (file, field, kind); ``val``, validation data, is checked too (the
    report's ``val``), and the warnings name what the two share. A malformed ``episode.json``
    raises its :class:`DataError`: without it the towns and splits compared are unknown."""
    report = _check_roots(path, cfg, decode_images)
    report.warnings += split_warnings(report)
    if val is not None:
        report.val = _check_roots(val, cfg, decode_images)
        report.warnings += val_warnings(report, report.val)
    return report
