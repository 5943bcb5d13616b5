"""The TCP dataset layout: route folders of ``rgb/``, ``measurements/``, ``supervision/``.

A route folder is any folder holding ``measurements/``; frames are the ``%04d.json`` files in
it. Folders whose name starts with ``.`` (among them the writer's ``.partial-*``) are never
routes. Positions stay in the global frame here (north, east metres); the conversion into the
ego frame happens in :mod:`.sample`.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from efficientfuser import safe_json

from .errors import (
    BAD_COMMAND,
    BAD_VALUE,
    DUPLICATE_KEY,
    MISSING_FILE,
    MISSING_KEY,
    NON_FINITE,
    NOT_A_NUMBER,
    OUT_OF_RANGE,
    UNREADABLE_FILE,
    DataError,
)
from .features import VALID_COMMANDS
from .safe_pickle import load_npy

log = logging.getLogger(__name__)

RGB_DIR, FOCUS_DIR, MEAS_DIR, SUP_DIR = "rgb", "rgb_focus", "measurements", "supervision"
MEASUREMENT_KEYS = ("x", "y", "theta", "speed", "x_target", "y_target", "target_command")
SUPERVISION_KEYS = ("action", "action_mu", "action_sigma", "features", "only_ap_brake", "value")
ONLY_AP_BRAKE_BETA = (0.8, 5.5)  # TCP's acc Beta(alpha, beta) target when only_ap_brake
MAX_MEASUREMENT_BYTES = 1 << 20  # a frame's measurements are a few hundred bytes
# What a real frame holds: CARLA maps span a few km, a car drives under 70 m/s (the policy's
# own sensor-fault bound, control.max_speed; reversing reads slightly negative), and a compass
# is an angle (CARLA's [0, 2 pi], the simulator's [-pi, pi)). A finite value outside is refused.
MAX_POSITION = 1e6  # metres, north or east, of the ego and of its target point
SPEED_RANGE = (-5.0, 70.0)  # m/s
MAX_THETA = 4 * math.pi  # rad, either way


@dataclass(frozen=True)
class Measurement:
    """One frame's ego state, global frame: north/east metres, compass theta (rad, cw from N)."""

    north: float
    east: float
    theta: float
    speed: float
    target_north: float
    target_east: float
    command: int  # CARLA RoadOption value (-1, 1..6)


@dataclass(frozen=True)
class Supervision:
    """One frame's expert labels. ``alpha``/``beta`` and ``feature`` are None when absent."""

    action: np.ndarray  # (3,) throttle, steer, brake
    alpha: Optional[np.ndarray]  # (2,) Beta alpha for [acc, steer] (TCP action_mu)
    beta: Optional[np.ndarray]  # (2,) Beta beta (TCP action_sigma)
    feature: Optional[np.ndarray]  # (feature_dim,) expert latent
    only_ap_brake: bool
    value: Optional[float]


# ----------------------------------------------------------------------------------------------
# fields


def _number(d: Mapping[str, Any], key: str, where: str, shown: str) -> float:
    if key not in d:
        raise DataError(where, shown, "missing key", kind=MISSING_KEY)
    value = d[key]
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(where, shown, f"must be a number, got {value!r}", kind=BAD_VALUE) from None
    if arr.size != 1:
        raise DataError(where, shown, f"must be one number, got shape {arr.shape}", kind=BAD_VALUE)
    return float(arr.reshape(()))


