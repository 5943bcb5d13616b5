"""``efficientfuser data throughput``: does the loader keep up with training? The samples/s of
a DataLoader alone, and of the training step alone on one batch held in memory."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

from efficientfuser.config import Config
from efficientfuser.data.commands import command_config
from efficientfuser.data.dataset import DrivingDataset
from efficientfuser.data.loader import CheckedLoader


def measure_throughput(
    path: Path, cfg: Config, workers: int, batch_size: int, batches: int, train: bool = True
) -> dict:
    """Samples/s of a DataLoader alone over ``batches`` batches, worker start-up included."""
    dataset = DrivingDataset(path, cfg, train=train)
    loader = CheckedLoader(
        dataset, batch_size=batch_size, shuffle=True, num_workers=workers, drop_last=len(dataset) >= batch_size
    )
    count, start = 0, time.perf_counter()  # worker start-up included
    it = iter(loader)
    for _ in range(batches):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        count += int(batch["main"].shape[0])
    elapsed = time.perf_counter() - start
    return {
        "samples": count,
        "seconds": elapsed,
        "samples_per_s": count / elapsed if elapsed else 0.0,
        "workers": workers,
        "batch_size": batch_size,
        "dataset_size": len(dataset),
    }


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


def throughput_command(
    path: Path,
    workers: int = 0,
    batch_size: int = 32,
    batches: int = 10,
    train: bool = True,
    step: bool = False,
    device: str = "cpu",
    config: Optional[str] = None,
    set: Optional[list[str]] = None,
) -> int:
    """Measure loader samples/s alone (DataLoader with WORKERS processes, no model); with
    --step also the training step's samples/s alone, to see whether the loader keeps up."""
    cfg = command_config(config, set)
    result = measure_throughput(path, cfg, workers, batch_size, batches, train)
    print(
        f"loader: {result['samples']} samples in {result['seconds']:.2f} s: "
        f"{result['samples_per_s']:.1f} samples/s ({workers} workers, batch {batch_size})"
    )
    if step:
        s = measure_train_step(path, cfg, batch_size, max(1, batches // 2), device)
        ratio = result["samples_per_s"] / s["samples_per_s"]
        print(
            f"training step ({cfg.name}, {device}): {s['samples_per_s']:.1f} samples/s; "
            f"the loader delivers {ratio:.1f}x that"
        )
    return 0
