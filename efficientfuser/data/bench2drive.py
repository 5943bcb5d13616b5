"""Bench2Drive's training data: route folders read into the samples that TCP's layout gives.

A Bench2Drive route folder (``<Scenario>_<Town>_Route<id>_Weather<id>/``, any depth under the
data root) is a folder holding ``anno/``; its frames, recorded at 10 Hz, are:

* ``anno/NNNNN.json.gz``: gzip'd JSON of the ego state and more (only the keys below are read);
* ``camera/rgb_front/NNNNN.jpg``: the front camera, 1600x900, 70 degrees horizontal field of
  view, mounted 0.80 m ahead of the vehicle's centre and 1.60 m up;
* ``expert_assessment/NNNNN.npz``: the expert's ``arr_0`` = feature (1536 numbers), value and
  the index of its discrete action.

What is read, and how it becomes the :class:`~.sources.RawSample` of TCP's layout (so that one
path, :mod:`.sample`, turns both into the ego frame, x forward and y left):

* positions: ``x``, ``y`` (and the target point ``x_target``, ``y_target``) are CARLA world
  metres, x east and y south (CARLA is left-handed); here north = -y and east = x.
* heading: ``theta`` is the IMU compass, radians clockwise from north (0 = north = CARLA -y,
  CARLA's yaw = theta - pi/2), which is the project's compass as it is. A NaN (or null) compass
  is taken as 0, north, as Bench2Drive's TCP trains and drives with it; ``data check`` counts
  those frames in a warning.
* speed: ``speed`` (m/s, forward). A null speed (no speedometer reading) is an error naming the
  file, as a missing value is for TCP's measurements.
* command: ``next_command``, a CARLA RoadOption value, kept as it is: VOID (-1) becomes
  LANEFOLLOW and the values 1..6 the one-hot index value - 1 (:func:`.features.command_index`),
  as TCP maps them. Any other value is refused.
* supervision: from ``expert_assessment``, the feature (``model.feature_dim`` must be 1536),
  the value, and the action index looked up in :data:`ACTIONS` as (throttle, steer, brake);
  ``only_ap_brake`` from the anno. There are no Beta distributions (``has_dist`` 0).
* images: ``camera/rgb_front``; the focus view is the centre crop of the main view
  (``data.focus_crop``), as for TCP routes without ``rgb_focus/``. The files are
  :data:`RGB_FRONT_HW`, which a recipe states as ``data.recorded_size``; each is resized to
  ``data.camera_size`` before the views are cut, as the agent resizes its camera's frames
  (recipe ``b2d``: 288x512, the 16:9 of the camera).

Frames and samples: Bench2Drive's collector writes the expert file named i while it saves
anno frame i + 1 (so the one written with frame 0 is ``-0001.npz``, which is not read). As TCP's
converter does, anno frame i is paired with ``expert_assessment/i.npz`` and each route's last
anno frame, which has no expert file of its number, is dropped. A frame is a sample when
``model.num_waypoints`` x ``data.waypoint_stride`` later frames follow it numbered without a
gap; ``data.waypoint_stride`` 5 gives TCP's waypoints 0.5 s apart. (TCP's converter stops five
frames earlier than it needs to; here every frame with its futures is a sample.)

Base set split: ``bench2drive_base_train.txt`` (950 route folders) and
``bench2drive_base_val.txt`` (50, TCP's and UniAD's validation routes) beside this module,
:func:`split_file`, list folder names. A list file's relative entries are taken from its own
folder (:mod:`.roots`), so a copy placed in the folder holding the route folders is a
``--data`` / ``--val`` of its own::

    cp "$(python -c 'from efficientfuser.data.bench2drive import split_file; print(split_file("train"))')" B2D/train.txt
    cp "$(python -c 'from efficientfuser.data.bench2drive import split_file; print(split_file("val"))')" B2D/val.txt
    efficientfuser train --config b2d --data B2D/train.txt --val B2D/val.txt
"""

from __future__ import annotations

import gzip
import logging
import math
import os
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from efficientfuser import safe_json
from efficientfuser.config import Config

