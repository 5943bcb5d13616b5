"""onnxruntime inference of an exported graph, with the same call as the torch network."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from efficientfuser.config import Config, config_from_dict
from efficientfuser.config.yaml_io import parse_yaml
from efficientfuser.deploy.fingerprint import check_graph
from efficientfuser.deploy.lane_runtime import LaneRuntime
from efficientfuser.deploy.session import cpu_session, session_options
from efficientfuser.interface import CONFIG_METADATA_KEY, INPUT_NAMES, OUTPUT_NAMES


def node_counts(path: str | Path) -> dict[str, int]:
    """Nodes in the graph file, and in the graph onnxruntime runs after its optimisations (the
    number that sets the per-node cost of a call)."""
    import tempfile

    import onnx

    with tempfile.TemporaryDirectory() as tmp:
        so = session_options(1)
        so.optimized_model_filepath = str(Path(tmp) / "optimized.onnx")
        so.log_severity_level = 3  # the "hardware-specific graph" warning
        cpu_session(path, options=so)
        optimized = len(onnx.load(so.optimized_model_filepath).graph.node)
    return {"file": len(onnx.load(str(path)).graph.node), "onnxruntime": optimized}


class OnnxModel:
    """Call with a dict of numpy arrays named like the network's inputs (batched); returns a
    dict of numpy outputs named like the torch network's."""

    def __init__(self, path: str | Path, threads: Optional[int] = None):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"{self.path}: no such ONNX file")
        self.session = cpu_session(self.path, threads)
        meta = self.session.get_modelmeta().custom_metadata_map
        self.metadata: dict[str, str] = dict(meta)
        self.config: Optional[Config] = (
            config_from_dict(parse_yaml(meta[CONFIG_METADATA_KEY], f"{self.path}: metadata {CONFIG_METADATA_KEY}"))
            if CONFIG_METADATA_KEY in meta
            else None
        )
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


def open_onnx(
    path: str | Path, threads: Optional[int] = None, weights: Optional[Path] = None, cfg: Optional[Config] = None
):
    """An exported model: a single graph (.onnx file, on ``threads`` cores, default all) or a
    two-lane folder (deploy/lanes.py, which takes two cores by design). With a checkpoint's
    ``weights`` file and its ``cfg``, the graph must have been exported from them (else
    GraphError, deploy/fingerprint.py)."""
    path = Path(path)
    model = LaneRuntime(path) if path.is_dir() else OnnxModel(path, threads)
    if weights is not None:
        check_graph(model.metadata, path, Path(weights), cfg, "--lanes" if path.is_dir() else "--onnx")
    return model
