"""``DrivingDataset``: TCP-layout data (route folders or a packed index, one root or several)
as torch samples."""

from __future__ import annotations

import torch
from torch.utils.data import Dataset

from efficientfuser.config import Config

from .augment import draw_augmentation
from .errors import NO_SAMPLES, DataError
from .roots import DataSpec, data_roots, describe_roots
from .sample import SAMPLE_KEYS, sample_arrays, to_tensors
from .sources import RawSample, combine, describe_empty, open_source, sample_weights, stationary_subsample

__all__ = ["DrivingDataset", "SAMPLE_KEYS"]


class DrivingDataset(Dataset):
    """Samples of ``path``: a ``packed_data.npy`` or a folder searched for route folders, or
    several of them and list files of them (:mod:`.roots`), their samples one after the other.

    ``__getitem__`` returns a dict of float32 tensors with exactly the keys of
    :data:`SAMPLE_KEYS`. With ``train``, ``data.augment`` ("jitter" or "tcp") augments the
    views, drawn from (``train.seed``, epoch, index); call :meth:`set_epoch` before each epoch.
    With ``train`` and ``data.stationary_keep`` < 1, only that fraction of the standing-still
    frames is used (:func:`.sources.stationary_subsample`); evaluation sees every sample.
    With ``train`` and ``data.weights``, :attr:`weights` holds each sample's sampling weight
    (:func:`.sources.sample_weights`; None otherwise), which the training sampler draws by.
    A root without a single sample is refused by name, one of several too.
    """

    def __init__(self, path: DataSpec, cfg: Config, train: bool) -> None:
        self.roots = data_roots(path)
        self.path = self.roots[0]  # the first root; :attr:`roots` holds all
        self.cfg = cfg
        self.train = bool(train)
        self.augment = cfg.data.augment if self.train else "none"
        self.seed = cfg.train.seed
        self.epoch = 0
        sources = [open_source(root, cfg) for root in self.roots]
        for root, source in zip(self.roots, sources):
            if len(source) == 0:
                raise DataError(root, None, f"no samples ({describe_empty(source, cfg)})", kind=NO_SAMPLES)
        self.source = combine(sources)
        keep = cfg.data.stationary_keep
        self.indices = stationary_subsample(self.source, keep) if self.train and keep < 1.0 else range(len(self.source))
        self.weights = sample_weights(self.source, self.indices, cfg.data.weights) if self.train else None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.indices)

    def raw(self, index: int) -> RawSample:
        return self.source.raw(self.indices[self._check_index(index)])

    def describe(self, index: int) -> str:
        return self.source.describe(self.indices[self._check_index(index)])

    def route_name(self, index: int) -> str:
        """The route folder of sample ``index``, relative to its root (unique across roots)."""
        return self.source.route_name(self.indices[self._check_index(index)])

    def _check_index(self, index: int) -> int:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"sample index {index} out of range: {describe_roots(self.roots)} has {n} samples")
        return index % n

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        index = self._check_index(int(index))
        augment = draw_augmentation(self.augment, self.cfg.data, self.seed, self.epoch, index, len(self))
        return to_tensors(sample_arrays(self.source.raw(self.indices[index]), self.cfg, augment))