from .errors import (
    BAD_VALUE,
    FRAME_GAP,
    MISSING_FILE,
    MISSING_KEY,
    NON_FINITE,
    UNREADABLE_FILE,
    DataError,
)
from .images import read_rgb
from .tcp import (
    MEAS_DIR,
    Measurement,
    Supervision,
    frame_gaps,
    parse_measurement,
    parse_supervision,
    sample_positions,
    town_of,
)

log = logging.getLogger(__name__)

ANNO_DIR, EXPERT_DIR = "anno", "expert_assessment"
FRONT_DIR = Path("camera") / "rgb_front"
ANNO_SUFFIX = ".json.gz"
RGB_FRONT_HW = (900, 1600)  # (H, W) of Bench2Drive's cameras
EXPERT_FEATURE_DIM = 1536  # the expert's feature in expert_assessment
MAX_ANNO_BYTES = 64 << 20  # uncompressed; a frame's anno (boxes within 100 m) is far smaller
SPLITS = ("train", "val")

# The expert's discrete actions: index -> (throttle, steer, brake). Bench2DriveZoo, branch
# tcp/admlp, tools/gen_tcp_data.py, get_action. Indices 30..38 drive in reverse there; like TCP,
# only (throttle, steer, brake) is kept.
ACTIONS: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.0, 1.0),
    *((0.7, s, 0.0) for s in (-0.5, -0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3, 0.5)),  # 1..9
    *((0.3, s, 0.0) for s in (-0.7, -0.5, -0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3, 0.5, 0.7)),  # 10..20
    *((0.0, s, 0.0) for s in (-1.0, -0.6, -0.3, -0.1)),  # 21..24
    (1.0, 0.0, 0.0),  # 25
    *((0.0, s, 0.0) for s in (0.1, 0.3, 0.6, 1.0)),  # 26..29
    *((0.5, s, 0.0) for s in (-0.5, -0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3, 0.5)),  # 30..38, reverse
)

# the anno keys read into a TCP measurement dict (TCP key -> anno key), shown in errors
_ANNO_KEYS = {
    "x": "x",
    "y": "y",
    "theta": "theta",
    "speed": "speed",
    "x_target": "x_target",
    "y_target": "y_target",
    "target_command": "next_command",
}


# ----------------------------------------------------------------------------------------------
# paths and routes


def anno_path(route: Path, frame: int) -> Path:
    return route / ANNO_DIR / f"{frame:05d}{ANNO_SUFFIX}"


def expert_path(route: Path, frame: int) -> Path:
    """The expert file paired with anno frame ``frame`` (written one frame later, as TCP pairs them)."""
    return route / EXPERT_DIR / f"{frame:05d}.npz"


def front_path(route: Path, frame: int) -> Path:
    return route / FRONT_DIR / f"{frame:05d}.jpg"


def is_route(folder: Path) -> bool:
    return (folder / ANNO_DIR).is_dir()


