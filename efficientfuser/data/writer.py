"""Write episodes in the TCP layout, atomically.

Frames go into ``<root>/.partial-<route_name>/`` (hidden: never read as a route) and the folder
is renamed to ``<root>/<route_name>`` by :meth:`EpisodeWriter.close`. An exception inside a
``with EpisodeWriter(...)`` block removes the partial folder; a hard crash leaves it hidden.
Supervision is written as ``.npz`` (no pickle); measurements as TCP's JSON. An episode's
description (its town, split, route and traffic seed) is ``episode.json`` in the route folder,
written into the partial folder with the frames, so it is published with them.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Optional

import numpy as np

from efficientfuser.atomic import write_text

from .errors import BAD_VALUE, MISSING_KEY, NON_FINITE, DataError
from .images import write_png
from .tcp import FOCUS_DIR, MEAS_DIR, RGB_DIR, SUP_DIR, image_path, measurement_path, parse_measurement, read_json

PARTIAL_PREFIX = ".partial-"
EPISODE_META = "episode.json"  # in the route folder: the episode's town, split, route, traffic seed
SPLITS = ("train", "val", "test")


def _plain(value: Any) -> Any:
    """JSON-safe copy: numpy scalars/arrays become Python numbers/lists."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _check_rgb(rgb: np.ndarray, field: str) -> None:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        shape = getattr(rgb, "shape", None)
        raise DataError(None, field, f"must be an (H, W, 3) uint8 array, got {type(rgb).__name__} {shape}")


def parse_episode_meta(d: Any, where: str | Path) -> dict[str, Any]:
    """An episode description, checked: a JSON object whose ``town`` (non-empty text),
    ``split`` (one of :data:`SPLITS`), ``route_id`` (text) and ``traffic_seed`` (an integer) are
    each optional; other keys are kept as they are."""
    where = str(where)
    if not isinstance(d, Mapping):
        raise DataError(where, None, f"must be a JSON object, got {type(d).__name__}", kind=BAD_VALUE)
    for key in ("town", "route_id"):
        value = d.get(key)
        if key in d and (not isinstance(value, str) or (key == "town" and not value.strip())):
            raise DataError(where, key, f"must be non-empty text, got {value!r}", kind=BAD_VALUE)
    if "split" in d and d["split"] not in SPLITS:
        raise DataError(where, "split", f"must be one of {', '.join(SPLITS)}, got {d['split']!r}", kind=BAD_VALUE)
    seed = d.get("traffic_seed")
    if "traffic_seed" in d and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise DataError(where, "traffic_seed", f"must be an integer, got {seed!r}", kind=BAD_VALUE)
    return {str(k): v for k, v in d.items()}


def read_episode_meta(route: Path) -> Optional[dict[str, Any]]:
    """The description in a route folder's ``episode.json``; None when the route has none (a
    route CARLA's collector wrote)."""
    path = Path(route) / EPISODE_META
    if not path.exists():
        return None
    return parse_episode_meta(read_json(path), path)


def episodes_of_split(roots, split: str) -> list[tuple[Path, str]]:
    """(route folder, town) of every episode under the folders ``roots`` whose
    ``episode.json`` names ``split`` (other roots, a .txt list or a packed index, are not read)."""
    found = []
    for root in roots:
        root = Path(root)
        if root.is_dir():
            for path in sorted(root.rglob(EPISODE_META)):
                meta = read_episode_meta(path.parent) or {}
                if meta.get("split") == split:
                    found.append((path.parent, str(meta.get("town"))))
    return found


