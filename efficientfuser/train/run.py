"""``efficientfuser train``: the recipe, on one CPU or many GPUs (DDP), read top to bottom.

Output folder layout (``--out``, default ``runs/<config name>``)::

    config.yaml             the resolved configuration of this run
    last/                   model.safetensors + config.yaml after the latest epoch
    best/                   the same for the best val/tcp_metric (or the latest without --val)
    checkpoints/last.ckpt   Lightning's full state (optimizer, schedule, loop) for --resume
    tb/, csv/               TensorBoard and CSV logs
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Optional

import lightning as L
import torch

from efficientfuser.checkpoint import load_weights, save_checkpoint
from efficientfuser.config import Config, ConfigError, load_config
from efficientfuser.train.module import DrivingDataModule, EfficientFuserModule

log = logging.getLogger(__name__)


class ExportWeights(L.Callback):
    """After every epoch: ``last/`` and, when validation improves, ``best/`` (safetensors +
    config.yaml), written by rank 0 only."""

    def __init__(self, out: Path, cfg: Config):
        self.out, self.cfg = out, cfg
        self.best = float("inf")

    def on_train_epoch_end(self, trainer: L.Trainer, module: EfficientFuserModule) -> None:
        if not trainer.is_global_zero:
            return
        save_checkpoint(self.out / "last", module.model, self.cfg)
        metric = trainer.callback_metrics.get("val/tcp_metric")
        value = float(metric) if metric is not None else -float(trainer.current_epoch)
        if value <= self.best:
            self.best = value
            save_checkpoint(self.out / "best", module.model, self.cfg)

    def state_dict(self) -> dict:
        return {"best": self.best}

    def load_state_dict(self, state: dict) -> None:
        self.best = float(state.get("best", float("inf")))


def batch_plan(cfg: Config, world: int) -> tuple[int, int]:
    """(per-device batch, gradient accumulation) giving the effective ``train.batch_size``."""
    t = cfg.train
    per_device = t.micro_batch_size or max(1, t.batch_size // world)
    accumulate = max(1, t.batch_size // (per_device * world))
    if per_device * world * accumulate != t.batch_size:
        raise ConfigError(f"train.batch_size={t.batch_size} is not a multiple of "
                          f"micro_batch_size x devices = {per_device} x {world}")
    return per_device, accumulate


def fit(cfg: Config, data: str, val: Optional[str] = None, out: Optional[Path] = None,
        devices: int = 1, num_nodes: int = 1, accelerator: str = "auto", resume: Optional[Path] = None,
        progress: bool = True, load_pretrained: bool = True, init: Optional[Path] = None) -> Path:
    """Train ``cfg`` on ``data``; returns the output folder. ``init``: start from the weights
    of this checkpoint (loaded strictly; a fresh optimizer and schedule, unlike ``resume``)."""
    out = Path(out or Path("runs") / cfg.name)
    L.seed_everything(cfg.train.seed, workers=True, verbose=False)
    if accelerator == "cpu" or not torch.cuda.is_available():
        # Leave a core to each loader worker: oversubscribed OpenMP threads spin and slow the
        # step several times over (measured: 2 threads on 2 busy cores ran 4x slower than 1).
        cores = os.cpu_count() or 1
        torch.set_num_threads(max(1, cores // devices - cfg.train.num_workers))
    world = devices * num_nodes
    per_device, accumulate = batch_plan(cfg, world)
    cfg.save(out / "config.yaml")
    module = EfficientFuserModule(cfg, load_pretrained=load_pretrained and init is None)
    if init is not None:
        load_weights(module.model, init)
    datamodule = DrivingDataModule(cfg, data, val, per_device)
    trainer = L.Trainer(
        default_root_dir=str(out),
        max_epochs=cfg.train.epochs,
        max_steps=cfg.train.max_steps,
        accelerator=accelerator,
        devices=devices,
        num_nodes=num_nodes,
        strategy="ddp" if world > 1 else "auto",
        precision=cfg.train.precision,
        accumulate_grad_batches=accumulate,
        check_val_every_n_epoch=cfg.train.val_every,
        use_distributed_sampler=False,           # EpochSampler shards by rank itself
        logger=[L.pytorch.loggers.TensorBoardLogger(str(out), name="tb"),
                L.pytorch.loggers.CSVLogger(str(out), name="csv")],
        callbacks=[L.pytorch.callbacks.ModelCheckpoint(dirpath=str(out / "checkpoints"), save_last=True,
                                                       save_top_k=0, every_n_epochs=1),
                   ExportWeights(out, cfg)],
        enable_progress_bar=progress,
        enable_model_summary=False,
        log_every_n_steps=1,
        num_sanity_val_steps=0,
        deterministic=False,
    )
    trainer.fit(module, datamodule=datamodule, ckpt_path=str(resume) if resume else None)
    return out


def train_command(*, data: str, config: str = "paper", val: Optional[str] = None, out: Optional[Path] = None,
                  devices: int = 1, num_nodes: int = 1, accelerator: str = "auto",
                  resume: Optional[Path] = None, init: Optional[Path] = None,
                  set: Optional[list[str]] = None) -> int:
    """Train on TCP-format data (a packed_data.npy or a folder of route folders).

    --set dotted.key=value overrides the recipe, e.g. --set train.micro_batch_size=32
    (gradient accumulation up to train.batch_size) or --set train.precision=bf16-mixed.
    --init CKPT starts from a trained checkpoint's weights (fine-tuning; --resume continues a
    run with its optimizer state).
    """
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    cfg = load_config(config, set or [])
    if resume is not None and not Path(resume).exists():
        raise FileNotFoundError(f"--resume {resume}: no such checkpoint")
    torch.set_float32_matmul_precision("high")
    if init is not None and resume is not None:
        raise ConfigError("--init and --resume: give one (--resume already restores the weights)")
    folder = fit(cfg, data, val, out, devices, num_nodes, accelerator, resume, init=init)
    print(f"trained weights: {folder / 'best'} and {folder / 'last'}")
    return 0
