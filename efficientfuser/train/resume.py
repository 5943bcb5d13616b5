"""Resume points: ``checkpoints/last.ckpt``, the whole training state, written while training runs.

A resume point holds what Lightning saves (weights, optimizer, learning-rate schedule, loop
counters, every callback's state: the weight average and its step, the best validation metric)
and what this project adds:

* the training loader's position (:class:`efficientfuser.train.module.ResumableLoader`: the
  epoch and the batches already trained in it), so a run resumed mid-epoch trains the rest of
  that epoch's batches, in the same order, with the same augmentation;
* the global RNG states of torch, NumPy and Python, restored when training starts again.

It is written after every ``train.checkpoint_every_epochs``-th epoch and every
``train.checkpoint_every_steps`` optimizer steps, atomically (:class:`AtomicCheckpointIO`), so a
kill at any moment leaves the last complete one; ``--resume`` then continues the run as if it
had not stopped. :func:`check_resume_point` reads a file given to ``--resume`` before anything
starts, safely (``weights_only=True``), and names what is wrong with it.
"""

from __future__ import annotations

import random
import re
import resource
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Optional

import lightning as L
import numpy as np
import torch
from lightning.fabric.plugins import TorchCheckpointIO

from efficientfuser.atomic import atomic_path
from efficientfuser.errors import UserError
from efficientfuser.weights import state_mismatch

RESUME_FILE = Path("checkpoints") / "last.ckpt"
# what a Lightning training checkpoint holds at least
CHECKPOINT_KEYS = ("state_dict", "optimizer_states", "lr_schedulers", "loops", "epoch", "global_step")


class ResumeError(UserError, ValueError):
    """A file given to ``--resume`` that is not a resume point of this network."""


class WriteError(UserError):
    """A file of the run that could not be written (disk full, a file-size limit, ...)."""


def _write_reason(exc: Exception) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY:
        return f"the write failed under a file-size limit of {limit} bytes (ulimit -f)"
    return f"the write failed ({' '.join(str(exc).split())[:120]}); is the disk full?"


@contextmanager
def named_write(target: str | Path, note: str = "") -> Iterator[None]:
    """A write of ``target`` in the ``with`` block whose failure is a :class:`WriteError` naming
    ``target`` (not the hidden temporary file it went to), with ``note`` after the reason.
    torch's writer reports a short write as a RuntimeError, hence that too."""
    try:
        yield
    except WriteError:
        raise
    except (OSError, RuntimeError) as exc:
        raise WriteError(f"{target}: could not be written ({_write_reason(exc)}){note}") from exc


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writer, through a temporary file, fsync and rename; a failed write
    is named (:func:`named_write`) and leaves the previous resume point."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Optional[Any] = None) -> None:
        with named_write(path, "; the previous resume point is kept, last/ and best/ were not updated"):
            with atomic_path(path) as tmp:
                torch.save(checkpoint, tmp)


class ResumePoints(L.Callback):
    """Writes ``<out>/checkpoints/last.ckpt`` every ``every_epochs`` epochs and every
    ``every_steps`` optimizer steps (0: none within an epoch), and carries the RNG states.
    ``by_caller``: the epoch-end point is left to whoever calls :meth:`epoch_end` (the callback
    that exports the weights, so that the point is written before them)."""

    def __init__(self, out: Path, every_epochs: int = 1, every_steps: int = 0, by_caller: bool = False):
        self.path = Path(out) / RESUME_FILE
        self.every_epochs, self.every_steps = every_epochs, every_steps
        self.by_caller = by_caller
        self.saved_step = -1
        self.rng: Optional[dict[str, Any]] = None  # restored states, applied at train start

    def _save(self, trainer: L.Trainer) -> None:
        trainer.save_checkpoint(self.path)
        self.saved_step = trainer.global_step

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs, batch, batch_idx: int) -> None:
        step = trainer.global_step
        # the last batch of an epoch is left to the epoch-end point, which follows it and also
        # holds what the epoch end does (validation, the exported weights, the schedule's step)
        if (
            self.every_steps
            and step > 0
            and step % self.every_steps == 0
            and step != self.saved_step
            and batch_idx + 1 < trainer.num_training_batches
        ):
            self._save(trainer)

    def epoch_end(self, trainer: L.Trainer) -> None:
        """The epoch-end point, when one is due (every rank calls it: the save is collective)."""
        if (trainer.current_epoch + 1) % self.every_epochs == 0:
            self._save(trainer)

    def on_train_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        if not self.by_caller:
            self.epoch_end(trainer)

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        # after the loader's iterator is made (which draws its workers' seed from torch's RNG),
        # so the RNG continues where the checkpoint left it
        if self.rng is not None:
            torch.set_rng_state(self.rng["torch"])
            np.random.set_state(
                (self.rng["numpy_kind"], self.rng["numpy_keys"].numpy().astype(np.uint32), *self.rng["numpy_rest"])
            )
            random.setstate(_as_tuples(self.rng["python"]))
            self.rng = None

    def state_dict(self) -> dict[str, Any]:
        kind, keys, *rest = np.random.get_state()
        # tensors and plain values only: the checkpoint loads with weights_only=True
        return {
            "saved_step": self.saved_step,
            "rng": {
                "torch": torch.get_rng_state(),
                "numpy_kind": kind,
                "numpy_keys": torch.from_numpy(keys.astype(np.int64)),
                "numpy_rest": list(rest),
                "python": random.getstate(),
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.saved_step = int(state.get("saved_step", -1))
        self.rng = state.get("rng")


def _as_tuples(value: Any) -> Any:
    """Python's RNG state with the tuples a round trip through a checkpoint may make lists."""
    return tuple(_as_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


def check_resume_point(path: str | Path, model: torch.nn.Module) -> None:
    """Refuse, naming the file, what ``--resume`` cannot continue: a missing file, one that is
    not a plain-tensor checkpoint (a pickle of anything else is never executed), not a
    Lightning training checkpoint, or one of another network."""
    path = Path(path)
    if not path.is_file():
        raise ResumeError(f"--resume {path}: no such checkpoint file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # refused by weights_only (a foreign pickle), truncated, not torch's
        text = " ".join(str(exc).split()) or type(exc).__name__
        refusal = re.search(r"WeightsUnpickler error: (.*?)(?: Check the documentation|$)", text)
        reason = f"refused by weights_only=True: {refusal.group(1)}" if refusal else text[:200]
        raise ResumeError(f"--resume {path}: not a readable training checkpoint ({reason})") from None
    missing = [k for k in CHECKPOINT_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise ResumeError(
            f"--resume {path}: not a training checkpoint (no {', '.join(missing)}; "
            f"resume from <run>/{RESUME_FILE.as_posix()}, or start from weights with --init)"
        )
    weights = state["state_dict"]
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise ResumeError(f"--resume {path}: state_dict is not a mapping of names to tensors")
    problem = state_mismatch(model.state_dict(), {str(k).removeprefix("model."): v for k, v in weights.items()})
    if problem is not None:
        raise ResumeError(f"--resume {path}: the checkpoint is of another network; {problem}")
