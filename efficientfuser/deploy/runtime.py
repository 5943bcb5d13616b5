"""onnxruntime inference of an exported graph, with the same call as the torch network."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import numpy as np
import yaml

from efficientfuser.config import Config, config_from_dict
from efficientfuser.interface import CONFIG_METADATA_KEY, INPUT_NAMES, OUTPUT_NAMES


def session_options(threads: Optional[int] = None, spin: bool = False):
    """``spin``: pool threads spin between the operators of a run (a wake-up costs more than a
    small matrix product) and stop the moment the run returns. Without it they sleep: idle
    threads spinning after a run steal the cores from whatever runs next (another lane, the
    simulator, a second model)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = threads or os.cpu_count() or 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    if spin:
        so.add_session_config_entry("session.force_spinning_stop", "1")
    return so


def node_counts(path: str | Path) -> dict[str, int]:
    """Nodes in the graph file, and in the graph onnxruntime runs after its optimisations (the
    number that sets the per-node cost of a call)."""
    import tempfile

    import onnx
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        so = session_options(1)
        so.optimized_model_filepath = str(Path(tmp) / "optimized.onnx")
        so.log_severity_level = 3                  # the "hardware-specific graph" warning
        ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        optimized = len(onnx.load(so.optimized_model_filepath).graph.node)
    return {"file": len(onnx.load(str(path)).graph.node), "onnxruntime": optimized}


class OnnxModel:
    """Call with a dict of numpy arrays named like the network's inputs (batched); returns a
    dict of numpy outputs named like the torch network's."""

    def __init__(self, path: str | Path, threads: Optional[int] = None):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no such ONNX file")
        self.session = ort.InferenceSession(str(self.path), session_options(threads),
                                            providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.config: Optional[Config] = (config_from_dict(yaml.safe_load(meta[CONFIG_METADATA_KEY]))
                                         if CONFIG_METADATA_KEY in meta else None)
        self.batch = self.session.get_inputs()[0].shape[0]
        # the graph's inputs: the exporter drops one the network does not read (the focus view
        # of a model without one), and the caller's value for it is left out
        graph_inputs = {i.name for i in self.session.get_inputs()}
        self.inputs = [name for name in INPUT_NAMES if name in graph_inputs]

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        feeds = {}
        for name in self.inputs:
            value = np.asarray(inputs[name], dtype=np.float32)
            if value.shape[0] != self.batch:
                raise ValueError(f"{name}: this graph takes batch {self.batch}, got shape {value.shape}")
            feeds[name] = value
        return dict(zip(OUTPUT_NAMES, self.session.run(list(OUTPUT_NAMES), feeds)))


def open_onnx(path: str | Path, threads: Optional[int] = None):
    """An exported model: a single graph (.onnx file, on ``threads`` cores, default all) or a
    two-lane folder (deploy/lanes.py, which takes two cores by design)."""
    path = Path(path)
    if path.is_dir():
        from efficientfuser.deploy.lanes import LaneRuntime

        return LaneRuntime(path)
    return OnnxModel(path, threads)