def route_layouts(root: str | Path) -> tuple[list[Path], list[Path]]:
    """(Bench2Drive route folders, TCP route folders) at any depth under ``root``, each sorted
    by path: folders holding ``anno/``, and folders holding ``measurements/``; the walk enters
    neither. Hidden folders are skipped; links to folders are followed, each real folder
    visited once (so a link back into its own path is not followed)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, None, "no such folder", kind=MISSING_FILE)
    b2d: list[Path] = []
    tcp: list[Path] = []
    seen = {os.path.realpath(root)}
    stack = [root]
    while stack:
        here = stack.pop()
        is_tcp, is_b2d = (here / MEAS_DIR).is_dir(), is_route(here)
        if is_tcp:
            tcp.append(here)
        if is_b2d:
            b2d.append(here)
        if is_tcp or is_b2d:
            continue
        try:
            names = sorted(os.listdir(here))
        except OSError as exc:
            raise DataError(here, None, f"folder not readable ({exc.strerror or exc})", kind=UNREADABLE_FILE) from exc
        for name in names:
            child = here / name
            real = os.path.realpath(child)
            if name.startswith(".") or real in seen or not child.is_dir():
                continue
            seen.add(real)
            stack.append(child)
    return sorted(b2d, key=str), sorted(tcp, key=str)


def find_routes(root: str | Path) -> list[Path]:
    """Bench2Drive route folders (holding ``anno/``) at any depth under ``root``, sorted by path
    (:func:`route_layouts`)."""
    return route_layouts(root)[0]


def list_frames(route: Path) -> list[int]:
    """The anno frame numbers of a route, ascending (``NNNNN.json.gz`` names)."""
    frames = []
    for name in os.listdir(route / ANNO_DIR):
        stem = name[: -len(ANNO_SUFFIX)] if name.endswith(ANNO_SUFFIX) else ""
        if stem.isdigit():
            frames.append(int(stem))
    return sorted(frames)


def used_frames(route: Path) -> list[int]:
    """The frames read: every anno frame but the last (no expert file of its number)."""
    return list_frames(route)[:-1]


# ----------------------------------------------------------------------------------------------
# one frame


def read_anno(path: Path) -> dict[str, Any]:
    """An anno file's JSON object, read by :mod:`efficientfuser.safe_json` after gunzipping at
    most :data:`MAX_ANNO_BYTES`."""
    if not path.is_file():
        raise DataError(path, None, "file is missing", kind=MISSING_FILE)
    try:
        with gzip.open(path, "rb") as f:
            raw = f.read(MAX_ANNO_BYTES + 1)
    except (OSError, EOFError, zlib.error) as exc:  # gzip.BadGzipFile is an OSError
        raise DataError(path, None, f"not gzip'd JSON ({exc})", kind=UNREADABLE_FILE) from None
    if len(raw) > MAX_ANNO_BYTES:
        raise DataError(path, None, f"more than {MAX_ANNO_BYTES} bytes unzipped; refused", kind=UNREADABLE_FILE)
    try:
        value = safe_json.loads(raw.decode("utf-8"), str(path))
    except UnicodeDecodeError as exc:
        detail = f"not UTF-8 JSON ({exc.reason} at byte {exc.start})"
        raise DataError(path, None, detail, kind=UNREADABLE_FILE) from None
    except safe_json.JSONFileError as exc:
        raise DataError(path, None, exc.detail, kind=UNREADABLE_FILE) from None
    if not isinstance(value, dict):
        raise DataError(path, None, f"must hold a JSON object, got {type(value).__name__}", kind=BAD_VALUE)
    return value


def compass_missing(anno: Mapping[str, Any]) -> bool:
    """Whether the frame's compass is NaN or null (taken as 0, north)."""
    theta = anno.get("theta")
    return theta is None or (isinstance(theta, float) and math.isnan(theta))


def anno_measurement(anno: Mapping[str, Any], where: str | Path) -> Measurement:
    """The ego state of an anno frame, converted to north/east metres (north = -y, east = x)."""
    if "speed" in anno and anno["speed"] is None:
        raise DataError(where, "speed", "null (no speedometer reading in this frame)", kind=NON_FINITE)
    d = {key: anno.get(name) for key, name in _ANNO_KEYS.items() if name in anno}
    if compass_missing(anno) and "theta" in anno:
        d["theta"] = float("nan")  # parse_measurement takes a NaN compass as 0
    m = parse_measurement(d, where, _ANNO_KEYS)  # checked as given: north/east hold CARLA x/y here
    return Measurement(
        north=-m.east,
        east=m.north,
        theta=m.theta,
        speed=m.speed,
        target_north=-m.target_east,
        target_east=m.target_north,
        command=m.command,
    )


def anno_only_ap_brake(anno: Mapping[str, Any], where: str | Path) -> bool:
    if "only_ap_brake" not in anno:
        raise DataError(where, "only_ap_brake", "missing key", kind=MISSING_KEY)
    value = anno["only_ap_brake"]
    if not isinstance(value, (bool, int, float)) or (isinstance(value, float) and not math.isfinite(value)):
        raise DataError(where, "only_ap_brake", f"must be true or false, got {value!r}", kind=BAD_VALUE)
    return bool(value)


def action_of(index: Any, where: str | Path, field_name: str = "action index") -> np.ndarray:
    """The (throttle, steer, brake) of an expert action index (:data:`ACTIONS`), float32."""
    try:
        number = float(index)
    except (TypeError, ValueError):
        raise DataError(where, field_name, f"must be a number, got {index!r}", kind=BAD_VALUE) from None
    if not (math.isfinite(number) and number == int(number) and 0 <= int(number) < len(ACTIONS)):
        raise DataError(
            where, field_name, f"must be an integer in [0, {len(ACTIONS) - 1}], got {index!r}", kind=BAD_VALUE
        )
    return np.array(ACTIONS[int(number)], dtype=np.float32)


