"""A training that kills itself with SIGKILL right after a given optimizer step, for the kill test.

    python -m tests.fakes.killed_training DATA OUT KILL_STEP SETTING...

runs ``fit`` on the ``cpu_tiny`` recipe with the ``--set``-style SETTINGs, and sends itself
``kill -9`` at the end of step KILL_STEP, after the project's callbacks have run for that step
(so every resume point up to it is written, and nothing later): the kill lands at the same
place on every run, however fast the machine.
"""

from __future__ import annotations

import os
import signal
import sys

import lightning as L

from efficientfuser.config import load_config
from efficientfuser.train.run import fit


class KillAtStep(L.Callback):
    def __init__(self, step: int):
        self.step = step

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs, batch, batch_idx: int) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)


def main(argv: list[str]) -> None:
    data, out, step, *settings = argv
    fit(
        load_config("cpu_tiny", settings),
        data,
        None,
        out,
        accelerator="cpu",
        progress=False,
        callbacks=[KillAtStep(int(step))],
    )
    raise SystemExit(f"the run ended before step {step}")


if __name__ == "__main__":
    main(sys.argv[1:])
