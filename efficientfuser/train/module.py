"""Lightning glue: the module (one step function for train and val), the data module, and a
sampler whose order depends only on (seed, epoch, rank), so that a resumed run or a run on
several processes sees exactly the samples (and augmentations) an uninterrupted one would."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator
from typing import Optional

import lightning as L
import numpy as np
import torch
from torch.utils.data import Sampler

from efficientfuser.config import Config, TrainConfig
from efficientfuser.data.dataset import DrivingDataset
from efficientfuser.data.loader import CheckedLoader
from efficientfuser.errors import UserError
from efficientfuser.model import INPUT_NAMES, build_model
from efficientfuser.train.losses import compute_losses, tcp_metric

log = logging.getLogger(__name__)


class NonFiniteError(UserError, ArithmeticError):
    """Training diverged: a loss or a weight is NaN or infinite."""


def learning_rate(epoch: int, cfg: TrainConfig) -> float:
    """The paper's schedule: ``lr`` until ``second_phase_epoch``, then ``lr_second_phase``;
    within each phase halved every ``halve_every`` epochs (5e-4, 2.5e-4, 1e-4, 5e-5)."""
    if epoch < cfg.second_phase_epoch:
        return cfg.lr * 0.5 ** (epoch // cfg.halve_every)
    return cfg.lr_second_phase * 0.5 ** ((epoch - cfg.second_phase_epoch) // cfg.halve_every)


class EpochSampler(Sampler[int]):
    """A permutation drawn from (seed, epoch), strided over the ranks (padded to equal length).
    ``set_epoch`` (Lightning calls it before each epoch's loader starts) also tells the dataset,
    whose augmentation is drawn from (seed, epoch, index).

    A dataset with sampling ``weights`` (``data.weights``) gives epochs of round(sum(weights))
    draws, sample i drawn floor or ceil of its weight (scaled to that total) times: systematic
    sampling over the samples in order, so a weight of 0.5 takes every other frame of a route
    and 3 takes each frame three times."""

    def __init__(self, dataset: DrivingDataset, seed: int, shuffle: bool, rank: int = 0, world: int = 1):
        self.dataset, self.seed, self.shuffle, self.rank, self.world = dataset, seed, shuffle, rank, world
        self.epoch = 0
        self.skip = 0  # indices of this epoch already trained (a resumed run)
        self.weights = getattr(dataset, "weights", None)
        self.total = len(dataset) if self.weights is None else max(1, round(float(self.weights.sum())))
        self.per_rank = math.ceil(self.total / world)

    def set_epoch(self, epoch: int) -> None:
        if epoch != self.epoch:
            self.skip = 0
        self.epoch = epoch
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)

    def resume_at(self, epoch: int, skip: int) -> None:
        """The next iteration is epoch ``epoch`` without its first ``skip`` indices."""
        self.set_epoch(epoch)
        self.skip = skip

    def __len__(self) -> int:
        return self.per_rank

    def __iter__(self) -> Iterator[int]:
        rng = np.random.default_rng([self.seed, self.epoch])
        if self.weights is None:
            order = rng.permutation(self.total) if self.shuffle else np.arange(self.total)
        else:
            edges = np.cumsum(self.weights) * (self.total / self.weights.sum())  # (n,) ends at total
            picks = np.minimum(
                np.searchsorted(edges, rng.random() + np.arange(self.total), side="right"), len(edges) - 1
            )  # (total,) in order
            order = rng.permutation(picks) if self.shuffle else picks
        order = np.resize(order, self.per_rank * self.world)  # pad by wrapping around
        skip, self.skip = self.skip, 0
        return iter(order[self.rank :: self.world][skip:].tolist())


class ResumableLoader(CheckedLoader):
    """The training loader, whose position Lightning saves in a resume point
    (``state_dict``) and restores before the resumed run's first batch (``load_state_dict``):
    the epoch, and the batches of it trained so far, which the resumed run skips.

    ``trained`` gives the batches trained in the current epoch (the trainer's count)."""

    def __init__(
        self, dataset: DrivingDataset, sampler: EpochSampler, batch_size: int, trained: Callable[[], int], **options
    ):
        super().__init__(dataset, sampler=sampler, batch_size=batch_size, **options)
        self.epoch_sampler, self.trained = sampler, trained

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch_sampler.epoch, "batches": int(self.trained()), "length": len(self)}

    def load_state_dict(self, state: dict[str, int]) -> None:
        epoch, batches = int(state["epoch"]), int(state["batches"])
        if int(state.get("length", len(self))) != len(self):
            log.warning(
                "resuming on %d batches an epoch where the checkpoint had %d: the run is not "
                "the same as the uninterrupted one",
                len(self),
                state["length"],
            )
        if batches >= len(self):  # saved at the epoch's end: the next one starts whole
            self.epoch_sampler.resume_at(epoch + 1, 0)
        else:
            self.epoch_sampler.resume_at(epoch, batches * self.batch_size)


class DrivingDataModule(L.LightningDataModule):
    """The training and validation sets (opened, and so checked, before the trainer starts)."""

    def __init__(
        self, cfg: Config, train_set: DrivingDataset, val_set: Optional[DrivingDataset], per_device_batch: int
    ):
        super().__init__()
        self.cfg, self.train_set, self.val_set, self.batch = cfg, train_set, val_set, per_device_batch

    def _sampler(self, dataset: DrivingDataset, shuffle: bool) -> EpochSampler:
        trainer = self.trainer
        rank, world = (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)
        return EpochSampler(dataset, self.cfg.train.seed, shuffle, rank, world)

    def _options(self) -> dict:
        return dict(
            num_workers=self.cfg.train.num_workers,
            persistent_workers=False,
            pin_memory=torch.cuda.is_available(),
            drop_last=False,
        )

    def train_dataloader(self) -> ResumableLoader:
        progress = self.trainer.fit_loop.epoch_loop.batch_progress
        return ResumableLoader(
            self.train_set,
            self._sampler(self.train_set, shuffle=True),
            self.batch,
            trained=lambda: progress.current.processed,
            **self._options(),
        )

    def val_dataloader(self) -> CheckedLoader | list:
        if self.val_set is None:
            return []
        return CheckedLoader(
            self.val_set, sampler=self._sampler(self.val_set, shuffle=False), batch_size=self.batch, **self._options()
        )


class EfficientFuserModule(L.LightningModule):
    def __init__(self, cfg: Config, load_pretrained: bool = True):
        super().__init__()
        self.cfg = cfg
        self.model = build_model(cfg.model, load_pretrained=load_pretrained)
        self.memory_format = torch.channels_last if cfg.train.channels_last else torch.contiguous_format
        self.model.to(memory_format=self.memory_format)
        self.frozen = self.model.image_stages(cfg.train.freeze_image_stages)
        for part in self.frozen:  # no gradients, so no backward through them; eval mode
            part.requires_grad_(False).eval()

    def train(self, mode: bool = True) -> EfficientFuserModule:
        """``train()`` (Lightning calls it after validation) that keeps the frozen stages in
        eval mode: their BatchNorm normalises with, and keeps, the statistics they came with."""
        super().train(mode)
        for part in self.frozen:
            part.eval()
        return self

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self.model(
            **{
                k: batch[k].contiguous(memory_format=self.memory_format) if batch[k].dim() == 4 else batch[k]
                for k in INPUT_NAMES
            }
        )

    def _check_finite(self, values: dict[str, torch.Tensor], what: str) -> None:
        """Stop a diverged run, naming what went NaN or infinite, before the optimizer step."""
        flags = torch.stack([torch.isfinite(v).all() for v in values.values()])
        if not bool(flags.all()):
            bad = [k for k, ok in zip(values, flags.tolist()) if not ok]
            names = ", ".join(bad[:4]) + (f" and {len(bad) - 4} more" if len(bad) > 4 else "")
            raise NonFiniteError(
                f"{what}: {names} not finite at epoch {self.current_epoch}, step "
                f"{self.global_step}: training stopped before the optimizer step, no "
                "weights written for this epoch (lower train.lr?)"
            )

    def _step(self, batch: dict[str, torch.Tensor], stage: str) -> torch.Tensor:
        out = self(batch)
        self._check_finite(out, f"{stage} outputs")  # the losses' Beta needs finite ones
        losses = compute_losses(out, batch, self.cfg.train.loss)
        self._check_finite(losses, f"{stage} loss")
        if stage == "val":
            losses.update(tcp_metric(out, batch, self.cfg.control.beta_decode))
        n = batch["main"].shape[0]
        self.log_dict(
            {f"{stage}/{k}": v.detach() for k, v in losses.items()},
            batch_size=n,
            on_step=stage == "train",
            on_epoch=True,
            sync_dist=stage == "val",
            prog_bar=False,
        )
        self.log(
            f"{stage}_loss",
            losses["total"].detach(),
            batch_size=n,
            prog_bar=True,
            on_step=stage == "train",
            on_epoch=True,
            sync_dist=stage == "val",
        )
        return losses["total"]

    def training_step(self, batch, batch_idx):
        return self._step(batch, "train")

    def validation_step(self, batch, batch_idx):
        self._step(batch, "val")

    def configure_optimizers(self):
        t = self.cfg.train
        # fused: one kernel over all parameters (CPU and CUDA); the per-tensor loop cost 38 ms a
        # step against 12 on the sim demo's 7.2 M parameters, 2 CPU threads
        opt = torch.optim.Adam(self.parameters(), lr=t.lr, weight_decay=t.weight_decay, fused=True)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda epoch: learning_rate(epoch, t) / t.lr)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}
