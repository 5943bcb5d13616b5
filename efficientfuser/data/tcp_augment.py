"""TCP's image augmentation (``data.augment: tcp``), in numpy, deterministic from
(seed, epoch, index).

TCP (OpenDriveLab/TCP) trains with ``TCP/augment.py``'s ``hard`` augmenter (from COiLTRAiNE,
the CIL line of work), built by imgaug for every image it reads when ``img_aug`` is on (its
default). It is a ``Sequential`` in random order of eight ``Sometimes(frequency, op)``:

=================  ==========================================================================
op                 what, with the value drawn per image
=================  ==========================================================================
blur               Gaussian blur, sigma ~ U(0, blur)
noise              additive Gaussian noise, std ~ U(0, dropout) in 8-bit levels
coarse_dropout     rectangles set to 0: a fraction p ~ U(0, dropout) of the cells of a grid
                   of U(0.08, 0.2) x the image's height by U(0.08, 0.2) x its width cells
                   (at least 4 a side), scaled up to the image (nearest neighbour)
dropout            pixels set to 0, a fraction p ~ U(0, dropout)
add                + v, v ~ U(-add, add) 8-bit levels
multiply           x v, v ~ U(multiply)
contrast           0.5 + v (x - 0.5), v ~ U(contrast)
grayscale          blend with the grey image (luma 0.299, 0.587, 0.114), alpha ~ U(0, 1)
=================  ==========================================================================

Noise, both dropouts, add, multiply and contrast draw per channel with probability
``per_channel``. Every magnitude follows a schedule in TCP's image count ``reads``: with
``it = reads / 32``, frequency = min(0.05 + it / 2e5, 1), per_channel = min(it / 1e6, 1),
dropout = 0.198667 + (0.03856658 - 0.198667) / (1 + (it / 196416.6) ** 1.863486),
blur = min(0.5 + 0.5 it / 1e5, 1), add = 10 + 10 it / 1e5, multiply = (1 - 0.91 it / 5e5,
1 + 2.5 it / 2e5), contrast = (1 -+ 0.5 it / 5e5). At count 0: each op on 5 % of the images,
noise below one 8-bit level, up to 3.9 % of the pixels dropped, +-10 levels, multiply and
contrast 1.

The count: TCP's dataset counts the images it has read (``_batch_read_number``), but each of
its 8 loader workers counts in its own copy, and the workers are started anew every epoch from
a dataset whose count is 0. As TCP ran, a sample's count was therefore about its place in the
epoch / 8, never more than an epoch / 8: the schedule stays near its start. That is
``data.augment_schedule: epoch`` (the default), with the sample's index for its place (the
order is a random permutation, so the index is spread as the place is) and
``data.augment_workers`` (8) for the divisor. ``run`` counts as the code reads in one process,
epoch x epoch length + index: after ~6 M images every op is on every image (multiply up to
x3.4 then, x10 after ~23 M).

Here, on (3, H, W) float32 images in [0, 1] (TCP's are uint8 0-255: its level-valued
parameters are divided by 255), each op is clipped to [0, 1] as uint8 saturates, but not
rounded to levels. TCP augments its one front image; here both views get the same ops in the
same order with the same drawn values, and each view its own pixel masks and noise, drawn at
its own resolution (``view`` seeds them). The blur is imgaug 0.4.0's (the version TCP's
environment pins) on uint8 images: OpenCV's Gaussian kernel of size max(3.3 sigma, 5) (odd;
5 x 5 for every sigma here), edges mirrored without repeating the edge pixel.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

OPS = ("blur", "noise", "coarse_dropout", "dropout", "add", "multiply", "contrast", "grayscale")
PER_CHANNEL_OPS = ("noise", "coarse_dropout", "dropout", "add", "multiply", "contrast")
COARSE_SIZE = (0.08, 0.2)  # coarse dropout's grid, a fraction of the image's height
# and (drawn apart) of its width
COARSE_MIN_CELLS = 4  # ... and at least this many cells a side
BLUR_MIN_SIGMA = 0.001  # imgaug blurs only above this
BATCH = 32  # TCP's schedule counts in batches of 32 images
LEVEL = 1.0 / 255.0  # one 8-bit level in [0, 1]
LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32).reshape(3, 1, 1)  # grey = LUMA . rgb


@dataclass(frozen=True)
class TcpSchedule:
    """The magnitudes at one point of TCP's schedule."""

    frequency: float  # probability of each op
    per_channel: float  # probability that an op draws one value (mask) a channel
    dropout: float  # largest dropout fraction, and noise std in levels
    blur: float  # largest blur sigma, pixels
    add: float  # largest |add|, levels
    multiply: tuple[float, float]
    contrast: tuple[float, float]


