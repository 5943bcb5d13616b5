"""Reading tensor files safely and loading them strictly (shared by checkpoints and backbones)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Optional

from efficientfuser.errors import UserError

if TYPE_CHECKING:  # torch is imported where tensors are read: the ONNX path runs without it
    import torch


class WeightsError(UserError, RuntimeError):
    """A weights file that cannot be read, or does not fit the network; names the file."""


def read_state_dict(path: str | Path, error: type[Exception] = WeightsError) -> dict[str, torch.Tensor]:
    """Tensors from .safetensors or a torch file read with ``weights_only=True`` (a pickle of
    anything else is refused). A Lightning checkpoint gives its ``state_dict`` without the
    ``model.`` prefix."""
    path = Path(path)
    if not path.exists():
        raise error(f"{path}: no such weights file")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except (SafetensorError, OSError, ValueError) as exc:  # truncated, or not safetensors
            raise error(f"{path}: not a readable safetensors file ({exc})") from None
    import torch

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # refused by weights_only, or corrupt
        raise error(f"{path}: cannot be read with weights_only=True ({exc})") from exc
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = {k.removeprefix("model."): v for k, v in state["state_dict"].items()}
    elif isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise error(f"{path}: expected a mapping of parameter names to tensors")
    return state


def state_mismatch(own: dict[str, torch.Tensor], state: dict[str, torch.Tensor]) -> Optional[str]:
    """None when ``state`` has exactly the names and shapes of ``own``; else the missing,
    unexpected and mismatched keys (the first 10 of each)."""
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    mismatched = sorted(
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in set(own) & set(state)
        if state[k].shape != own[k].shape
    )
    if not (missing or unexpected or mismatched):
        return None
    return f"missing keys: {missing[:10]}; unexpected keys: {unexpected[:10]}; mismatched shapes: {mismatched[:10]}"


def first_non_finite(state: dict[str, torch.Tensor]) -> Optional[str]:
    """The name of the first floating-point tensor of ``state`` (in its order) that holds a NaN
    or an infinity, or None."""
    import torch

    for name, tensor in state.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            return name
    return None


def load_strict(
    module: torch.nn.Module, state: dict[str, torch.Tensor], source: str | Path, error: type[Exception] = WeightsError
) -> None:
    """``module.load_state_dict(state, strict=True)``, failing with every missing, unexpected
    and mismatched key named (the first 10 of each), or with the first tensor that holds a NaN
    or an infinity (weights that cannot drive)."""
    problem = state_mismatch(module.state_dict(), state)
    if problem is not None:
        raise error(f"{source}: weights do not fit the network; {problem}")
    bad = first_non_finite(state)
    if bad is not None:
        raise error(f"{source}: tensor {bad} holds non-finite values (NaN or inf)")
    module.load_state_dict(state, strict=True)
