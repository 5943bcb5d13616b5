"""Configuration: one small dataclass per concern, YAML in and out.

A recipe under ``configs/`` names only what differs from the defaults; the resolved
configuration (every field) is written beside each checkpoint as ``config.yaml`` and read back
from there at inference time, so a trained model never depends on today's defaults.

Every section validates itself in ``__post_init__`` and names the offending field with its
dotted path (``model.decoder_depth``), which is also the spelling ``--set`` takes on the CLI.

``section`` (the base and its checks), ``sections`` (model, data, train, control, agent),
``sim`` (the embedded simulator), ``demo`` (what ``make demo`` runs), ``loading`` (``Config``, recipes, overrides, ``config.yaml``).
"""
from efficientfuser.config.demo import DemoConfig
from efficientfuser.config.loading import (RECIPES_DIR, REPO_ROOT, Config, config_from_dict, load_config,
                                           recipe_names, resolve_recipe)
from efficientfuser.config.section import ConfigError, ConfigSection
from efficientfuser.config.sections import (BACKENDS, BETA_DECODES, FUTURE_HEADS, IMAGE_STAGES, IMAGENET_WINDOW,
                                            MIXINGS, PRECISIONS,
                                            AgentConfig, ControlConfig, DataConfig, LossConfig, ModelConfig,
                                            TrainConfig)
from efficientfuser.config.sim import CameraParams, ExpertParams, LightParams, SimConfig, TrafficParams

__all__ = ["BACKENDS", "BETA_DECODES", "FUTURE_HEADS", "MIXINGS", "IMAGE_STAGES", "IMAGENET_WINDOW", "PRECISIONS", "RECIPES_DIR", "REPO_ROOT",
           "AgentConfig", "CameraParams", "Config", "ConfigError", "ConfigSection", "ControlConfig", "DataConfig", "DemoConfig", "ExpertParams", "LightParams", "LossConfig",
           "ModelConfig", "SimConfig", "TrafficParams", "TrainConfig", "config_from_dict", "load_config", "recipe_names",
           "resolve_recipe"]
