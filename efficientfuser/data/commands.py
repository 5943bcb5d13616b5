"""``efficientfuser data check | inspect | throughput``: plain typed functions for the CLI."""
from __future__ import annotations

import json as _json
import time
from pathlib import Path
from typing import Optional

import numpy as np

from efficientfuser.config import Config, load_config

from .check import check_dataset
from .dataset import DrivingDataset
from .features import COMMAND_NAMES


def _config(config: Optional[str], set: Optional[list[str]]) -> Config:
    if config is None and not set:
        return Config()
    return load_config(config or "paper", set or [])


def check_command(path: list[Path], json: bool = False, decode_images: bool = True,
                  config: Optional[str] = None, set: Optional[list[str]] = None) -> int:
    """Scan a dataset (route folders or packed_data.npy; several, or .txt lists of them, as one)
    and report every problem, and the routes and frames of each town.

    Exit status 1 when any problem is found, 0 when the dataset is clean.
    """
    report = check_dataset(path, _config(config, set), decode_images=decode_images)
    if json:
        print(_json.dumps(report.as_dict(), indent=1))
    else:
        print(f"{report.path}: {report.kind}, {report.routes} routes, {report.frames} frames, "
              f"{report.samples} samples")
        for town, n in report.sorted_towns().items():
            print(f"  {town}: {n['routes']} routes, {n['frames']} frames")
        for problem in report.problems:
            print(f"  [{problem.kind}] {problem}")
        summary = ", ".join(f"{k}: {n}" for k, n in report.counts.items()) or "none"
        print(f"problems: {len(report.problems)} ({summary})")
    return 0 if report.ok else 1


def inspection(dataset: DrivingDataset, index: int) -> dict:
    """Sample ``index`` (no augmentation) as plain JSON-ready values."""
    raw = dataset.raw(index)
    s = dataset[index]
    cmd = int(np.argmax(s["command"].numpy()))
    return {
        "sample": dataset.describe(index),
        "image": str(raw.image),
        "main_shape": list(s["main"].shape), "focus_shape": list(s["focus"].shape),
        "speed": raw.ego.speed, "speed_input": float(s["speed"][0]),
        "target_point": s["target_point"].tolist(),
        "command": cmd, "command_name": COMMAND_NAMES[cmd], "road_option": raw.ego.command,
        "waypoints": s["waypoints"].tolist(),
        "action": s["action"].tolist(),
        "action_alpha": s["action_alpha"].tolist(), "action_beta": s["action_beta"].tolist(),
        "has_dist": bool(s["has_dist"]), "only_ap_brake": bool(s["only_ap_brake"]),
        "has_feature": bool(s["has_feature"]), "feature_norm": float(s["feature"].norm()),
        "value": float(s["value"]),
        "future_action": s["future_action"].tolist(),
        "global": {"north": raw.ego.north, "east": raw.ego.east, "theta": raw.ego.theta,
                   "target_north": raw.ego.target_north, "target_east": raw.ego.target_east},
    }


def inspect_command(path: Path, index: int = 0, json: bool = False,
                    config: Optional[str] = None, set: Optional[list[str]] = None) -> int:
    """Print sample INDEX's model inputs and targets (ego frame: x forward, y left, metres)."""
    dataset = DrivingDataset(path, _config(config, set), train=False)
    info = inspection(dataset, index)
    if json:
        print(_json.dumps(info, indent=1))
        return 0
    for key, value in info.items():
        print(f"{key:>14}: {value}")
    return 0


def measure_throughput(path: Path, cfg: Config, workers: int, batch_size: int, batches: int,
                       train: bool = True) -> dict:
    """Samples/s of a DataLoader alone over ``batches`` batches, worker start-up included."""
    from .loader import CheckedLoader

    dataset = DrivingDataset(path, cfg, train=train)
    loader = CheckedLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=workers,
                           drop_last=len(dataset) >= batch_size)
    count, start = 0, time.perf_counter()   # worker start-up included
    it = iter(loader)
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        count += int(batch["main"].shape[0])
    elapsed = time.perf_counter() - start
    return {"samples": count, "seconds": elapsed, "samples_per_s": count / elapsed if elapsed else 0.0,
            "workers": workers, "batch_size": batch_size, "dataset_size": len(dataset)}


def measure_train_step(path: Path, cfg: Config, batch_size: int, steps: int, device: str = "cpu") -> dict:
    """Samples/s of the training step alone (forward, loss, backward, Adam) on one batch of
    ``path`` held in memory, after one warm-up step."""
    import torch

    from efficientfuser.model import INPUT_NAMES, build_model
    from efficientfuser.train.losses import compute_losses

    dataset = DrivingDataset(path, cfg, train=True)
    items = [dataset[i % len(dataset)] for i in range(batch_size)]
    batch = {k: torch.stack([it[k] for it in items]).to(device) for k in items[0]}
    model = build_model(cfg.model, load_pretrained=False).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)

    def step() -> None:
        losses = compute_losses(model(**{k: batch[k] for k in INPUT_NAMES}), batch, cfg.train.loss)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()

    step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    elapsed = time.perf_counter() - start
    return {"samples_per_s": batch_size * steps / elapsed, "batch_size": batch_size, "steps": steps}


def throughput_command(path: Path, workers: int = 0, batch_size: int = 32, batches: int = 10,
                       train: bool = True, step: bool = False, device: str = "cpu",
                       config: Optional[str] = None, set: Optional[list[str]] = None) -> int:
    """Measure loader samples/s alone (DataLoader with WORKERS processes, no model); with
    --step also the training step's samples/s alone, to see whether the loader keeps up."""
    cfg = _config(config, set)
    result = measure_throughput(path, cfg, workers, batch_size, batches, train)
    print(f"loader: {result['samples']} samples in {result['seconds']:.2f} s: "
          f"{result['samples_per_s']:.1f} samples/s ({workers} workers, batch {batch_size})")
    if step:
        s = measure_train_step(path, cfg, batch_size, max(1, batches // 2), device)
        ratio = result["samples_per_s"] / s["samples_per_s"]
        print(f"training step ({cfg.name}, {device}): {s['samples_per_s']:.1f} samples/s; "
              f"the loader delivers {ratio:.1f}x that")
    return 0
