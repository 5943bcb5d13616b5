"""ONNX export: one graph, inputs and outputs named as the model's, the config embedded.

The graph's metadata holds the resolved configuration (``efficientfuser_config``, YAML), so an
exported file describes itself exactly as a checkpoint folder does, and the fingerprints of the
weights and the network it was exported from (deploy/fingerprint.py), so that a checkpoint's
graph is driven only with the weights it came from. The weights are inside the one file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import torch

from efficientfuser.atomic import atomic_path
from efficientfuser.config import Config, load_config
from efficientfuser.deploy.fingerprint import graph_metadata
from efficientfuser.deploy.graph_writer import write_graph
from efficientfuser.interface import INPUT_NAMES, OUTPUT_NAMES
from efficientfuser.model import EfficientFuser, build_model, example_inputs


class _TupleOutputs(torch.nn.Module):
    """The network with positional inputs and a tuple of outputs in OUTPUT_NAMES order."""

    def __init__(self, model: EfficientFuser):
        super().__init__()
        self.model = model

    def forward(self, main, focus, speed, target_point, command):
        out = self.model(main, focus, speed, target_point, command)
        return tuple(out[k] for k in OUTPUT_NAMES)


def export_onnx(
    model: EfficientFuser, cfg: Config, out: str | Path, batch: int = 1, dynamo: bool = True, lean: bool = True
) -> Path:
    """Write ``out`` for a static batch (batch 1 is the fastest for driving). ``dynamo=False``
    takes torch's TorchScript exporter: ~7 s instead of ~50 s for the 128 px demo network, the
    same outputs (tested), for graphs written often (every checkpoint the demo drives).
    ``lean``: export :func:`efficientfuser.deploy.lean.lean_copy` of the network (the same
    outputs in fewer nodes); ``False`` exports the network as built."""
    from efficientfuser.deploy.lean import lean_copy

    out = Path(out)
    metadata = graph_metadata(model, cfg, out)  # of the weights as given, before the lean copy
    model = lean_copy(model) if lean else model.eval()
    inputs = example_inputs(cfg.model, batch=batch)
    with atomic_path(out) as tmp:
        # the wrapper in eval mode too: the TorchScript exporter restores the mode it finds
        write_graph(
            _TupleOutputs(model).eval(),
            tuple(inputs[k] for k in INPUT_NAMES),
            tmp,
            INPUT_NAMES,
            OUTPUT_NAMES,
            dynamo,
            metadata,
        )
    return out


def export_command(
    onnx: Optional[Path] = None,
    config: Optional[str] = None,
    checkpoint: Optional[Path] = None,
    lanes: Optional[Path] = None,
) -> int:
    """Export the network to ONNX from a checkpoint, or untrained from --config.

    --onnx OUT: one graph. --lanes DIR: the two-lane runtime (the views' backbones on one core
    each; the fastest on CPUs)."""
    if checkpoint is not None:
        from efficientfuser.checkpoint import load_checkpoint

        model, cfg = load_checkpoint(checkpoint)
    else:
        cfg = load_config(config or "paper")
        model = build_model(cfg.model, load_pretrained=False)
    if onnx is None and lanes is None:
        from efficientfuser.errors import CommandError

        raise CommandError("give --onnx OUT and/or --lanes DIR")
    if lanes is not None:
        from efficientfuser.deploy.lanes import export_lanes

        print(f"wrote the lane graphs to {export_lanes(model, cfg, lanes)}")
    if onnx is None:
        return 0
    path = export_onnx(model, cfg, onnx)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0
