"""Scan a dataset for every problem without training (``efficientfuser data check``)."""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from efficientfuser.config import Config

from .errors import MISSING_FILE, NO_SAMPLES, DataError
from .images import read_rgb
from .sources import FolderSource, PackedSource, describe_empty, open_source
from .tcp import (FOCUS_DIR, focus_image_path, image_path, list_frames, measurement_path,
                  read_measurement, read_supervision, supervision_path)


@dataclass
class CheckReport:
    path: str
    kind: str                      # "folders" or "packed"
    routes: int = 0
    frames: int = 0
    samples: int = 0
    problems: list[DataError] = field(default_factory=list)

    @property
    def counts(self) -> dict[str, int]:
        return dict(sorted(Counter(p.kind for p in self.problems).items()))

    @property
    def ok(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict:
        return {"path": self.path, "source": self.kind, "routes": self.routes, "frames": self.frames,
                "samples": self.samples, "ok": self.ok, "counts": self.counts,
                "problems": [p.as_dict() for p in self.problems]}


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


def _check_folders(src: FolderSource, cfg: Config, report: CheckReport, decode: bool) -> None:
    report.routes = len(src.routes)
    report.samples = len(src)
    dim = cfg.model.feature_dim
    for route in src.routes:
        frames = list_frames(route)
        report.frames += len(frames)
        for frame in frames:
            _attempt(report, lambda: read_measurement(measurement_path(route, frame)))
            _attempt(report, lambda: read_supervision(supervision_path(route, frame), dim))
            _attempt(report, lambda: _check_image(image_path(route, frame), cfg.data.camera_size,
                                                  decode, "rgb"))
            focus = focus_image_path(route, frame)
            if focus is not None:
                _attempt(report, lambda: _check_image(focus, None, decode, FOCUS_DIR))


def _check_packed(src: PackedSource, cfg: Config, report: CheckReport, decode: bool) -> None:
    report.samples = report.frames = len(src)
    for i in range(len(src)):
        raw = None

        def build() -> None:
            nonlocal raw
            raw = src.raw(i)

        if not _attempt(report, build) or raw is None:
            continue
        _attempt(report, lambda: _check_image(raw.image, cfg.data.camera_size, decode, "front_img"))
        if raw.focus_image is not None:
            _attempt(report, lambda: _check_image(raw.focus_image, None, decode, FOCUS_DIR))


def check_dataset(path: str | Path, cfg: Config, decode_images: bool = True) -> CheckReport:
    """Every problem of the dataset at ``path``, each a :class:`DataError` (file, field, kind)."""
    try:
        src = open_source(path, cfg)
    except DataError as exc:
        return CheckReport(path=str(path), kind="unknown", problems=[exc])
    if isinstance(src, PackedSource):
        report = CheckReport(path=str(path), kind="packed")
        _check_packed(src, cfg, report, decode_images)
    else:
        report = CheckReport(path=str(path), kind="folders")
        _check_folders(src, cfg, report, decode_images)
    if report.samples == 0:          # nothing to train on is a problem too
        report.problems.append(DataError(path, None, f"no samples ({describe_empty(src, cfg)})",
                                         kind=NO_SAMPLES))
    return report
