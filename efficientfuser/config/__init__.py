"""Configuration: one small dataclass per concern, YAML in and out.

A recipe (``efficientfuser/recipes``, ``configs/`` in a checkout) names only what differs from
the defaults, or from the base recipe it names (``base: paper``); the resolved
configuration (every field) is written beside each checkpoint as ``config.yaml`` and read back
from there at inference time, so a trained model never depends on today's defaults.

Every section validates itself in ``__post_init__`` and names the offending field with its
dotted path (``model.decoder_depth``), which is also the spelling ``--set`` takes on the CLI.

``validation`` (``ConfigError``, the base section and its checks), ``sections`` (model, data,
train, control, agent), ``sim`` (the embedded simulator), ``demo`` (what ``make demo`` runs),
``recipes`` (found by name, their bases merged in), ``loading`` (``Config``, overrides,
``config.yaml``).
"""

from efficientfuser.config.demo import DemoConfig
from efficientfuser.config.loading import Config, config_from_dict, load_config
from efficientfuser.config.recipes import RECIPES_DIR, recipe_names, recipe_overrides, recipe_summary, resolve_recipe
from efficientfuser.config.sections import (
    BACKENDS,
    BETA_DECODES,
    FUTURE_HEADS,
    IMAGE_STAGES,
    IMAGENET_WINDOW,
    MIXINGS,
    PRECISIONS,
    AgentConfig,
    ControlConfig,
    DataConfig,
    LossConfig,
    ModelConfig,
    TrainConfig,
)
from efficientfuser.config.sim import CameraParams, ExpertParams, LightParams, SimConfig, TrafficParams
from efficientfuser.config.validation import ConfigError, ConfigSection

__all__ = [
    "BACKENDS",
    "BETA_DECODES",
    "FUTURE_HEADS",
    "IMAGENET_WINDOW",
    "IMAGE_STAGES",
    "MIXINGS",
    "PRECISIONS",
    "RECIPES_DIR",
    "AgentConfig",
    "CameraParams",
    "Config",
    "ConfigError",
    "ConfigSection",
    "ControlConfig",
    "DataConfig",
    "DemoConfig",
    "ExpertParams",
    "LightParams",
    "LossConfig",
    "ModelConfig",
    "SimConfig",
    "TrafficParams",
    "TrainConfig",
    "config_from_dict",
    "load_config",
    "recipe_names",
    "recipe_overrides",
    "recipe_summary",
    "resolve_recipe",
]
