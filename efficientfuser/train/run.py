"""``efficientfuser train``: the recipe, on one CPU or many GPUs (DDP), read top to bottom.

Output folder layout (``--out``, default ``runs/<config name>``)::

    config.yaml             the resolved configuration of this run
    last/                   model.safetensors + config.yaml after the latest epoch
    best/                   the same for the best val/tcp_metric (or the latest without --val)
                            (with train.ema_decay > 0 both hold the weights' moving average)
    checkpoints/last.ckpt   the whole training state for --resume (train/resume.py), written
                            every train.checkpoint_every_epochs epochs and, with
                            train.checkpoint_every_steps, within them
    tb/, csv/               TensorBoard and CSV logs

Every file is written atomically, so a kill at any moment leaves each one whole. Before anything
is written, the data is opened (a dataset without samples is refused), the ``--resume`` or
``--init`` file is checked against the network, and the configuration has been validated; a
loss that turns NaN or infinite stops the run before the optimizer step, and no weights that
are not finite are ever written.
"""

from __future__ import annotations

import logging
import os
import signal
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Optional

import lightning as L
import torch

from efficientfuser.checkpoint import load_weights, save_checkpoint
from efficientfuser.cluster import task_cpus
from efficientfuser.config import Config, ConfigError, load_config
from efficientfuser.data.dataset import DrivingDataset
from efficientfuser.data.roots import DataSpec
from efficientfuser.errors import CommandError
from efficientfuser.run_lock import folder_lock
from efficientfuser.train.module import DrivingDataModule, EfficientFuserModule, NonFiniteError
from efficientfuser.train.resume import RESUME_FILE, AtomicCheckpointIO, ResumePoints, check_resume_point, named_write
from efficientfuser.train.run_folder import claim_folder, lead_process, resumed_config

log = logging.getLogger(__name__)

SIGTERM_STATUS = 128 + signal.SIGTERM  # the exit status of a run stopped by SIGTERM, as a shell reports one


class WeightAverage(L.Callback):
    """``train.ema_decay``: an exponential moving average of the model's state, updated after
    every optimizer step (``avg <- d avg + (1 - d) w``, BatchNorm statistics alike; integer
    buffers copied), starting from the weights the run starts with. Validation runs on it and
    :class:`ExportWeights` saves it; its state travels in Lightning's checkpoint (``--resume``)."""

    def __init__(self, decay: float):
        self.decay = decay
        self.average: Optional[dict[str, torch.Tensor]] = None
        self.step = 0  # the trainer's global step at the last update

    def on_fit_start(self, trainer: L.Trainer, module: EfficientFuserModule) -> None:
        if self.average is None:  # else restored by load_state_dict (resume)
            self.average = _copy_state(module.model)
        # the live tensors, paired with their averages once: load_state_dict copies into them in
        # place, so the pairs stay valid; one foreach lerp instead of ~1200 (12 ms -> 3 ms a step)
        live = module.model.state_dict()
        floats = [k for k, v in live.items() if v.is_floating_point()]
        others = [k for k, v in live.items() if not v.is_floating_point()]
        self._pairs = (
            [self.average[k] for k in floats],
            [live[k] for k in floats],
            [(self.average[k], live[k]) for k in others],
        )

    @torch.no_grad()
    def on_train_batch_end(
        self, trainer: L.Trainer, module: EfficientFuserModule, outputs, batch, batch_idx: int
    ) -> None:
        if trainer.global_step == self.step:  # accumulating gradients: no step taken
            return
        self.step = trainer.global_step
        averages, values, others = self._pairs
        torch._foreach_lerp_(averages, values, 1.0 - self.decay)
        for average, value in others:  # integer buffers (BatchNorm's step count)
            average.copy_(value)

    def _swap_in(self, module: EfficientFuserModule) -> dict[str, torch.Tensor]:
        """Load the average into the model; returns the trained state it replaced."""
        live = _copy_state(module.model)
        module.model.load_state_dict(self.average)
        return live

    @contextmanager
    def applied(self, module: EfficientFuserModule) -> Iterator[None]:
        """The average in the model for the ``with`` block, the trained weights back after it."""
        live = self._swap_in(module)
        try:
            yield
        finally:
            module.model.load_state_dict(live)

    def on_validation_epoch_start(self, trainer: L.Trainer, module: EfficientFuserModule) -> None:
        self._live = self._swap_in(module)

    def on_validation_epoch_end(self, trainer: L.Trainer, module: EfficientFuserModule) -> None:
        module.model.load_state_dict(self._live)
        self._live = None

    def state_dict(self) -> dict:
        return {"average": self.average, "step": self.step}

    def load_state_dict(self, state: dict) -> None:
        self.average, self.step = state["average"], int(state["step"])


def _copy_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


