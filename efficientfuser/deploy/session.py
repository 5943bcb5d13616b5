"""onnxruntime sessions on the CPU: the options every graph of the project runs with, and the
check that a graph file is one the project could have written (it parses, and it holds its
weights: every export is one self-contained file, so a graph that points at external data,
perhaps outside its folder, is refused rather than followed)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

from efficientfuser.errors import UserError, one_line

CPU_PROVIDERS = ["CPUExecutionProvider"]


class GraphFileError(UserError, RuntimeError):
    """A graph file that does not parse, or that keeps its weights outside itself; names it."""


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

    refusals = _ort_refusals()
    if not isinstance(model, bytes):
        check_graph_file(Path(model))
    source = model if isinstance(model, bytes) else str(model)
    try:
        return ort.InferenceSession(
            source, options if options is not None else session_options(threads, spin), providers=CPU_PROVIDERS
        )
    except refusals as exc:  # e.g. a graph whose operators it cannot run
        raise GraphFileError(
            f"{model if not isinstance(model, bytes) else 'the graph'}: onnxruntime refuses it ({one_line(exc)})"
        ) from None


def _ort_refusals() -> tuple[type[Exception], ...]:
    from onnxruntime.capi import onnxruntime_pybind11_state as state

    names = ("Fail", "InvalidArgument", "InvalidGraph", "InvalidProtobuf", "NotImplemented", "NoSuchFile")
    return tuple(getattr(state, n) for n in names if hasattr(state, n))


def check_graph_file(path: Path) -> None:
    """Refuse ``path`` unless it parses as an ONNX graph whose weights are inside it."""
    import onnx
    from google.protobuf.message import DecodeError

    if not path.is_file():
        raise GraphFileError(f"{path}: no such ONNX file")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except (DecodeError, ValueError, OSError) as exc:
        raise GraphFileError(f"{path}: not a readable ONNX graph ({one_line(exc)}); export it again") from None
    for tensor in proto.graph.initializer:
        if tensor.data_location == onnx.TensorProto.EXTERNAL:
            where = next((e.value for e in tensor.external_data if e.key == "location"), "?")
            raise GraphFileError(
                f"{path}: its weight {tensor.name} lies in an external file ({where}); the project's "
                "exports hold their weights, so a graph that points elsewhere is not followed: export it again"
            )


__all__ = ["CPU_PROVIDERS", "GraphFileError", "check_graph_file", "session_options", "cpu_session"]
