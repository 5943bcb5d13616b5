"""Scan a dataset for every problem without training (``efficientfuser data check``).

A dataset is one root or several (:mod:`.roots`), checked one after the other into one report,
which also counts the routes and frames of each CARLA town (:func:`.tcp.town_of`)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from efficientfuser.config import Config

from .errors import FRAME_GAP, MISSING_FILE, NO_SAMPLES, DataError
from .images import read_rgb
from .roots import DataSpec, data_roots, describe_roots
from .sources import FolderSource, PackedSource, describe_empty, open_source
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


@dataclass
class CheckReport:
    path: str
    kind: str  # "folders" or "packed" ("folders+packed" for both, "unknown")
    routes: int = 0
    frames: int = 0
    samples: int = 0
    problems: list[DataError] = field(default_factory=list)
    roots: list[str] = field(default_factory=list)
    towns: dict[str, dict[str, int]] = field(default_factory=dict)  # town -> routes, frames

    @property
    def counts(self) -> dict[str, int]:
        return dict(sorted(Counter(p.kind for p in self.problems).items()))

    @property
    def ok(self) -> bool:
        return not self.problems

    def add_town(self, town: str, routes: int, frames: int) -> None:
        entry = self.towns.setdefault(town, {"routes": 0, "frames": 0})
        entry["routes"] += routes
        entry["frames"] += frames

    def sorted_towns(self) -> dict[str, dict[str, int]]:
        """The towns by name, routes without one last."""
        return dict(sorted(self.towns.items(), key=lambda kv: (kv[0] == NO_TOWN, kv[0])))

    def as_dict(self) -> dict:
        return {
            "path": self.path,
            "roots": self.roots,
            "source": self.kind,
            "routes": self.routes,
            "frames": self.frames,
            "samples": self.samples,
            "towns": self.sorted_towns(),
            "ok": self.ok,
            "counts": self.counts,
            "problems": [p.as_dict() for p in self.problems],
        }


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
        report.add_town(town_of(route.relative_to(src.root), src.root), 1, len(frames))
        report.problems += _gap_problems(route, frames)
        for frame in frames:
            _attempt(report, lambda: read_measurement(measurement_path(route, frame)))
            _attempt(report, lambda: read_supervision(supervision_path(route, frame), dim))
            _attempt(report, lambda: _check_image(image_path(route, frame), cfg.data.camera_size, decode, "rgb"))
            focus = focus_image_path(route, frame)
            if focus is not None:
                _attempt(report, lambda: _check_image(focus, None, decode, FOCUS_DIR))


def _check_packed(src: PackedSource, cfg: Config, report: CheckReport, decode: bool) -> None:
    report.frames += len(src)
    routes: dict[str, tuple[str, int]] = {}  # route -> (town, frames)
    for i in range(len(src)):
        raw = None

        def build() -> None:
            nonlocal raw
            route = src.route_name(i)
            town, count = routes.get(route, (town_of(route, src.path.parent), 0))
            routes[route] = (town, count + 1)
            raw = src.raw(i)

        if not _attempt(report, build) or raw is None:
            continue
        _attempt(report, lambda: _check_image(raw.image, cfg.data.camera_size, decode, "front_img"))
        if raw.focus_image is not None:
            _attempt(report, lambda: _check_image(raw.focus_image, None, decode, FOCUS_DIR))
    report.routes += len(routes)  # the image folders above rgb/
    for town, count in routes.values():
        report.add_town(town, 1, count)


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
    else:
        _check_folders(src, cfg, report, decode)
    if len(src) == 0:  # nothing to train on is a problem too
        report.problems.append(DataError(root, None, f"no samples ({describe_empty(src, cfg)})", kind=NO_SAMPLES))
    return "packed" if isinstance(src, PackedSource) else "folders"


def check_dataset(path: DataSpec, cfg: Config, decode_images: bool = True) -> CheckReport:
    """Every problem of the dataset at ``path`` (one root, several, list files), each a
    :class:`DataError` (file, field, kind)."""
    shown = str(path) if isinstance(path, (str, Path)) else describe_roots([Path(p) for p in path])
    try:
        roots = data_roots(path)
    except DataError as exc:
        return CheckReport(path=shown, kind="unknown", problems=[exc])
    report = CheckReport(path=shown, kind="", roots=[str(r) for r in roots])
    kinds = [_check_root(root, cfg, report, decode_images) for root in roots]
    report.kind = "+".join(k for k in ("folders", "packed", "unknown") if k in kinds)
    return report