def tcp_schedule(reads: float) -> TcpSchedule:
    """TCP's ``hard(image_iteration)`` magnitudes after ``reads`` images."""
    it = float(reads) / BATCH
    return TcpSchedule(
        frequency=min(0.05 + it / 200000.0, 1.0),
        per_channel=min(it / 1000000.0, 1.0),
        dropout=0.198667 + (0.03856658 - 0.198667) / (1.0 + (it / 196416.6) ** 1.863486),
        blur=min(0.5 + 0.5 * it / 100000.0, 1.0),
        add=10.0 + 10.0 * it / 100000.0,
        multiply=(1.0 - 0.91 * it / 500000.0, 1.0 + 2.5 * it / 200000.0),
        contrast=(1.0 - 0.5 * it / 500000.0, 1.0 + 0.5 * it / 500000.0),
    )


def tcp_reads(epoch: int, index: int, epoch_length: int, schedule: str, workers: int) -> float:
    """TCP's image count for sample ``index`` of ``epoch`` (``data.augment_schedule``)."""
    if schedule == "epoch":
        return index / workers
    if schedule == "run":
        return float(epoch * epoch_length + index)
    raise ValueError(f"data.augment_schedule: must be 'epoch' or 'run', got {schedule!r}")


@dataclass(frozen=True)
class Step:
    """One op as drawn: ``amount`` holds its value, or one a channel when ``per_channel``
    (add, multiply, contrast); ``size`` is coarse dropout's grid, fractions of the height and
    width."""

    op: str
    amount: tuple[float, ...]
    per_channel: bool = False
    size: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class TcpAugment:
    steps: tuple[Step, ...]  # the ops applied, in order (those Sometimes chose)
    seed: tuple[int, ...]  # of the pixel masks and noise, with the view


def draw_tcp(seed: int, epoch: int, index: int, reads: float) -> TcpAugment:
    """The ops of sample ``index`` in ``epoch`` at ``reads`` of TCP's schedule."""
    key = (abs(int(seed)), abs(int(epoch)), abs(int(index)))
    rng = np.random.default_rng([*key, 0x7C9A])
    sch = tcp_schedule(reads)
    steps = []
    for k in rng.permutation(len(OPS)):
        if rng.random() < sch.frequency:
            steps.append(_draw_step(OPS[k], sch, rng))
    return TcpAugment(steps=tuple(steps), seed=key)


def _draw_step(op: str, sch: TcpSchedule, rng: np.random.Generator) -> Step:
    per = op in PER_CHANNEL_OPS and bool(rng.random() < sch.per_channel)
    ranges = {
        "blur": (0.0, sch.blur),
        "noise": (0.0, sch.dropout),
        "coarse_dropout": (0.0, sch.dropout),
        "dropout": (0.0, sch.dropout),
        "add": (-sch.add, sch.add),
        "multiply": sch.multiply,
        "contrast": sch.contrast,
        "grayscale": (0.0, 1.0),
    }
    low, high = ranges[op]
    values = op in ("add", "multiply", "contrast") and per  # one value a channel
    amount = tuple(float(v) for v in rng.uniform(low, high, size=3 if values else 1))
    size = (0.0, 0.0)
    if op == "coarse_dropout":
        size = tuple(float(v) for v in rng.uniform(*COARSE_SIZE, size=2))
    return Step(op=op, amount=amount, per_channel=per, size=size)


