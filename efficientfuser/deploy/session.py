"""onnxruntime sessions on the CPU: the options every graph of the project runs with."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

CPU_PROVIDERS = ["CPUExecutionProvider"]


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


def cpu_session(model: str | Path | bytes, threads: Optional[int] = None, spin: bool = False, options=None):
    """An onnxruntime session of ``model`` (a graph file, or a serialised graph) on the CPU, with
    :func:`session_options` of ``threads`` and ``spin``, or the caller's own ``options``."""
    import onnxruntime as ort

    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(
        source, options if options is not None else session_options(threads, spin), providers=CPU_PROVIDERS
    )


__all__ = ["CPU_PROVIDERS", "session_options", "cpu_session"]
