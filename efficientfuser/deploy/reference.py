"""The reference of the benchmarks: TCP's perception network, timm's ``resnet34`` on a 3x256x900
image (21.8 M of TCP's 25.8 M parameters and 17.05 of its 17.06 GMACs)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from efficientfuser.atomic import atomic_path
from efficientfuser.deploy.graph_writer import write_graph

REFERENCE_SIZE = (256, 900)  # TCP's front camera (H, W)
REFERENCE_NAME = "resnet34 (TCP)"


def reference_model() -> torch.nn.Module:
    """TCP's perception backbone, untrained (timing needs no weights)."""
    import timm

    return timm.create_model("resnet34", pretrained=False).eval()


@dataclass(frozen=True)
class Reference:
    """The network timed beside ours: its name in the tables, its input image (H, W), and how to
    build it (by default TCP's; a test of the tables gives a small one)."""

    name: str = REFERENCE_NAME
    size: tuple[int, int] = REFERENCE_SIZE
    build: Callable[[], torch.nn.Module] = reference_model


def export_reference(
    ref: torch.nn.Module, out: Path, batch: int = 1, dynamo: bool = True, size: tuple[int, int] = REFERENCE_SIZE
) -> Path:
    """``ref`` as an ONNX graph of a ``batch`` x 3 x ``size`` input named ``image``."""
    image = torch.rand(batch, 3, *size)
    with atomic_path(out) as tmp:
        write_graph(ref, (image,), tmp, ["image"], ["out"], dynamo)
    return out


__all__ = ["REFERENCE_SIZE", "REFERENCE_NAME", "reference_model", "Reference", "export_reference"]
