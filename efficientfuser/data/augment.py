"""Augmentation of training images, deterministic from (seed, epoch, index).

``data.augment`` picks it: ``"none"``; ``"jitter"`` (the default), this project's colour
jitter: brightness, contrast and saturation factors drawn uniformly from [1 - s, 1 + s] (s 0.2
each), applied in that order to both views with the same factors; or ``"tcp"``, the pipeline
TCP trains with (:mod:`.tcp_augment`: blur, noise, dropout, brightness and contrast changes,
grayscale, each with a probability). Images are (3, H, W) float32 in [0, 1], and stay so. No
geometric augmentation: it would break the labels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import numpy as np

from efficientfuser.config.sections import DataConfig

from .tcp_augment import LUMA, TcpAugment, apply_tcp, draw_tcp, tcp_reads

BRIGHTNESS = 0.2
CONTRAST = 0.2
SATURATION = 0.2
MAIN_VIEW, FOCUS_VIEW = 0, 1


@dataclass(frozen=True)
class Jitter:
    brightness: float
    contrast: float
    saturation: float


Augmentation = Union[Jitter, TcpAugment]


def draw_jitter(seed: int, epoch: int, index: int) -> Jitter:
    """The jitter of sample ``index`` in ``epoch``: the same on every process and every resume."""
    rng = np.random.default_rng([abs(int(seed)), abs(int(epoch)), abs(int(index)), 0x5EED])
    b, c, s = rng.uniform(-1.0, 1.0, size=3)
    return Jitter(
        brightness=1.0 + BRIGHTNESS * float(b),
        contrast=1.0 + CONTRAST * float(c),
        saturation=1.0 + SATURATION * float(s),
    )


def apply_jitter(image: np.ndarray, jitter: Jitter) -> np.ndarray:
    """(3, H, W) float32 in [0, 1] -> jittered (3, H, W) float32 in [0, 1]."""
    x = image * np.float32(jitter.brightness)
    grey = (x * LUMA).sum(axis=0, keepdims=True)  # (1, H, W)
    x = (x - grey.mean()) * np.float32(jitter.contrast) + grey.mean()
    grey = (x * LUMA).sum(axis=0, keepdims=True)
    x = grey + (x - grey) * np.float32(jitter.saturation)
    return np.clip(x, 0.0, 1.0).astype(np.float32, copy=False)


def draw_augmentation(
    mode: str, data: DataConfig, seed: int, epoch: int, index: int, epoch_length: int
) -> Optional[Augmentation]:
    """The augmentation of sample ``index`` of ``epoch`` (an epoch of ``epoch_length`` samples)
    under ``mode`` (``data.augment``); None for ``"none"``."""
    if mode == "none":
        return None
    if mode == "jitter":
        return draw_jitter(seed, epoch, index)
    if mode == "tcp":
        reads = tcp_reads(epoch, index, epoch_length, data.augment_schedule, data.augment_workers)
        return draw_tcp(seed, epoch, index, reads)
    raise ValueError(f"data.augment: must be one of {list(DataConfig.augments)}, got {mode!r}")


def apply_augmentation(image: np.ndarray, augment: Augmentation, view: int) -> np.ndarray:
    """``augment`` on one view (:data:`MAIN_VIEW` or :data:`FOCUS_VIEW`): the jitter's factors
    are the same on both; TCP's ops and their values too, their pixel masks drawn per view."""
    if isinstance(augment, Jitter):
        return apply_jitter(image, augment)
    return apply_tcp(image, augment, view)