class ExportWeights(L.Callback):
    """After every epoch: ``last/`` and, when validation improves, ``best/`` (safetensors +
    config.yaml), written by rank 0 only; the weights of ``average`` when given. The epoch's
    resume point (``points``) is written first, so a failed write never leaves ``last/`` or
    ``best/`` ahead of the point they follow (the point holds the epoch's best metric)."""

    def __init__(
        self, out: Path, cfg: Config, average: Optional[WeightAverage] = None, points: Optional[ResumePoints] = None
    ):
        self.out, self.cfg, self.average, self.points = out, cfg, average, points
        self.best = float("inf")
        if points is not None:
            points.by_caller = True

    def on_train_epoch_end(self, trainer: L.Trainer, module: EfficientFuserModule) -> None:
        metric = trainer.callback_metrics.get("val/tcp_metric")
        value = float(metric) if metric is not None else -float(trainer.current_epoch)
        improved = value <= self.best
        self.best = min(self.best, value)
        exported = self.average.average if self.average is not None else module.model.state_dict()
        check_finite_state(exported, trainer.current_epoch)
        if self.points is not None:
            self.points.epoch_end(trainer)
        if not trainer.is_global_zero:
            return
        with self.average.applied(module) if self.average is not None else nullcontext():
            for name in ("last", "best") if improved else ("last",):
                with named_write(self.out / name):
                    save_checkpoint(self.out / name, module.model, self.cfg)

    def state_dict(self) -> dict:
        return {"best": self.best}

    def load_state_dict(self, state: dict) -> None:
        self.best = float(state.get("best", float("inf")))


def check_finite_weights(model: torch.nn.Module, epoch: int) -> None:
    """Refuse to write weights that are NaN or infinite (checked in one pass per epoch)."""
    check_finite_state(model.state_dict(), epoch)


def check_finite_state(state: dict[str, torch.Tensor], epoch: int) -> None:
    """:func:`check_finite_weights` of a state dict (the model's, or its weight average)."""
    values = [t for t in state.values() if t.is_floating_point()]
    largest = torch.stack(torch._foreach_norm(values, float("inf")))  # NaN stays NaN
    if not bool(torch.isfinite(largest).all()):
        names = [k for k, t in state.items() if t.is_floating_point() and not torch.isfinite(t).all()]
        raise NonFiniteError(
            f"weights: {len(names)} tensors not finite after epoch {epoch} ({', '.join(names[:3])}"
            f"{', ...' if len(names) > 3 else ''}): training stopped, none written"
        )


