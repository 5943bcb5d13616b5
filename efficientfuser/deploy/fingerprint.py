"""What ties an exported graph to the checkpoint it was exported from.

The export writes, into the graph's metadata beside the config, two fingerprints: one of the
weights (sha256 over every tensor's name, dtype, shape and bytes, in name order, so a file's
own tensor order does not count) and one of the network's config section (``model``: what the
graph's arithmetic depends on; the control and agent sections may change after the export).
A checkpoint's graph is opened only when both equal the checkpoint's own: a graph exported
from other weights, or from another network, is refused with one line naming it.

Reading a fingerprint needs no torch: a ``.safetensors`` file is hashed from its bytes.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from efficientfuser import safe_json
from efficientfuser.checkpoint import CONFIG_FILE
from efficientfuser.config import Config
from efficientfuser.errors import UserError
from efficientfuser.interface import CONFIG_METADATA_KEY

if TYPE_CHECKING:
    import torch

WEIGHTS_KEY = "efficientfuser_weights_sha256"
NETWORK_KEY = "efficientfuser_network_sha256"


class GraphError(UserError, RuntimeError):
    """A graph that does not belong to the checkpoint it is opened with, or weights that cannot
    be exported; names the file."""


def safetensors_fingerprint(blob: bytes, source: str | Path) -> str:
    """The weights' fingerprint of a safetensors file's content ``blob`` (``source`` names it in
    the error for one that cannot be read)."""
    view = memoryview(blob)
    try:
        size = int.from_bytes(view[:8], "little")
        header = safe_json.loads(bytes(view[8 : 8 + size]).decode(), str(source))
        data = view[8 + size :]
        entries = sorted((k, v) for k, v in header.items() if k != "__metadata__")
        digest = hashlib.sha256()
        for name, entry in entries:
            first, last = entry["data_offsets"]
            digest.update(json.dumps([name, entry["dtype"], entry["shape"]]).encode())
            digest.update(data[first:last])
    except (ValueError, TypeError, KeyError, AttributeError) as exc:
        raise GraphError(f"{source}: not a readable safetensors file ({exc})") from None
    return digest.hexdigest()


def state_fingerprint(state: Mapping[str, torch.Tensor]) -> str:
    """The weights' fingerprint of a state dict, as its checkpoint file would give it."""
    from safetensors.torch import save

    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    return safetensors_fingerprint(save(tensors), "the network's weights")


# eq. 4's k, which calibrate-mixing writes into the checkpoint's config after the graph is
# exported: the policy applies the config's k to the graph's predicted losses itself
CALIBRATED_FIELDS = ("k_c", "k_w")


def network_fingerprint(cfg: Config) -> str:
    """The fingerprint of the network's config section (less :data:`CALIBRATED_FIELDS`)."""
    section = {k: v for k, v in cfg.to_dict()["model"].items() if k not in CALIBRATED_FIELDS}
    text = json.dumps(section, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def weights_fingerprint(weights: Path) -> str:
    """The weights' fingerprint of a checkpoint's weights file."""
    if weights.suffix == ".safetensors":
        return safetensors_fingerprint(weights.read_bytes(), weights)
    from efficientfuser.weights import read_state_dict

    return state_fingerprint(read_state_dict(weights, GraphError))


def graph_metadata(model: torch.nn.Module, cfg: Config, out: str | Path) -> dict[str, str]:
    """The metadata an exported graph ``out`` carries: the config and both fingerprints. Weights
    that hold a NaN or an infinity are refused (they cannot drive)."""
    from efficientfuser.weights import first_non_finite

    state = model.state_dict()
    bad = first_non_finite(state)
    if bad is not None:
        raise GraphError(f"{out}: the network's tensor {bad} holds non-finite values (NaN or inf); not exported")
    return {
        CONFIG_METADATA_KEY: yaml.safe_dump(cfg.to_dict(), sort_keys=False),
        WEIGHTS_KEY: state_fingerprint(state),
        NETWORK_KEY: network_fingerprint(cfg),
    }


def check_graph(meta: Mapping[str, str], graph: Path, weights: Path, cfg: Config, again: str) -> None:
    """Refuse ``graph`` (its metadata ``meta``) unless it was exported from the checkpoint of
    ``weights`` and ``cfg``; ``again``: the export flag that writes it anew (--onnx or --lanes)."""
    fix = f"export it again: efficientfuser export --checkpoint {weights.parent} {again} {graph}"
    if WEIGHTS_KEY not in meta or NETWORK_KEY not in meta:
        raise GraphError(f"{graph}: carries no fingerprint of the weights it was exported from; {fix}")
    if meta[NETWORK_KEY] != network_fingerprint(cfg):
        raise GraphError(f"{graph}: exported from another network than {weights.parent / CONFIG_FILE}'s; {fix}")
    if meta[WEIGHTS_KEY] != weights_fingerprint(weights):
        raise GraphError(f"{graph}: exported from other weights than {weights}; {fix}")


__all__ = [
    "WEIGHTS_KEY",
    "NETWORK_KEY",
    "GraphError",
    "safetensors_fingerprint",
    "state_fingerprint",
    "network_fingerprint",
    "weights_fingerprint",
    "graph_metadata",
    "check_graph",
]