def read_expert(path: Path, feature_dim: int, only_ap_brake: bool) -> Supervision:
    """The supervision of one frame: ``arr_0`` of its expert file and the anno's only_ap_brake."""
    if not path.is_file():
        raise DataError(path, None, "file is missing (the expert file of this anno frame)", kind=MISSING_FILE)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "arr_0" not in z.files:
                raise DataError(path, "arr_0", "missing key", kind=MISSING_KEY)
            arr = np.asarray(z["arr_0"])
    except DataError:
        raise
    except Exception as exc:  # OSError, ValueError (a pickle), zipfile.BadZipFile, EOFError
        raise DataError(path, None, f"not a readable .npz ({exc})", kind=UNREADABLE_FILE) from None
    if arr.ndim != 1 or arr.size < 3 or not np.issubdtype(arr.dtype, np.number):
        raise DataError(
            path, "arr_0", f"must be numbers: feature, value, action index; got {arr.dtype} {arr.shape}", kind=BAD_VALUE
        )
    if arr.size - 2 != feature_dim:
        raise DataError(
            path,
            "arr_0",
            f"holds a feature of {arr.size - 2} numbers, model.feature_dim is {feature_dim} "
            f"(Bench2Drive's expert: {EXPERT_FEATURE_DIM}, as recipe b2d sets)",
            kind=BAD_VALUE,
        )
    d = {
        "action": action_of(arr[-1], path, "arr_0[-1] (action index)"),
        "features": arr[:-2],
        "value": arr[-2],
        "only_ap_brake": only_ap_brake,
    }
    return parse_supervision(d, path, feature_dim, {"features": "arr_0[:-2] (feature)", "value": "arr_0[-2] (value)"})


# ----------------------------------------------------------------------------------------------
# the samples


class Bench2DriveRoutes:
    """The samples of the Bench2Drive route folders under ``root``, in route path order, then
    frame order; a frame needs ``n_future`` later frames numbered without a gap. Each frame's
    anno and expert file are read once and kept. :class:`.sources.Bench2DriveSource` builds the
    :class:`~.sources.RawSample` of a sample from :meth:`raw_fields`."""

    def __init__(self, root: str | Path, cfg: Config, n_future: int) -> None:
        self.root = Path(root)
        self.cfg = cfg
        self.routes = find_routes(self.root)
        self.frames: dict[Path, list[int]] = {r: used_frames(r) for r in self.routes}
        self.index: list[tuple[Path, int]] = [
            (route, pos) for route in self.routes for pos in sample_positions(self.frames[route], n_future)
        ]
        for route in self.routes:
            gaps = frame_gaps(self.frames[route])
            if gaps:
                shown = ", ".join(f"{a:05d} -> {b:05d}" for a, b in gaps[:3]) + (", ..." if len(gaps) > 3 else "")
                log.warning("%s: frame numbers skip (%s); no sample spans a gap", route, shown)
        self._annos: dict[tuple[Path, int], tuple[Measurement, bool]] = {}
        self._supervisions: dict[tuple[Path, int], Supervision] = {}

    def _anno(self, route: Path, frame: int) -> tuple[Measurement, bool]:
        key = (route, frame)
        if key not in self._annos:
            path = anno_path(route, frame)
            anno = read_anno(path)
            self._annos[key] = (anno_measurement(anno, path), anno_only_ap_brake(anno, path))
        return self._annos[key]

    def _measurement(self, route: Path, frame: int) -> Measurement:
        return self._anno(route, frame)[0]

    def _supervision(self, route: Path, frame: int) -> Supervision:
        key = (route, frame)
        if key not in self._supervisions:
            only = self._anno(route, frame)[1]
            self._supervisions[key] = read_expert(expert_path(route, frame), self.cfg.model.feature_dim, only)
        return self._supervisions[key]

    def __len__(self) -> int:
        return len(self.index)

    def describe(self, i: int) -> str:
        route, pos = self.index[i]
        return f"{route} frame {self.frames[route][pos]:05d}"

    def route_name(self, i: int) -> str:
        """The route folder of sample ``i`` relative to ``root`` (its own name when it is the root)."""
        route = self.index[i][0]
        return route.name if route == self.root else route.relative_to(self.root).as_posix()

    def state(self, i: int) -> tuple[float, np.ndarray]:
        """(speed, expert action) of sample ``i``, read without its images and futures."""
        route, pos = self.index[i]
        frame = self.frames[route][pos]
        return self._measurement(route, frame).speed, self._supervision(route, frame).action

    def raw_fields(self, i: int) -> dict[str, Any]:
        """The fields of sample ``i``'s :class:`~.sources.RawSample`."""
        route, pos = self.index[i]
        frames = self.frames[route]
        frame = frames[pos]
        n_wp, n_fut = self.cfg.model.num_waypoints, self.cfg.model.future_steps
        k = self.cfg.data.waypoint_stride
        future = [self._measurement(route, f) for f in frames[pos + k : pos + k * n_wp + 1 : k]]
        return {
            "where": f"{route} frame {frame:05d}",
            "image": front_path(route, frame),
            "focus_image": None,
            "ego": self._measurement(route, frame),
            "future_xy": np.array([[m.north, m.east] for m in future], dtype=np.float64).reshape(-1, 2),
            "supervision": self._supervision(route, frame),
            "future_supervision": [self._supervision(route, f) for f in frames[pos + k : pos + k * n_fut + 1 : k]],
        }


