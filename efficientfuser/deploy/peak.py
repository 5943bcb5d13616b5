"""The cores' matrix peak, and how much of it a network's call uses.

A call's multiply-adds divided by its time is its rate; against what onnxruntime's MatMul
reaches on a large square product on the same threads, in the same run, it is the share of the
cores the network turns into arithmetic. TCP's ResNet-34 (large convolutions) runs at about the
peak, EfficientFuser's chain of small operators far below it. The latency ratio of the two
is their MAC ratio times the inverse ratio of their shares, so the shares say what a ratio
target asks of the network on a given CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efficientfuser.deploy.session import cpu_session
from efficientfuser.deploy.timing import Runner

PEAK_SIZE = 512  # large enough for the core's peak, small enough for its caches
PEAK_OPSET = 17  # any released opset with MatMul; onnxruntime refuses unreleased ones


def matmul_runner(threads: int, size: int = PEAK_SIZE, seed: int = 0) -> tuple[Runner, np.ndarray, np.ndarray]:
    """A call of one ``size``-cube float32 MatMul in onnxruntime on ``threads`` threads (pool
    threads spinning within the call, as the lanes' head runs), and its two operands."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    x = rng.random((size, size), dtype=np.float32)
    w = rng.random((size, size), dtype=np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["y"])],
        "peak",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [size, size])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [size, size])],
        [numpy_helper.from_array(w, "w")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", PEAK_OPSET)])
    session = cpu_session(model.SerializeToString(), threads, spin=threads > 1)
    return (lambda: session.run(None, {"x": x})[0]), x, w


def gmac_per_s(macs: int, ms: float) -> float:
    return macs / ms / 1e6


@dataclass(frozen=True)
class ComputeShares:
    """Rates (GMAC/s) of a call of ours and of the reference, and the peak on all cores."""

    peak_gmac_s: dict[int, float]  # threads -> the MatMul's rate
    efficientfuser_gmacs: float
    reference_gmacs: float
    efficientfuser_gmac_s: float
    reference_gmac_s: float

    @property
    def cores_peak(self) -> float:
        return self.peak_gmac_s[max(self.peak_gmac_s)]

    def as_dict(self) -> dict[str, object]:
        return {
            "peak_gmac_s": {str(t): round(v, 1) for t, v in sorted(self.peak_gmac_s.items())},
            "efficientfuser_gmacs": round(self.efficientfuser_gmacs, 4),
            "reference_gmacs": round(self.reference_gmacs, 3),
            "efficientfuser_gmac_s": round(self.efficientfuser_gmac_s, 1),
            "reference_gmac_s": round(self.reference_gmac_s, 1),
            "efficientfuser_share_of_peak": round(self.efficientfuser_gmac_s / self.cores_peak, 3),
            "reference_share_of_peak": round(self.reference_gmac_s / self.cores_peak, 3),
            "macs_ratio": round(self.efficientfuser_gmacs / self.reference_gmacs, 4),
        }


def compute_shares(
    peak_ms: dict[int, float], size: int, our_macs: int, our_ms: float, ref_macs: int, ref_ms: float
) -> ComputeShares:
    """``peak_ms``: threads -> the median ms of :func:`matmul_runner` of ``size``."""
    return ComputeShares(
        peak_gmac_s={t: gmac_per_s(size**3, ms) for t, ms in peak_ms.items()},
        efficientfuser_gmacs=our_macs / 1e9,
        reference_gmacs=ref_macs / 1e9,
        efficientfuser_gmac_s=gmac_per_s(our_macs, our_ms),
        reference_gmac_s=gmac_per_s(ref_macs, ref_ms),
    )


__all__ = ["PEAK_SIZE", "matmul_runner", "gmac_per_s", "ComputeShares", "compute_shares"]
