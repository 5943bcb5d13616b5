"""Where samples come from: route folders, or TCP's packed per-town index, or Bench2Drive's
route folders (:mod:`.bench2drive`).

Both produce :class:`RawSample` (global frame, paths to images); :mod:`.sample` turns one
into tensors. Samples of route folders are ordered by route path, then frame number; a frame
needs ``model.num_waypoints`` later frames in its route, numbered without a gap, to be a sample. Several roots
(:mod:`.roots`) are one :class:`MultiSource`: their samples one after the other, in the order
the roots are given.
"""

from __future__ import annotations

import bisect
import fnmatch
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from efficientfuser.config import Config

from .bench2drive import Bench2DriveRoutes, route_layouts
from .errors import BAD_VALUE, MISSING_FILE, MISSING_KEY, NON_FINITE, DataError
from .roots import describe_roots
from .safe_pickle import load_npy
from .tcp import (
    FOCUS_DIR,
    MEAS_DIR,
    Measurement,
    Supervision,
    find_routes,
    focus_image_path,
    frame_gaps,
    image_path,
    list_frames,
    measurement_path,
    parse_measurement,
    parse_supervision,
    read_measurement,
    read_supervision,
    sample_positions,
    supervision_path,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RawSample:
    """One sample before conversion: ego state and futures in the global frame."""

    where: str  # for messages: the route frame or the packed entry
    image: Path
    focus_image: Optional[Path]
    ego: Measurement
    future_xy: np.ndarray  # (num_waypoints, 2) north, east metres
    supervision: Supervision
    future_supervision: list[Supervision]  # future_steps entries


def needed_future(cfg: Config) -> int:
    """Recorded frames needed after a sample: its waypoints and future control steps are every
    ``data.waypoint_stride``-th of them."""
    return cfg.data.waypoint_stride * max(cfg.model.num_waypoints, cfg.model.future_steps)


def _log_gaps(route: Path, frames: list[int]) -> None:
    gaps = frame_gaps(frames)
    if gaps:
        shown = ", ".join(f"{a:04d} -> {b:04d}" for a, b in gaps[:3]) + (", ..." if len(gaps) > 3 else "")
        log.warning("%s: frame numbers skip (%s); no sample spans a gap", route, shown)


class FolderSource:
    """Samples straight from route folders found under ``root``. Each frame's measurement and
    supervision are parsed once and kept (a few hundred bytes each; a sample reads its own and
    its future frames', so without the cache every frame is parsed ~9 times an epoch)."""

    def __init__(self, root: str | Path, cfg: Config) -> None:
        self.root = Path(root)
        self.cfg = cfg
        n_future = needed_future(cfg)
        self.routes = find_routes(self.root)
        self.frames: dict[Path, list[int]] = {r: list_frames(r) for r in self.routes}
        # (route, position of the frame in its route's frame list)
        self.index: list[tuple[Path, int]] = [
            (route, pos) for route in self.routes for pos in sample_positions(self.frames[route], n_future)
        ]
        for route in self.routes:
            _log_gaps(route, self.frames[route])
        self._measurements: dict[tuple[Path, int], Measurement] = {}
        self._supervisions: dict[tuple[Path, int], Supervision] = {}

    def _measurement(self, route: Path, frame: int) -> Measurement:
        key = (route, frame)
        if key not in self._measurements:
            self._measurements[key] = read_measurement(measurement_path(route, frame))
        return self._measurements[key]

    def _supervision(self, route: Path, frame: int) -> Supervision:
        key = (route, frame)
        if key not in self._supervisions:
            self._supervisions[key] = read_supervision(supervision_path(route, frame), self.cfg.model.feature_dim)
        return self._supervisions[key]

    def __len__(self) -> int:
        return len(self.index)

    def describe(self, i: int) -> str:
        route, pos = self.index[i]
        return f"{route} frame {self.frames[route][pos]:04d}"

    def route_name(self, i: int) -> str:
        """The route folder of sample ``i``, relative to ``root`` (``expert/train_0003``)."""
        return self.index[i][0].relative_to(self.root).as_posix()

    def state(self, i: int) -> tuple[float, np.ndarray]:
        """(speed, expert action) of sample ``i``, read without its images and futures."""
        route, pos = self.index[i]
        frame = self.frames[route][pos]
        return self._measurement(route, frame).speed, self._supervision(route, frame).action

    def raw(self, i: int) -> RawSample:
        route, pos = self.index[i]
        frames = self.frames[route]
        frame = frames[pos]
        n_wp, n_fut = self.cfg.model.num_waypoints, self.cfg.model.future_steps
        k = self.cfg.data.waypoint_stride
        ego = self._measurement(route, frame)
        future = [self._measurement(route, f) for f in frames[pos + k : pos + k * n_wp + 1 : k]]
        sup = self._supervision(route, frame)
        fut_sup = [self._supervision(route, f) for f in frames[pos + k : pos + k * n_fut + 1 : k]]
        return RawSample(
            where=f"{route} frame {frame:04d}",
            image=image_path(route, frame),
            focus_image=focus_image_path(route, frame),
            ego=ego,
            future_xy=np.array([[m.north, m.east] for m in future], dtype=np.float64).reshape(-1, 2),
            supervision=sup,
            future_supervision=fut_sup,
        )


class Bench2DriveSource(Bench2DriveRoutes):
    """Samples of Bench2Drive route folders under ``root`` (:mod:`.bench2drive`)."""

    def __init__(self, root: str | Path, cfg: Config) -> None:
        super().__init__(root, cfg, needed_future(cfg))

    def raw(self, i: int) -> RawSample:
        return RawSample(**self.raw_fields(i))


# ----------------------------------------------------------------------------------------------
# packed index

PACKED_REQUIRED = (
    "front_img",
    "input_x",
    "input_y",
    "input_theta",
    "speed",
    "x_target",
    "y_target",
    "target_command",
    "action",
    "future_x",
    "future_y",
)
# The packer swaps axes: input_x = meas['y'] (east), input_y = meas['x'] (north); same for the
# targets and the future positions. Shown in errors under the packed name.
_PACKED_MEAS_NAMES = {
    "x": "input_y",
    "y": "input_x",
    "theta": "input_theta",
    "speed": "speed",
    "x_target": "y_target",
    "y_target": "x_target",
    "target_command": "target_command",
}
_PACKED_SUP = {
    "action": "action",
    "action_mu": "action_mu",
    "action_sigma": "action_sigma",
    "features": "feature",
    "only_ap_brake": "only_ap_brake",
    "value": "value",
}


def _is_list(value: Any) -> bool:
    """A list, tuple or array of at least one dimension (what has an entry per sample or step)."""
    return isinstance(value, (list, tuple)) or (isinstance(value, np.ndarray) and value.ndim >= 1)


def _first_path(entry: Any) -> str:
    """``front_img`` entries are a path or a list of paths (TCP: a one-element list)."""
    if isinstance(entry, (list, tuple)) and entry:
        entry = entry[0]
    if isinstance(entry, np.ndarray) and entry.size:
        entry = entry.reshape(-1)[0]
    if not isinstance(entry, (str, np.str_)):
        raise ValueError(f"not a path: {entry!r}")
    return str(entry)


class PackedSource:
    """Samples from TCP's ``packed_data.npy`` (a pickled dict of equal-length lists).

    Image paths relative to the index are tried against its folder, then the folders above
    (TCP stores them relative to the dataset root, the parent of the town folder).
    """

    def __init__(self, path: str | Path, cfg: Config) -> None:
        self.path = Path(path)
        self.cfg = cfg
        data = load_npy(self.path)
        if not isinstance(data, dict):
            raise DataError(self.path, None, f"must hold a pickled dict of lists, got {type(data).__name__}")
        for key in PACKED_REQUIRED:
            if key not in data:
                raise DataError(self.path, key, "missing key", kind=MISSING_KEY)
            if not _is_list(data[key]):
                raise DataError(
                    self.path,
                    key,
                    f"must be a list with an entry per sample, got {type(data[key]).__name__}",
                    kind=BAD_VALUE,
                )
        n = len(data["front_img"])
        for key, values in data.items():
            if _is_list(values) and len(values) != n:
                raise DataError(self.path, key, f"has {len(values)} entries, front_img has {n}")
        self.data = data
        self.n = n
        self.base = self._find_base()

    def _find_base(self) -> Path:
        here = self.path.parent
        if self.n == 0:
            return here
        try:
            first = Path(_first_path(self.data["front_img"][0]))
        except ValueError:
            return here
        for base in (here, here.parent, here.parent.parent):
            if (base / first).is_file():
                return base
        return here

    def __len__(self) -> int:
        return self.n

    def describe(self, i: int) -> str:
        return f"{self.path} sample {i}"

    def route_name(self, i: int) -> str:
        """The route folder of sample ``i``: its image path's folder above ``rgb/``, as stored."""
        try:
            return Path(_first_path(self.data["front_img"][i])).parent.parent.as_posix()
        except ValueError as exc:
            raise DataError(self.path, f"front_img[{i}]", str(exc)) from None

    def state(self, i: int) -> tuple[float, np.ndarray]:
        """(speed, expert action) of sample ``i``, read without its images and futures."""
        return self._ego(i).speed, self._supervision(i, None).action

    def _ego(self, i: int) -> Measurement:
        meas = {k: self.data[packed][i] for k, packed in _PACKED_MEAS_NAMES.items()}
        return parse_measurement(meas, f"{self.path} sample {i}", _PACKED_MEAS_NAMES)

    def _image(self, i: int) -> Path:
        """The image of sample ``i``: a path relative to the dataset root, and inside it (an
        index that points elsewhere on the machine is refused, not followed)."""
        try:
            rel = Path(_first_path(self.data["front_img"][i]))
        except ValueError as exc:
            raise DataError(self.path, f"front_img[{i}]", str(exc)) from None
        path = self.base / rel
        if rel.is_absolute() or not path.resolve().is_relative_to(self.base.resolve()):
            raise DataError(
                self.path,
                f"front_img[{i}]",
                f"{rel} lies outside the dataset root {self.base} (TCP's index holds paths relative to it)",
                kind=BAD_VALUE,
            )
        return path

    def _future(self, key: str, i: int, count: int) -> Sequence[Any]:
        """The first ``count`` entries of a future list, every ``data.waypoint_stride``-th."""
        values = self.data[key][i]
        k = self.cfg.data.waypoint_stride
        if not _is_list(values):
            raise DataError(
                self.path, f"{key}[{i}]", f"must be a list of future steps, got {type(values).__name__}", kind=BAD_VALUE
            )
        if len(values) < k * count:
            raise DataError(
                self.path,
                f"{key}[{i}]",
                f"has {len(values)} steps, need {k * count}" + (f" (data.waypoint_stride {k})" if k > 1 else ""),
                kind=BAD_VALUE,
            )
        return values[k - 1 : k * count : k]

    def _supervision(self, i: int, step: Optional[int]) -> Supervision:
        d: dict[str, Any] = {}
        for key, packed in _PACKED_SUP.items():
            name = packed if step is None else f"future_{packed}"
            if name in self.data:
                d[key] = self.data[name][i] if step is None else self._future(name, i, step + 1)[step]
        where = f"{self.path} sample {i}" + ("" if step is None else f" future step {step}")
        names = {k: (v if step is None else f"future_{v}") for k, v in _PACKED_SUP.items()}
        return parse_supervision(d, where, self.cfg.model.feature_dim, names)

    def raw(self, i: int) -> RawSample:
        where = f"{self.path} sample {i}"
        ego = self._ego(i)
        n_wp, n_fut = self.cfg.model.num_waypoints, self.cfg.model.future_steps
        fx = self._future("future_x", i, n_wp)
        fy = self._future("future_y", i, n_wp)
        try:
            future_xy = np.array([[float(fy[k]), float(fx[k])] for k in range(n_wp)], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(self.path, f"future_x/future_y[{i}]", f"must be numbers ({exc})") from None
        if not np.all(np.isfinite(future_xy)):
            raise DataError(self.path, f"future_x/future_y[{i}]", "non-finite value", kind=NON_FINITE)
        image = self._image(i)
        focus_dir = image.parent.parent / FOCUS_DIR
        focus = focus_dir / image.name if focus_dir.is_dir() else None
        return RawSample(
            where=where,
            image=image,
            focus_image=focus,
            ego=ego,
            future_xy=future_xy,
            supervision=self._supervision(i, None),
            future_supervision=[self._supervision(i, k) for k in range(n_fut)],
        )


# ----------------------------------------------------------------------------------------------
# several roots


class MultiSource:
    """The samples of several sources (one a data root), one after the other in the order
    given; each sample's :meth:`route_name` is relative to its own root, so ``data.weights``
    globs read the same as for one root. A route folder under two of the roots is refused (it
    would be read twice)."""

    def __init__(self, sources: Sequence[FolderSource | PackedSource | Bench2DriveSource]) -> None:
        self.sources = list(sources)
        self.starts = [0]
        for source in self.sources:
            self.starts.append(self.starts[-1] + len(source))
        _refuse_shared_routes(self.sources)

    @property
    def roots(self) -> list[Path]:
        return [_where(s) for s in self.sources]

    def _locate(self, i: int) -> tuple[FolderSource | PackedSource, int]:
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range: {len(self)} samples")
        k = bisect.bisect_right(self.starts, i) - 1
        return self.sources[k], i - self.starts[k]

    def __len__(self) -> int:
        return self.starts[-1]

    def describe(self, i: int) -> str:
        source, j = self._locate(i)
        return source.describe(j)

    def route_name(self, i: int) -> str:
        source, j = self._locate(i)
        return source.route_name(j)

    def state(self, i: int) -> tuple[float, np.ndarray]:
        source, j = self._locate(i)
        return source.state(j)

    def raw(self, i: int) -> RawSample:
        source, j = self._locate(i)
        return source.raw(j)


def _refuse_shared_routes(sources: Sequence[FolderSource | PackedSource]) -> None:
    """One real route folder under two roots (``data`` and ``data/town01``, or links) is refused."""
    first: dict[str, tuple[Path, Path]] = {}
    for source in sources:
        if not isinstance(source, (FolderSource, Bench2DriveSource)):
            continue
        for route in source.routes:
            real = os.path.realpath(route)
            if real in first and first[real][1] != source.root:
                raise DataError(
                    route,
                    None,
                    f"the same route folder as {first[real][0]}: it lies under "
                    f"two data roots ({first[real][1]} and {source.root})",
                    kind=BAD_VALUE,
                )
            first.setdefault(real, (route, source.root))


Source = Union[FolderSource, PackedSource, Bench2DriveSource, MultiSource]


STATIONARY_SPEED = 0.5  # m/s: below this the ego stands
STATIONARY_THROTTLE = 0.1  # ... and with less throttle than this the expert keeps it standing


def stationary_subsample(source: Source, keep: float) -> list[int]:
    """Sample indices with every ``round(1 / keep)``-th of the frames where the ego stands and
    the expert keeps it standing (in order, so a long wait stays evenly covered) and all others.

    A standing car is the commonest frame of a junction wait; with all of them the network
    learns that a car at rest stays at rest, and the frames where the expert moves off are
    outvoted."""
    every = max(1, round(1.0 / keep))
    indices, seen = [], 0
    for i in range(len(source)):
        speed, action = source.state(i)
        if speed < STATIONARY_SPEED and action[0] < STATIONARY_THROTTLE:
            seen += 1
            if (seen - 1) % every:
                continue
        indices.append(i)
    return indices


def sample_weights(source: Source, indices: Sequence[int], weights: dict[str, float]) -> Optional[np.ndarray]:
    """``data.weights`` resolved per sample: the weight of the first glob matching the sample's
    route folder, 1 where none does; None when every weight is 1. A glob that matches no route
    folder is logged, since a typo would otherwise change nothing silently."""
    if not weights:
        return None
    by_route: dict[str, float] = {}
    used: set[str] = set()
    out = np.ones(len(indices), dtype=np.float64)
    for k, i in enumerate(indices):
        name = source.route_name(i)
        if name not in by_route:
            match = next((p for p in weights if fnmatch.fnmatchcase(name, p)), None)
            by_route[name] = 1.0 if match is None else weights[match]
            if match is not None:
                used.add(match)
        out[k] = by_route[name]
    for pattern in weights:
        if pattern not in used:
            log.warning("data.weights: %r matches no route folder of %s", pattern, _where(source))
    if out.sum() <= 0:
        raise DataError(_where(source), "data.weights", "every sample has weight 0", kind=BAD_VALUE)
    return None if np.all(out == 1.0) else out


def _where(source: Source) -> Path:
    if isinstance(source, MultiSource):
        return Path(describe_roots(source.roots))
    return source.root if isinstance(source, (FolderSource, Bench2DriveSource)) else source.path


def describe_empty(source: Source, cfg: Config) -> str:
    """Why ``source`` has no samples, for the error that says so."""
    if isinstance(source, MultiSource):
        return "; ".join(f"{_where(s)}: {describe_empty(s, cfg)}" for s in source.sources if len(s) == 0)
    if isinstance(source, PackedSource):
        return "the packed index has no entries"
    if not source.routes:
        return f"no route folders (folders holding {MEAS_DIR}/) under it"
    need = needed_future(cfg) + 1
    return (
        f"{len(source.routes)} route folder(s), none with more than {need - 1} frames in a row: a sample "
        f"needs {need - 1} later frames in its route, numbered without a gap "
        "(model.num_waypoints x data.waypoint_stride)"
    )


def open_source(path: str | Path, cfg: Config) -> FolderSource | PackedSource | Bench2DriveSource:
    """A ``.npy`` file is a packed index; a folder is searched for route folders: Bench2Drive's
    (holding ``anno/``) or else TCP's; a folder holding both kinds is refused."""
    path = Path(path)
    if path.is_file() and path.suffix == ".npy":
        return PackedSource(path, cfg)
    if path.is_dir():
        b2d, tcp = route_layouts(path)
        if b2d and tcp:
            raise DataError(
                path,
                None,
                f"holds both TCP route folders ({MEAS_DIR}/, e.g. {tcp[0]}) and Bench2Drive route folders "
                f"(anno/, e.g. {b2d[0]}): give each layout as a data root of its own",
                kind=BAD_VALUE,
            )
        return Bench2DriveSource(path, cfg) if b2d else FolderSource(path, cfg)
    raise DataError(path, None, "no such packed_data.npy or dataset folder", kind=MISSING_FILE)


def combine(sources: Sequence[FolderSource | PackedSource | Bench2DriveSource]) -> Source:
    """One source: the only one, or a :class:`MultiSource` of several."""
    return sources[0] if len(sources) == 1 else MultiSource(sources)
