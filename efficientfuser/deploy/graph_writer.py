"""The one call to torch's ONNX exporter: every graph the project writes goes through it.

The graph is written as one self-contained file, its weights inside it. The exporter itself
may put the weights in an external data file named after the file it writes (the dynamo
exporter does): that would tie the graph to a hidden temporary name. So the exporter writes
into a private temporary folder, and the graph is read back from there with its weights and
saved whole to ``path``; the folder goes when the call ends, whether it succeeded or not.
"""

from __future__ import annotations

import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch


def write_graph(
    module: torch.nn.Module,
    args: tuple,
    path: Path,
    input_names: Sequence[str],
    output_names: Sequence[str],
    dynamo: bool = True,
    metadata: Mapping[str, str] | None = None,
) -> None:
    """``module`` traced on ``args`` into the self-contained ONNX file ``path`` (write it to a
    temporary name and move it, as :func:`efficientfuser.atomic.atomic_path` does), with
    ``metadata`` in the graph's metadata. ``dynamo=False`` takes the TorchScript exporter;
    ``optimize`` (a dynamo pass) follows ``dynamo``. The exporters' own warnings (deprecations,
    tracer notes) are silenced: they say nothing about the graph."""
    import onnx

    with tempfile.TemporaryDirectory(prefix="efficientfuser-graph-") as scratch:
        raw = Path(scratch) / "graph.onnx"
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module,
                args,
                str(raw),
                input_names=list(input_names),
                output_names=list(output_names),
                dynamo=dynamo,
                optimize=dynamo,
                verbose=False,
            )
        proto = onnx.load(str(raw), load_external_data=True)
    for key, value in (metadata or {}).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(path), save_as_external_data=False)
