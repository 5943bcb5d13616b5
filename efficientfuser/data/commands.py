"""``efficientfuser data check | inspect``: plain typed functions for the CLI (``data
throughput``, which also times the training step, is :mod:`efficientfuser.train.throughput`)."""

from __future__ import annotations

import json as _json
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from efficientfuser.config import Config, load_config
from efficientfuser.errors import CommandError

from .check import CheckReport, check_dataset
from .dataset import DrivingDataset
from .features import COMMAND_NAMES


def command_config(config: Optional[str], set: Optional[list[str]]) -> Config:
    if config is None and not set:
        return Config()
    return load_config(config or "paper", set or [])


def _print_report(report: CheckReport, label: str = "") -> None:
    print(
        f"{label}{report.path}: {report.kind}, {report.routes} routes, {report.frames} frames, {report.samples} samples"
    )
    for town in report.sorted_towns():
        print(f"  {town}: {report.town_routes[town]} routes, {report.town_frames[town]} frames")
    splits = report.splits()
    if splits:
        print("  splits: " + ", ".join(f"{split} {frames} frames" for split, frames in splits.items()))
    for problem in report.problems:
        print(f"  [{problem.kind}] {problem}")
    summary = ", ".join(f"{k}: {n}" for k, n in report.counts.items()) or "none"
    print(f"problems: {len(report.problems)} ({summary})")


def check_command(
    path: list[Path],
    json: bool = False,
    decode_images: bool = True,
    config: Optional[str] = None,
    set: Optional[list[str]] = None,
    val: Optional[list[Path]] = None,
) -> int:
    """Scan a dataset (TCP's or Bench2Drive's route folders, or packed_data.npy; several, or .txt
    lists of them, as one) and report every problem, and the routes and frames of each town and split.

    --val V...: validation data, checked too; a route folder or a town in both is a warning, as
    are episodes of a val or test split among the training data (stderr lines "warning: ...",
    JSON "warnings"). Exit status 1 when any problem is found, 0 when the dataset is clean
    (warnings or none).
    """
    report = check_dataset(path, command_config(config, set), decode_images=decode_images, val=val)
    if json:
        print(_json.dumps(report.as_dict(), indent=1))
    else:
        _print_report(report)
        if report.val is not None:
            _print_report(report.val, "--val ")
        for line in report.warnings + (report.val.warnings if report.val is not None else []):
            print(f"warning: {line}", file=sys.stderr)
    return 0 if report.ok else 1


def inspection(dataset: DrivingDataset, index: int) -> dict:
    """Sample ``index`` (no augmentation) as plain JSON-ready values."""
    raw = dataset.raw(index)
    s = dataset[index]
    cmd = int(np.argmax(s["command"].numpy()))
    return {
        "sample": dataset.describe(index),
        "image": str(raw.image),
        "main_shape": list(s["main"].shape),
        "focus_shape": list(s["focus"].shape),
        "speed": raw.ego.speed,
        "speed_input": float(s["speed"][0]),
        "target_point": s["target_point"].tolist(),
        "command": cmd,
        "command_name": COMMAND_NAMES[cmd],
        "road_option": raw.ego.command,
        "waypoints": s["waypoints"].tolist(),
        "action": s["action"].tolist(),
        "action_alpha": s["action_alpha"].tolist(),
        "action_beta": s["action_beta"].tolist(),
        "has_dist": bool(s["has_dist"]),
        "only_ap_brake": bool(s["only_ap_brake"]),
        "has_feature": bool(s["has_feature"]),
        "feature_norm": float(s["feature"].norm()),
        "value": float(s["value"]),
        "future_action": s["future_action"].tolist(),
        "global": {
            "north": raw.ego.north,
            "east": raw.ego.east,
            "theta": raw.ego.theta,
            "target_north": raw.ego.target_north,
            "target_east": raw.ego.target_east,
        },
    }


def inspect_command(
    path: Path, index: int = 0, json: bool = False, config: Optional[str] = None, set: Optional[list[str]] = None
) -> int:
    """Print sample INDEX's model inputs and targets (ego frame: x forward, y left, metres)."""
    dataset = DrivingDataset(path, command_config(config, set), train=False)
    try:
        info = inspection(dataset, index)
    except IndexError as exc:  # the dataset's message says how many samples there are
        raise CommandError(f"--index: {exc}") from None
    if json:
        print(_json.dumps(info, indent=1))
        return 0
    for key, value in info.items():
        print(f"{key:>14}: {value}")
    return 0