def batch_plan(cfg: Config, world: int) -> tuple[int, int]:
    """(per-device batch, gradient accumulation) giving the effective ``train.batch_size``."""
    t = cfg.train
    per_device = t.micro_batch_size or max(1, t.batch_size // world)
    accumulate = max(1, t.batch_size // (per_device * world))
    if per_device * world * accumulate != t.batch_size:
        raise ConfigError(
            f"train.batch_size={t.batch_size} is not a multiple of micro_batch_size x devices = {per_device} x {world}"
        )
    return per_device, accumulate


def open_data(cfg: Config, data: DataSpec, val: Optional[DataSpec]) -> tuple[DrivingDataset, Optional[DrivingDataset]]:
    """The training and validation sets, each of one root or several (or list files of them:
    data/roots.py); a missing root, one given twice, or one without samples is refused."""
    return (DrivingDataset(data, cfg, train=True), DrivingDataset(val, cfg, train=False) if val is not None else None)


def fit(
    cfg: Config,
    data: DataSpec,
    val: Optional[DataSpec] = None,
    out: Optional[Path] = None,
    devices: int = 1,
    num_nodes: int = 1,
    accelerator: str = "auto",
    resume: Optional[Path] = None,
    progress: bool = True,
    load_pretrained: bool = True,
    init: Optional[Path] = None,
    callbacks: Sequence[L.Callback] = (),
    overwrite: bool = False,
) -> Path:
    """Train ``cfg`` on ``data`` (a root, or several: data/roots.py), validating on ``val``;
    returns the output folder. ``init``: start from the weights of this checkpoint (loaded
    strictly; a fresh optimizer and schedule, unlike ``resume``). ``callbacks``: Lightning
    callbacks run after this module's own at every hook (the kill test's stops the run at a
    given step). An ``out`` holding a run is refused unless ``resume`` continues it or
    ``overwrite`` starts it again; a resume keeps the run's config (train/run_folder.py). The
    folder is locked while the run writes it (run_lock.py)."""
    out = Path(out or Path("runs") / cfg.name)
    cfg = resumed_config(cfg, out, resume)
    L.seed_everything(cfg.train.seed, workers=True, verbose=False)
    if accelerator == "cpu" or not torch.cuda.is_available():
        # Leave a core to each loader worker: oversubscribed OpenMP threads spin and slow the
        # step several times over (measured: 2 threads on 2 busy cores ran 4x slower than 1).
        # A Ray task (an ablation run on a cluster) has the CPUs it was given.
        cores = task_cpus() or os.cpu_count() or 1
        torch.set_num_threads(max(1, cores // devices - cfg.train.num_workers))
    per_device, accumulate = batch_plan(cfg, devices * num_nodes)
    # everything that can be refused is checked before anything is written to `out`
    train_set, val_set = open_data(cfg, data, val)
    module = EfficientFuserModule(cfg, load_pretrained=load_pretrained and init is None)
    if init is not None:
        load_weights(module.model, init)
    if resume is not None:
        check_resume_point(resume, module.model)
    lead = lead_process()  # DDP's other ranks run this same call in the same folder
    with folder_lock(out) if lead else nullcontext():
        if lead:
            claim_folder(out, resume, overwrite)
        with named_write(out / "config.yaml"):
            cfg.save(out / "config.yaml")
        datamodule = DrivingDataModule(cfg, train_set, val_set, per_device)
        trainer = make_trainer(cfg, out, devices, num_nodes, accelerator, accumulate, progress, callbacks)
        run_trainer(trainer, module, datamodule, resume, out)
    return out


def make_trainer(
    cfg: Config,
    out: Path,
    devices: int,
    num_nodes: int,
    accelerator: str,
    accumulate: int,
    progress: bool,
    callbacks: Sequence[L.Callback],
) -> L.Trainer:
    """The Lightning trainer of :func:`fit`, with this module's callbacks before ``callbacks``."""
    average = WeightAverage(cfg.train.ema_decay) if cfg.train.ema_decay > 0 else None
    points = ResumePoints(out, cfg.train.checkpoint_every_epochs, cfg.train.checkpoint_every_steps)
    world = devices * num_nodes
    return L.Trainer(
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
        use_distributed_sampler=False,  # EpochSampler shards by rank itself
        logger=[
            L.pytorch.loggers.TensorBoardLogger(str(out), name="tb"),
            L.pytorch.loggers.CSVLogger(str(out), name="csv"),
        ],
        # ExportWeights writes the epoch-end resume point (holding the epoch's best metric)
        # before the epoch's weights
        callbacks=[
            *([average] if average is not None else []),
            ExportWeights(out, cfg, average, points),
            points,
            *callbacks,
        ],
        enable_checkpointing=False,  # ResumePoints writes them
        plugins=[AtomicCheckpointIO()],
        enable_progress_bar=progress,
        enable_model_summary=False,
        log_every_n_steps=10,
        num_sanity_val_steps=0,
        deterministic=False,
    )


def run_trainer(
    trainer: L.Trainer, module: EfficientFuserModule, datamodule: DrivingDataModule, resume: Optional[Path], out: Path
) -> None:
    """``trainer.fit``; stopped by a signal, the exit status tells it (Lightning's own would be
    0 for SIGTERM, 1 for Ctrl-C): KeyboardInterrupt (130) for SIGINT, 143 for SIGTERM."""
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(resume) if resume else None, weights_only=True)
    except SystemExit:
        if not trainer.interrupted:
            raise
        point = out / RESUME_FILE
        then = f"; continue with --resume {point}" if point.exists() else " before its first resume point"
        if trainer.received_sigterm:
            log.info("stopped by SIGTERM%s", then)
            raise SystemExit(SIGTERM_STATUS) from None
        log.info("interrupted%s", then)
        raise KeyboardInterrupt from None


def train_command(
    *,
    data: list[str],
    config: str = "paper",
    val: Optional[list[str]] = None,
    out: Optional[Path] = None,
    devices: int = 1,
    num_nodes: int = 1,
    accelerator: str = "auto",
    resume: Optional[Path] = None,
    init: Optional[Path] = None,
    set: Optional[list[str]] = None,
    overwrite: bool = False,
) -> int:
    """Train on TCP-format data (a packed_data.npy or a folder of route folders).

    --data and --val take several roots (--data town01 town01_addition town03), or .txt files
    listing them (one a line; # comments; relative to the list file's folder), read as one set.

    --set dotted.key=value overrides the recipe, e.g. --set train.micro_batch_size=32
    (gradient accumulation up to train.batch_size) or --set train.precision=bf16-mixed.
    --init CKPT starts from a trained checkpoint's weights (fine-tuning); --resume
    RUN/checkpoints/last.ckpt continues a run, stopped or killed, from its last resume point
    (written every train.checkpoint_every_epochs epochs and train.checkpoint_every_steps steps),
    keeping its recipe: it may change only train.epochs, train.max_steps, train.num_workers and
    how often resume points are written. An --out that holds a run is refused unless resumed,
    or started again with --overwrite; one job at a time may write a folder (a second is
    refused, naming the first). Stopped by Ctrl-C the command exits 130, by SIGTERM 143.
    """
    # force: a handler on the stderr of this call, not on one a previous call in this process had
    logging.basicConfig(level=logging.INFO, format="%(message)s", force=True)
    if init is not None and resume is not None:
        raise CommandError("--init and --resume: give one (--resume already restores the weights)")
    if overwrite and resume is not None:
        raise CommandError("--overwrite and --resume: give one (--resume continues the run in its folder)")
    cfg = load_config(config, set or [])
    torch.set_float32_matmul_precision("high")
    folder = fit(cfg, data, val, out, devices, num_nodes, accelerator, resume, init=init, overwrite=overwrite)
    written = [str(folder / name) for name in ("best", "last") if (folder / name / "model.safetensors").exists()]
    print(
        f"trained weights: {' and '.join(written)}"
        if written
        else f"no weights written to {folder} (the run ended before its first epoch did)"
    )
    return 0