def _vector(value: Any, size: int, where: str, shown: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise DataError(where, shown, f"must be numbers, got {type(value).__name__}", kind=BAD_VALUE) from None
    if arr.size != size:
        raise DataError(where, shown, f"must hold {size} numbers, got {arr.size}", kind=BAD_VALUE)
    if not np.all(np.isfinite(arr)):
        raise DataError(where, shown, f"non-finite value {arr.tolist()[:8]}", kind=NON_FINITE)
    return arr.astype(np.float32)


def _finite_number(x: float, where: str, shown: str) -> float:
    if not math.isfinite(x):
        raise DataError(where, shown, f"non-finite value {x}", kind=NON_FINITE)
    return x


def _measured(d: Mapping[str, Any], key: str, where: str, shown: str) -> float:
    """A measurement's number: a JSON ``true``/``false`` is no number (``_number`` would read 1.0)."""
    value = d.get(key)
    if isinstance(value, (bool, np.bool_)) or getattr(value, "dtype", None) == np.bool_:
        raise DataError(where, shown, f"must be a number, got {value!r}", kind=NOT_A_NUMBER)
    return _number(d, key, where, shown)


def _range(key: str) -> tuple[float, float]:
    if key == "speed":
        return SPEED_RANGE
    if key == "theta":
        return (-MAX_THETA, MAX_THETA)
    return (-MAX_POSITION, MAX_POSITION)


def _in_range(v: dict[str, float], where: str, shown: dict[str, str]) -> None:
    for key in ("x", "y", "theta", "speed", "x_target", "y_target"):
        low, high = _range(key)
        if not low <= v[key] <= high:
            unit = "rad" if key == "theta" else "m/s" if key == "speed" else "m"
            raise DataError(
                where, shown[key], f"{v[key]:g} {unit} is outside [{low:g}, {high:g}] {unit}", kind=OUT_OF_RANGE
            )


def parse_command(value: float, where: str, shown: str) -> int:
    if not math.isfinite(value) or value != int(value) or int(value) not in VALID_COMMANDS:
        raise DataError(
            where, shown, f"must be a RoadOption value in {list(VALID_COMMANDS)}, got {value}", kind=BAD_COMMAND
        )
    return int(value)


def parse_measurement(
    d: Mapping[str, Any], where: str | Path, names: Optional[Mapping[str, str]] = None
) -> Measurement:
    """TCP measurement dict (``x`` north, ``y`` east metres) -> :class:`Measurement`.

    ``names`` maps a TCP key to the name shown in errors (the packed index spells them
    differently). A NaN compass is taken as 0 (as TCP does); every other non-finite is an error,
    and so are a ``true``/``false`` where a number belongs and a finite value outside what a
    real frame holds (:data:`MAX_POSITION`, :data:`SPEED_RANGE`, :data:`MAX_THETA`).
    """
    if not isinstance(d, Mapping):
        raise DataError(where, None, f"must be a JSON object, got {type(d).__name__}", kind=BAD_VALUE)
    names = names or {}
    shown = {k: names.get(k, k) for k in MEASUREMENT_KEYS}
    v = {k: _measured(d, k, str(where), shown[k]) for k in MEASUREMENT_KEYS}
    if math.isnan(v["theta"]):
        v["theta"] = 0.0
    for k in ("x", "y", "theta", "speed", "x_target", "y_target"):
        _finite_number(v[k], str(where), shown[k])
    _in_range(v, str(where), shown)
    return Measurement(
        north=v["x"],
        east=v["y"],
        theta=v["theta"],
        speed=v["speed"],
        target_north=v["x_target"],
        target_east=v["y_target"],
        command=parse_command(v["target_command"], str(where), shown["target_command"]),
    )


def parse_supervision(
    d: Mapping[str, Any], where: str | Path, feature_dim: int, names: Optional[Mapping[str, str]] = None
) -> Supervision:
    """TCP supervision dict -> :class:`Supervision`; ``action`` is required, the rest optional."""
    where = str(where)
    if not isinstance(d, Mapping):
        raise DataError(where, None, f"must hold a dict, got {type(d).__name__}", kind=BAD_VALUE)
    names = names or {}
    shown = {k: names.get(k, k) for k in SUPERVISION_KEYS}
    if "action" not in d:
        raise DataError(where, shown["action"], "missing key", kind=MISSING_KEY)
    action = _vector(d["action"], 3, where, shown["action"])
    alpha = beta = None
    if d.get("action_mu") is not None and d.get("action_sigma") is not None:
        alpha = _vector(d["action_mu"], 2, where, shown["action_mu"])
        beta = _vector(d["action_sigma"], 2, where, shown["action_sigma"])
        for arr, key in ((alpha, "action_mu"), (beta, "action_sigma")):
            if np.any(arr <= 0):
                raise DataError(where, shown[key], f"Beta parameters must be > 0, got {arr.tolist()}")
    feature = None
    if d.get("features") is not None:
        feature = _vector(d["features"], feature_dim, where, shown["features"])
    only = False
    if d.get("only_ap_brake") is not None:
        only = bool(
            _finite_number(_number(d, "only_ap_brake", where, shown["only_ap_brake"]), where, shown["only_ap_brake"])
        )
    value = None
    if d.get("value") is not None:
        value = _finite_number(_number(d, "value", where, shown["value"]), where, shown["value"])
    return Supervision(action=action, alpha=alpha, beta=beta, feature=feature, only_ap_brake=only, value=value)


# ----------------------------------------------------------------------------------------------
# files


def read_json(path: str | Path) -> Any:
    """A measurement file's value, by :func:`efficientfuser.safe_json.read_json` (at most 1 MB,
    64 levels deep, integers of at most 100 digits, no key twice in one object)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, None, "file is missing", kind=MISSING_FILE)
    try:
        return safe_json.read_json(path, max_bytes=MAX_MEASUREMENT_BYTES)
    except safe_json.DuplicateKeyError as exc:
        raise DataError(path, exc.key, "given twice in one object (which value holds?)", kind=DUPLICATE_KEY) from None
    except safe_json.JSONFileError as exc:
        raise DataError(path, None, exc.detail, kind=UNREADABLE_FILE) from None
    except OSError as exc:
        raise DataError(path, None, f"not readable JSON ({exc})", kind=UNREADABLE_FILE) from exc


def read_measurement(path: str | Path) -> Measurement:
    return parse_measurement(read_json(path), path)


def measurement_path(route: Path, frame: int) -> Path:
    return route / MEAS_DIR / f"{frame:04d}.json"


def supervision_path(route: Path, frame: int) -> Path:
    """TCP's pickled ``%04d.npy`` if present, else this project's ``%04d.npz`` if present,
    else the ``.npy`` name (reading it then reports the file missing)."""
    npy = route / SUP_DIR / f"{frame:04d}.npy"
    npz = npy.with_suffix(".npz")
    return npz if not npy.is_file() and npz.is_file() else npy


def read_supervision_dict(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise DataError(path, None, "file is missing (no .npy or .npz supervision for this frame)", kind=MISSING_FILE)
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except Exception as exc:  # OSError, ValueError, zipfile.BadZipFile, EOFError
            raise DataError(path, None, f"not a readable .npz ({exc})", kind=UNREADABLE_FILE) from exc
    data = load_npy(path)
    if not isinstance(data, dict):
        raise DataError(path, None, f"must hold a pickled dict, got {type(data).__name__}")
    return data


def read_supervision(path: str | Path, feature_dim: int) -> Supervision:
    return parse_supervision(read_supervision_dict(path), path, feature_dim)


def image_path(route: Path, frame: int) -> Path:
    return route / RGB_DIR / f"{frame:04d}.png"


def focus_image_path(route: Path, frame: int) -> Optional[Path]:
    """``rgb_focus/%04d.png`` when the route records a second camera, else None."""
    return route / FOCUS_DIR / f"{frame:04d}.png" if (route / FOCUS_DIR).is_dir() else None


def find_routes(root: str | Path) -> list[Path]:
    """Route folders (holding ``measurements/``) at any depth under ``root``, sorted by path.

    Hidden folders (``.partial-*`` among them) are skipped with everything below them. Links to
    folders are followed (a dataset assembled from links to route folders elsewhere). A link
    back into a folder on its own path (a loop) is refused, naming the link. A folder reached
    a second time by another way (two links to one route folder) is read once, by the first
    way the walk takes (names sorted at each level, depth first), and the other way is logged.
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, None, "no such folder", kind=MISSING_FILE)
    routes: list[Path] = []
    _walk(root, [os.path.realpath(root)], {os.path.realpath(root): root}, routes)
    return sorted(routes, key=lambda p: str(p))


