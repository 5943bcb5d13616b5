"""``DrivingDataset``: TCP-layout data (route folders or a packed index) as torch samples."""
from __future__ import annotations

from pathlib import Path

import torch
from torch.utils.data import Dataset

from efficientfuser.config import Config

from .augment import draw_jitter
from .errors import NO_SAMPLES, DataError
from .sample import SAMPLE_KEYS, sample_arrays, to_tensors
from .sources import RawSample, describe_empty, open_source, sample_weights, stationary_subsample

__all__ = ["DrivingDataset", "SAMPLE_KEYS"]


class DrivingDataset(Dataset):
    """Samples of ``path`` (a ``packed_data.npy`` or a folder searched for route folders).

    ``__getitem__`` returns a dict of float32 tensors with exactly the keys of
    :data:`SAMPLE_KEYS`. With ``train`` and ``data.augment`` the views get photometric jitter
    drawn from (``train.seed``, epoch, index); call :meth:`set_epoch` before each epoch.
    With ``train`` and ``data.stationary_keep`` < 1, only that fraction of the standing-still
    frames is used (:func:`.sources.stationary_subsample`); evaluation sees every sample.
    With ``train`` and ``data.weights``, :attr:`weights` holds each sample's sampling weight
    (:func:`.sources.sample_weights`; None otherwise), which the training sampler draws by.
    """

    def __init__(self, path: str | Path, cfg: Config, train: bool) -> None:
        self.path = Path(path)
        self.cfg = cfg
        self.train = bool(train)
        self.augment = self.train and cfg.data.augment
        self.seed = cfg.train.seed
        self.epoch = 0
        self.source = open_source(self.path, cfg)
        keep = cfg.data.stationary_keep
        if len(self.source) == 0:
            raise DataError(self.path, None, f"no samples ({describe_empty(self.source, cfg)})",
                            kind=NO_SAMPLES)
        self.indices = (stationary_subsample(self.source, keep) if self.train and keep < 1.0
                        else range(len(self.source)))
        self.weights = sample_weights(self.source, self.indices, cfg.data.weights) if self.train else None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.indices)

    def raw(self, index: int) -> RawSample:
        return self.source.raw(self.indices[self._check_index(index)])

    def describe(self, index: int) -> str:
        return self.source.describe(self.indices[self._check_index(index)])

    def _check_index(self, index: int) -> int:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"sample index {index} out of range: {self.path} has {n} samples")
        return index % n

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        index = self._check_index(int(index))
        jitter = draw_jitter(self.seed, self.epoch, index) if self.augment else None
        return to_tensors(sample_arrays(self.source.raw(self.indices[index]), self.cfg, jitter))