# ----------------------------------------------------------------------------------------------
# data check


@dataclass
class RouteCheck:
    """What ``data check`` found in one route folder."""

    route: Path
    town: str
    frames: int  # the frames read (the anno frames but the last)
    problems: list[DataError] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def check_route(src: Bench2DriveRoutes, route: Path, decode_images: bool) -> RouteCheck:
    """Every problem of one route folder of ``src``: frame gaps, anno files that are not gzip'd
    JSON or hold a bad value, expert files missing or bad, front images missing (or, with
    ``decode_images``, unreadable or not :data:`RGB_FRONT_HW`); NaN compasses are a warning."""
    rel = route.relative_to(src.root)
    frames = src.frames[route]
    out = RouteCheck(route=route, town=town_of(rel, src.root), frames=len(frames))
    for a, b in frame_gaps(frames):
        what = f"skip from {a:05d} to {b:05d} ({b - a - 1} missing)" if b > a else f"give {b:05d} twice"
        out.problems.append(
            DataError(anno_path(route, b), None, f"frame numbers {what}; no sample spans it", kind=FRAME_GAP)
        )
    no_compass: list[int] = []
    for frame in frames:
        path = anno_path(route, frame)
        try:
            anno = read_anno(path)
            if compass_missing(anno):
                no_compass.append(frame)
            anno_measurement(anno, path)
            only = anno_only_ap_brake(anno, path)
        except DataError as exc:
            out.problems.append(exc)
            only = False
        try:
            read_expert(expert_path(route, frame), src.cfg.model.feature_dim, only)
        except DataError as exc:
            out.problems.append(exc)
        image = front_path(route, frame)
        try:
            if decode_images:
                read_rgb(image, RGB_FRONT_HW, field="rgb_front")
            elif not image.is_file():
                raise DataError(image, "rgb_front", "file is missing", kind=MISSING_FILE)
        except DataError as exc:
            out.problems.append(exc)
    if no_compass:
        out.warnings.append(
            f"{route / ANNO_DIR}: theta is NaN or null in {len(no_compass)} of {len(frames)} frames "
            f"(first {no_compass[0]:05d}): taken as 0 (north), as Bench2Drive's TCP does"
        )
    return out


# ----------------------------------------------------------------------------------------------
# the Base set's split


def split_file(split: str) -> Path:
    """The shipped list of the Base set's ``train`` or ``val`` route folder names."""
    if split not in SPLITS:
        raise DataError(None, "split", f"must be one of {', '.join(SPLITS)}, got {split!r}", kind=BAD_VALUE)
    return Path(__file__).resolve().parent / f"bench2drive_base_{split}.txt"


def read_split(split: str) -> list[str]:
    """The route folder names of a shipped split list (comments and blank lines skipped)."""
    lines = split_file(split).read_text().splitlines()
    return [s.strip() for s in lines if s.strip() and not s.strip().startswith("#")]