def _walk(here: Path, path_reals: list[str], first: dict[str, Path], routes: list[Path]) -> None:
    """Depth first below ``here``; ``path_reals``: the real folders from the root to ``here``,
    ``first``: every real folder met and the way it was first reached."""
    try:
        names = sorted(os.listdir(here))
    except OSError as exc:
        raise DataError(here, None, f"folder not readable ({exc.strerror or exc})", kind=UNREADABLE_FILE) from exc
    if MEAS_DIR in names and (here / MEAS_DIR).is_dir():
        routes.append(here)
        return
    for name in names:
        child = here / name
        if name.startswith(".") or not child.is_dir():
            continue
        real = os.path.realpath(child)
        if real in path_reals:
            raise DataError(child, None, f"symlink loop: {child} points back to {first[real]}", kind=BAD_VALUE)
        if real in first:
            log.warning("%s is the folder %s again (links to one folder): read once, as %s", child, real, first[real])
            continue
        first[real] = child
        _walk(child, path_reals + [real], first, routes)


TOWN = re.compile(r"(?<![a-z])town(\d+)(hd)?", re.IGNORECASE)
NO_TOWN = "(no town)"


def town_of(route: str | Path, root: str | Path = "") -> str:
    """The CARLA town of a route folder: the first component of ``route`` (a path below the
    data root) naming one (``town01``, ``routes_town05_long``, ``town05_addition``), as CARLA
    spells it (``Town01``, ``Town10HD`` when written so); else the data root's own folder name;
    else :data:`NO_TOWN`."""
    for part in [*Path(route).parts, Path(root).name]:
        match = TOWN.search(part)
        if match:
            return f"Town{int(match.group(1)):02d}" + ("HD" if match.group(2) else "")
    return NO_TOWN


def list_frames(route: Path) -> list[int]:
    """Frame numbers of a route: the ``NNNN.json`` names in ``measurements/``, ascending."""
    frames = []
    for name in os.listdir(route / MEAS_DIR):
        stem, ext = os.path.splitext(name)
        if ext == ".json" and stem.isdigit():
            frames.append(int(stem))
    return sorted(frames)


def frame_gaps(frames: list[int]) -> list[tuple[int, int]]:
    """The places a route's ascending frame numbers skip: (frame before, frame after) pairs."""
    return [(a, b) for a, b in zip(frames, frames[1:]) if b != a + 1]


def sample_positions(frames: list[int], n_future: int) -> list[int]:
    """The positions in ``frames`` that start a sample: each followed by ``n_future`` frames
    numbered one after the other. A gap (a frame lost or deleted) leaves out the samples whose
    futures would span it, which would otherwise stand frames further apart than 0.5 s for the
    next step; a route numbered without gaps gives every position with enough frames after it."""
    return [pos for pos in range(len(frames) - n_future) if frames[pos + n_future] - frames[pos] == n_future]