def apply_tcp(image: np.ndarray, augment: TcpAugment, view: int) -> np.ndarray:
    """(3, H, W) float32 in [0, 1] -> augmented, the same; ``view`` seeds the pixel draws."""
    rng = np.random.default_rng([*augment.seed, int(view), 0x7C9A])
    x = image
    for step in augment.steps:
        x = np.clip(_APPLY[step.op](x, step, rng), 0.0, 1.0)
    return x.astype(np.float32, copy=False)


# ----------------------------------------------------------------------------------------------
# the ops: (3, H, W) float32, the drawn step, the view's generator


def _channels(x: np.ndarray, step: Step) -> tuple[int, int, int]:
    return (x.shape[0] if step.per_channel else 1, x.shape[1], x.shape[2])


def _values(step: Step) -> np.ndarray:
    return np.asarray(step.amount, dtype=np.float32).reshape(-1, 1, 1)


def gaussian_blur(x: np.ndarray, sigma: float) -> np.ndarray:
    """Per channel, separable: OpenCV's kernel of imgaug's size, max(3.3 sigma, 5) made odd,
    edges mirrored without the edge pixel (OpenCV's BORDER_REFLECT_101, numpy's 'reflect')."""
    if sigma <= BLUR_MIN_SIGMA:
        return x
    size = int(max(3.3 * sigma, 5))
    radius = (size + 1 - size % 2) // 2
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    taps = (taps / taps.sum()).astype(np.float32)
    h, w = x.shape[1:]
    padded = np.pad(x, ((0, 0), (radius, radius), (0, 0)), mode="reflect")
    x = sum(t * padded[:, k : k + h] for k, t in enumerate(taps))
    padded = np.pad(x, ((0, 0), (0, 0), (radius, radius)), mode="reflect")
    return sum(t * padded[:, :, k : k + w] for k, t in enumerate(taps))


def _blur(x: np.ndarray, step: Step, rng: np.random.Generator) -> np.ndarray:
    return gaussian_blur(x, step.amount[0])


def _noise(x: np.ndarray, step: Step, rng: np.random.Generator) -> np.ndarray:
    return x + rng.standard_normal(_channels(x, step), dtype=np.float32) * np.float32(step.amount[0] * LEVEL)


def _dropout(x: np.ndarray, step: Step, rng: np.random.Generator) -> np.ndarray:
    return x * (rng.random(_channels(x, step), dtype=np.float32) >= np.float32(step.amount[0]))


def _coarse_dropout(x: np.ndarray, step: Step, rng: np.random.Generator) -> np.ndarray:
    c, h, w = _channels(x, step)
    small_h = max(int(h * step.size[0]), COARSE_MIN_CELLS)
    small_w = max(int(w * step.size[1]), COARSE_MIN_CELLS)
    keep = rng.random((c, small_h, small_w)) >= step.amount[0]
    rows = np.arange(h) * small_h // h  # nearest-neighbour upscaling of the grid
    cols = np.arange(w) * small_w // w
    return x * keep[:, rows][:, :, cols]


def _add(x: np.ndarray, step: Step, rng: np.random.Generator) -> np.ndarray:
    return x + _values(step) * np.float32(LEVEL)


def _multiply(x: np.ndarray, step: Step, rng: np.random.Generator) -> np.ndarray:
    return x * _values(step)


def _contrast(x: np.ndarray, step: Step, rng: np.random.Generator) -> np.ndarray:
    return np.float32(0.5) + _values(step) * (x - np.float32(0.5))


def _grayscale(x: np.ndarray, step: Step, rng: np.random.Generator) -> np.ndarray:
    alpha = np.float32(step.amount[0])
    grey = (x * LUMA).sum(axis=0, keepdims=True)
    return x * (1 - alpha) + grey * alpha


_APPLY: dict[str, Callable[[np.ndarray, Step, np.random.Generator], np.ndarray]] = {
    "blur": _blur,
    "noise": _noise,
    "coarse_dropout": _coarse_dropout,
    "dropout": _dropout,
    "add": _add,
    "multiply": _multiply,
    "contrast": _contrast,
    "grayscale": _grayscale,
}
