"""The one call to torch's ONNX exporter: every graph the project writes goes through it."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import torch


def write_graph(
    module: torch.nn.Module,
    args: tuple,
    path: Path,
    input_names: Sequence[str],
    output_names: Sequence[str],
    dynamo: bool = True,
) -> None:
    """``module`` traced on ``args`` into the ONNX file ``path`` (write it to a temporary name
    and move it, as :func:`efficientfuser.atomic.atomic_path` does). ``dynamo=False`` takes the
    TorchScript exporter; ``optimize`` (a dynamo pass) follows ``dynamo``. The exporters' own
    warnings (deprecations, tracer notes) are silenced: they say nothing about the graph."""
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            str(path),
            input_names=list(input_names),
            output_names=list(output_names),
            dynamo=dynamo,
            optimize=dynamo,
            verbose=False,
        )
