"""Checkpoints: ``model.safetensors`` with ``config.yaml`` beside it.

The configuration is read back from the checkpoint's folder, never rebuilt from defaults, and
the weights load strictly: a checkpoint that does not fit the network it describes fails with
the missing, unexpected and mismatched keys named.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from efficientfuser.atomic import write_bytes
from efficientfuser.config import Config, load_config
from efficientfuser.weights import WeightsError, load_strict, read_state_dict

if TYPE_CHECKING:  # the network (torch) is imported by the functions that build or save one
    from efficientfuser.model import EfficientFuser

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.yaml"


class CheckpointError(WeightsError):
    pass


def save_checkpoint(directory: str | Path, model: EfficientFuser, cfg: Config) -> Path:
    """Write ``model.safetensors`` and ``config.yaml`` into ``directory``, each atomically:
    a kill at any moment leaves the folder's previous checkpoint or the new one (the config is
    written first; within one run it is the same for every checkpoint)."""
    from safetensors.torch import save

    directory = Path(directory)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    cfg.save(directory / CONFIG_FILE)
    write_bytes(directory / WEIGHTS_FILE, save(state))
    return directory


def resolve_checkpoint(path: str | Path) -> tuple[Path, Path]:
    """(weights file, config file) for a checkpoint folder or a weights file in one."""
    path = Path(path)
    weights = path / WEIGHTS_FILE if path.is_dir() else path
    if not weights.exists():
        raise CheckpointError(f"{weights}: no such checkpoint file")
    config = weights.parent / CONFIG_FILE
    if not config.exists():
        raise CheckpointError(f"{config}: missing; a checkpoint needs the config.yaml it was trained with beside it")
    return weights, config


def load_weights(model: EfficientFuser, path: str | Path) -> Path:
    """Load a checkpoint's weights into ``model`` strictly (every missing, unexpected or
    mismatched key named); returns the weights file."""
    weights, _ = resolve_checkpoint(path)
    load_strict(model, read_state_dict(weights, CheckpointError), weights, CheckpointError)
    return weights


def load_checkpoint(path: str | Path, cfg: Config | None = None) -> tuple[EfficientFuser, Config]:
    """The network and the configuration it was trained with (``cfg``: that configuration,
    already read from the checkpoint's ``config.yaml``), in eval mode."""
    cfg = cfg or load_config(resolve_checkpoint(path)[1])
    from efficientfuser.model import build_model

    model = build_model(cfg.model, load_pretrained=False)
    load_weights(model, path)
    return model.eval(), cfg