class EpisodeWriter:
    """``add`` frames (0000, 0001, ...) of one route, then ``close`` to publish it. ``meta``
    (town, split, route_id, traffic_seed) is written as the route's ``episode.json``."""

    def __init__(self, root: Path, route_name: str, meta: Optional[dict] = None) -> None:
        if not route_name or "/" in route_name or route_name.startswith("."):
            raise DataError(None, "route_name", f"must be a plain, non-hidden folder name, got {route_name!r}")
        self.meta = None if meta is None else parse_episode_meta(_plain(meta), "meta")
        try:
            meta_text = None if self.meta is None else json.dumps(self.meta, indent=1, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise DataError(None, "meta", f"must hold JSON values only ({exc})", kind=BAD_VALUE) from None
        self.root = Path(root)
        self.route_name = route_name
        self.final = self.root / route_name
        self.partial = self.root / f"{PARTIAL_PREFIX}{route_name}"
        if self.final.exists():
            raise FileExistsError(f"{self.final}: route already exists")
        if self.partial.exists():
            shutil.rmtree(self.partial)  # left over from a crashed run of the same route
        for sub in (RGB_DIR, MEAS_DIR, SUP_DIR):
            (self.partial / sub).mkdir(parents=True)
        if meta_text is not None:
            write_text(self.partial / EPISODE_META, meta_text)
        self.count = 0
        self.closed = False
        self._size: Optional[tuple[int, ...]] = None

    def add(
        self, front_rgb: np.ndarray, measurements: dict, supervision: dict, focus_rgb: Optional[np.ndarray] = None
    ) -> int:
        """Write one frame; returns its number. ``measurements`` uses TCP's keys (x, y north/east
        metres, theta, speed, x_target, y_target, target_command, ...); ``supervision`` needs
        ``action`` and may hold action_mu, action_sigma, features, only_ap_brake, value."""
        if self.closed:
            raise RuntimeError(f"{self.final}: writer is closed")
        frame = self.count
        where = f"{self.partial} frame {frame:04d}"
        _check_rgb(front_rgb, "front_rgb")
        if self._size is None:
            self._size = front_rgb.shape
        elif front_rgb.shape != self._size:
            raise DataError(where, "front_rgb", f"shape {front_rgb.shape} differs from the first frame's {self._size}")
        meas = _plain(dict(measurements))
        parse_measurement(meas, where)  # same checks as the reader
        sup = self._supervision_arrays(supervision, where)
        if focus_rgb is not None:
            _check_rgb(focus_rgb, "focus_rgb")
            if frame > 0 and not (self.partial / FOCUS_DIR).is_dir():
                raise DataError(where, "focus_rgb", "given for some frames only")
            (self.partial / FOCUS_DIR).mkdir(exist_ok=True)
            write_png(self.partial / FOCUS_DIR / f"{frame:04d}.png", focus_rgb)
        elif (self.partial / FOCUS_DIR).is_dir():
            raise DataError(where, "focus_rgb", "missing, earlier frames had one")
        write_png(image_path(self.partial, frame), front_rgb)
        measurement_path(self.partial, frame).write_text(json.dumps(meas, indent=1))
        np.savez(self.partial / SUP_DIR / f"{frame:04d}.npz", **sup)
        self.count += 1
        return frame

    @staticmethod
    def _supervision_arrays(supervision: Mapping[str, Any], where: str) -> dict[str, np.ndarray]:
        if "action" not in supervision:
            raise DataError(where, "action", "missing key in supervision", kind=MISSING_KEY)
        out = {}
        for key, value in supervision.items():
            if value is None:
                continue
            arr = np.asarray(value)
            if arr.dtype.kind not in "biuf":
                raise DataError(where, key, f"must be numeric, got dtype {arr.dtype}", kind=BAD_VALUE)
            if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                raise DataError(where, key, "non-finite value", kind=NON_FINITE)
            out[str(key)] = arr
        if np.asarray(out["action"]).size != 3:
            raise DataError(where, "action", "must hold [throttle, steer, brake]", kind=BAD_VALUE)
        return out

    def close(self) -> Path:
        """Publish the episode under its final name; returns that path."""
        if self.closed:
            return self.final
        self.closed = True
        self.partial.rename(self.final)
        return self.final

    def abort(self) -> None:
        """Drop the episode: nothing of it remains."""
        self.closed = True
        shutil.rmtree(self.partial, ignore_errors=True)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: Optional[type], exc: Optional[BaseException], tb: Optional[TracebackType]) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
