"""Time the augmentation of one training sample: ``data.augment`` jitter against tcp.

    .venv/bin/python benchmarks/augment_cost.py [--samples 400] [--sizes 128 256]

For each size S, a pair of (3, S, S) float32 views in [0, 1] (main and focus, as the dataset
hands them over) is augmented for ``--samples`` sample indices: the draw from (seed, epoch,
index) and its application to both views, as ``DrivingDataset.__getitem__`` does. ``tcp`` is
timed at the default schedule (``augment_schedule: epoch``, 8 workers: near the start of
TCP's schedule, each op on ~5 % of the images) and at full strength (every op on every image).
Prints the mean microseconds per sample of each and the ratio to the jitter's, on one thread.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from efficientfuser.config import DataConfig  # noqa: E402
from efficientfuser.data.augment import FOCUS_VIEW, MAIN_VIEW, apply_augmentation, draw_augmentation  # noqa: E402


def per_sample_us(mode: str, data: DataConfig, views: tuple[np.ndarray, np.ndarray], samples: int, epoch: int) -> float:
    start = time.perf_counter()
    for index in range(samples):
        augment = draw_augmentation(mode, data, 0, epoch, index, samples)
        apply_augmentation(views[0], augment, MAIN_VIEW)
        apply_augmentation(views[1], augment, FOCUS_VIEW)
    return (time.perf_counter() - start) / samples * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=400)
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    for size in args.sizes:
        views = tuple(rng.uniform(0, 1, size=(3, size, size)).astype(np.float32) for _ in range(2))
        runs = {
            "jitter": per_sample_us("jitter", DataConfig(augment="jitter"), views, args.samples, 0),
            "tcp (as TCP ran)": per_sample_us("tcp", DataConfig(augment="tcp"), views, args.samples, 0),
            "tcp (full strength)": per_sample_us(
                "tcp", DataConfig(augment="tcp", augment_schedule="run"), views, args.samples, 10**6
            ),
        }
        for name, us in runs.items():
            print(f"{size}x{size} pair  {name:<20} {us:9.1f} us/sample  {us / runs['jitter']:5.2f}x jitter")


if __name__ == "__main__":
    main()
