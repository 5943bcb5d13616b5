"""``CheckedLoader``: a DataLoader whose bad samples fail as the :class:`DataError` they raised.

A DataLoader worker process that raises hands the main process only the exception's type and
its formatted traceback, and torch rebuilds a ``RuntimeError`` from them when the type cannot be
made from one string: a corrupt image read by a worker would end training with a traceback
instead of the one line naming the file. Here the dataset is wrapped so that a worker returns a
:class:`DataError` as a value; the loader's iterator raises that same error (file, field,
kind) in the main process, whatever the number of workers.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from torch.utils.data import DataLoader, Dataset
from torch.utils.data._utils.collate import default_collate

from .errors import DataError


class _Fault:
    """A sample (or batch) that failed; carries its error across the worker boundary."""

    def __init__(self, error: DataError):
        self.error = error


class _Guarded(Dataset):
    def __init__(self, dataset: Dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Any:
        try:
            return self.dataset[index]
        except DataError as exc:
            return _Fault(exc)


def _collate(items: list[Any]) -> Any:
    for item in items:
        if isinstance(item, _Fault):
            return item
    return default_collate(items)


class CheckedLoader(DataLoader):
    """``DataLoader(dataset, **options)`` (any options but ``collate_fn``) raising a sample's
    :class:`DataError` itself, from a worker process too."""

    def __init__(self, dataset: Dataset, **options: Any):
        super().__init__(_Guarded(dataset), collate_fn=_collate, **options)

    def __iter__(self) -> Iterator[Any]:
        for batch in super().__iter__():
            if isinstance(batch, _Fault):
                raise batch.error
            yield batch
