"""Kill -9 a training at random moments, resume it, and compare with an uninterrupted run.

    .venv/bin/python benchmarks/kill_resume.py [--tries 10] [--seed 0] [--every-steps 0]

One uninterrupted ``efficientfuser train`` (the ``cpu_tiny`` recipe on small synthetic data,
4 epochs of 8 steps) gives the reference weights and the run's duration T. Each try then starts
the same command, sends SIGKILL at a moment drawn uniformly over [0, T] (the start-up included),
and runs ``--resume <out>/checkpoints/last.ckpt`` (or the plain command again when the kill came
before the first resume point) until the run ends; its final ``last/`` weights must equal the
reference's (atol 1e-6). ``--every-steps N`` adds resume points every N steps within epochs
(``train.checkpoint_every_steps``). One line a try, a summary; exit status 1 if any try differs.
"""

from __future__ import annotations

import argparse
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch
from safetensors.torch import load_file

from efficientfuser.config import load_config
from efficientfuser.data.synthetic import make_synthetic_dataset

SETTINGS = [
    "model.main_size=[64, 64]",
    "model.focus_size=[64, 64]",
    "model.decoder_depth=1",
    "data.camera_size=[64, 144]",
    "train.num_workers=0",
    "train.batch_size=4",
    "train.epochs=4",
    "train.ema_decay=0.5",
]
STEPS_PER_EPOCH = 8  # 4 routes x (12 - 4) samples / batch 4


def train(data: Path, out: Path, settings: list[str], resume: bool = False) -> subprocess.Popen:
    args = [
        sys.executable,
        "-m",
        "efficientfuser.cli",
        "train",
        "--config",
        "cpu_tiny",
        "--data",
        str(data),
        "--accelerator",
        "cpu",
        "--out",
        str(out),
        "--set",
        *settings,
    ]
    if resume:
        args += ["--resume", str(out / "checkpoints" / "last.ckpt")]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def finish(proc: subprocess.Popen) -> None:
    _, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"training failed ({proc.returncode}):\n{err.decode()[-3000:]}")


def largest_difference(a: Path, b: Path) -> float:
    x, y = load_file(str(a / "last" / "model.safetensors")), load_file(str(b / "last" / "model.safetensors"))
    assert x.keys() == y.keys()
    return max(float((x[k].double() - y[k].double()).abs().max()) if x[k].numel() else 0.0 for k in x)


def point_of(out: Path) -> str:
    point = out / "checkpoints" / "last.ckpt"
    if not point.exists():
        return "none"
    step = int(torch.load(point, map_location="cpu", weights_only=True)["global_step"])
    epoch, batch = divmod(step, STEPS_PER_EPOCH)
    return f"step {step} ({f'end of epoch {epoch - 1}' if batch == 0 else f'epoch {epoch}, batch {batch}'})"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tries", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every-steps", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/kill_resume"))
    args = parser.parse_args()
    settings = SETTINGS + [f"train.checkpoint_every_steps={args.every_steps}"]
    shutil.rmtree(args.out, ignore_errors=True)
    data = args.out / "data"
    make_synthetic_dataset(data, routes=4, frames=12, cfg=load_config("cpu_tiny", settings), seed=1)
    start = time.monotonic()
    finish(train(data, args.out / "reference", settings))
    duration = time.monotonic() - start
    print(f"uninterrupted run: {duration:.1f} s; kills drawn uniformly over it (seed {args.seed})")
    rng = random.Random(args.seed)
    worst, failed = 0.0, 0
    for k in range(args.tries):
        out = args.out / f"try_{k}"
        delay = rng.uniform(0.0, duration)
        proc = train(data, out, settings)
        time.sleep(delay)
        ended = proc.poll() is not None
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        point = point_of(out)
        finish(train(data, out, settings, resume=point != "none"))
        diff = largest_difference(args.out / "reference", out)
        worst = max(worst, diff)
        failed += diff > 1e-6
        print(
            f"try {k}: killed at {delay:5.1f} s{' (had ended)' if ended else ''}; resumed from {point}; "
            f"largest weight difference {diff:.2e} {'ok' if diff <= 1e-6 else 'DIFFERS'}"
        )
    print(f"{args.tries - failed}/{args.tries} tries equal to the uninterrupted run (largest difference {worst:.2e})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
