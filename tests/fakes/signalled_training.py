"""``efficientfuser train`` that sends itself a signal right after a given optimizer step.

    python -m tests.fakes.signalled_training SIGNAL STEP TRAIN_ARGUMENT...

runs the CLI (``efficientfuser.cli.main``) with the TRAIN_ARGUMENTs, its ``fit`` given one more
callback that sends SIGNAL (``SIGTERM``, ``SIGINT``) to this process at the end of step STEP:
the signal lands at the same place on every run, however fast the machine, and the exit status
is the command's own.
"""

from __future__ import annotations

import functools
import os
import signal
import sys

import lightning as L

import efficientfuser.train.run as run
from efficientfuser.cli import main


class SignalAtStep(L.Callback):
    def __init__(self, signum: int, step: int):
        self.signum, self.step = signum, step

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs, batch, batch_idx: int) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), self.signum)


if __name__ == "__main__":
    name, step, *arguments = sys.argv[1:]
    # a shell that runs the tests in the background starts its children with SIGINT ignored;
    # this child stands for a command in a terminal, where Ctrl-C raises KeyboardInterrupt
    signal.signal(signal.SIGINT, signal.default_int_handler)
    run.fit = functools.partial(run.fit, callbacks=[SignalAtStep(getattr(signal, name), int(step))])
    sys.exit(main(arguments))
