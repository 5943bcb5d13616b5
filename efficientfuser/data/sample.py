"""One :class:`RawSample` -> the dict of tensors the model and the losses take.

Inputs go through :func:`.features.model_inputs` (the path the driving policy uses too); the
targets are converted into the ego frame here, at the loader, and nowhere else.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from efficientfuser.config import Config

from .augment import FOCUS_VIEW, MAIN_VIEW, Augmentation, apply_augmentation
from .errors import MISSING_FILE, DataError
from .features import INPUT_KEYS, global_to_ego, model_inputs
from .images import read_rgb
from .sources import RawSample
from .tcp import ONLY_AP_BRAKE_BETA, Supervision

TARGET_KEYS = (
    "waypoints",  # (num_waypoints, 2) ego metres (x forward, y left)
    "speed_target",  # (1,) speed / data.speed_scale
    "action",  # (3,) throttle, steer, brake
    "action_alpha",  # (2,) Beta alpha of [acc, steer]
    "action_beta",  # (2,) Beta beta of [acc, steer]
    "has_dist",  # () 1 when the Beta targets exist
    "only_ap_brake",  # () 1: acc target is Beta(0.8, 5.5) (already applied to alpha/beta)
    "feature",  # (feature_dim,) expert latent, zeros when missing
    "has_feature",  # ()
    "value",  # () expert value, 0 when missing
    "has_value",  # ()
    "future_action",  # (F, 3)
    "future_alpha",  # (F, 2)
    "future_beta",  # (F, 2)
    "future_has_dist",  # (F,)
    "future_feature",  # (F, feature_dim)
    "future_has_feature",  # (F,)
    "future_only_ap_brake",  # (F,)
)
SAMPLE_KEYS: tuple[str, ...] = INPUT_KEYS + TARGET_KEYS


def supervision_arrays(sup: Supervision, feature_dim: int) -> dict[str, np.ndarray]:
    """Fixed-shape float32 arrays of one frame's labels, with presence flags."""
    has_dist = sup.alpha is not None and sup.beta is not None
    alpha = sup.alpha.copy() if has_dist else np.ones(2, np.float32)
    beta = sup.beta.copy() if has_dist else np.ones(2, np.float32)
    if has_dist and sup.only_ap_brake:
        alpha[0], beta[0] = ONLY_AP_BRAKE_BETA
    has_feature = sup.feature is not None
    return {
        "action": sup.action.astype(np.float32),
        "alpha": alpha.astype(np.float32),
        "beta": beta.astype(np.float32),
        "has_dist": np.float32(has_dist),
        "only_ap_brake": np.float32(sup.only_ap_brake),
        "feature": sup.feature.astype(np.float32) if has_feature else np.zeros(feature_dim, np.float32),
        "has_feature": np.float32(has_feature),
        "value": np.float32(0.0 if sup.value is None else sup.value),
        "has_value": np.float32(sup.value is not None),
    }


def _future_arrays(sups: list[Supervision], feature_dim: int) -> dict[str, np.ndarray]:
    rows = [supervision_arrays(s, feature_dim) for s in sups]

    def stack(key: str, shape: tuple[int, ...]) -> np.ndarray:
        if not rows:
            return np.zeros((0,) + shape, np.float32)
        return np.stack([r[key] for r in rows]).astype(np.float32)

    return {
        "future_action": stack("action", (3,)),
        "future_alpha": stack("alpha", (2,)),
        "future_beta": stack("beta", (2,)),
        "future_has_dist": stack("has_dist", ()),
        "future_feature": stack("feature", (feature_dim,)),
        "future_has_feature": stack("has_feature", ()),
        "future_only_ap_brake": stack("only_ap_brake", ()),
    }


def sample_arrays(raw: RawSample, cfg: Config, augment: Optional[Augmentation] = None) -> dict[str, np.ndarray]:
    """Read the images of ``raw`` and build every entry of :data:`SAMPLE_KEYS` as numpy; with
    ``augment`` (:mod:`.augment`), the views augmented."""
    front = read_rgb(raw.image, cfg.data.recorded_hw, field="rgb")
    focus = None  # without a focus camera the focus view is cut from the front image
    if cfg.agent.focus_camera:  # as the driving policy reads it: the same switch for both
        if raw.focus_image is None:
            raise DataError(
                raw.image,
                "rgb_focus",
                "agent.focus_camera is true but the route records no rgb_focus/ image for this frame",
                kind=MISSING_FILE,
            )
        focus = read_rgb(raw.focus_image, None, field="rgb_focus")
    ego = raw.ego
    ego_xy = np.array([ego.north, ego.east])
    target = global_to_ego(np.array([ego.target_north, ego.target_east]), ego_xy, ego.theta)
    out = model_inputs(front, ego.speed, target, ego.command, cfg, focus)
    if augment is not None:
        out["main"] = apply_augmentation(out["main"], augment, MAIN_VIEW)
        out["focus"] = apply_augmentation(out["focus"], augment, FOCUS_VIEW)
    dim = cfg.model.feature_dim
    sup = supervision_arrays(raw.supervision, dim)
    out.update(
        {
            "waypoints": global_to_ego(raw.future_xy, ego_xy, ego.theta).astype(np.float32),
            "speed_target": out["speed"].copy(),
            "action": sup["action"],
            "action_alpha": sup["alpha"],
            "action_beta": sup["beta"],
            "has_dist": sup["has_dist"],
            "only_ap_brake": sup["only_ap_brake"],
            "feature": sup["feature"],
            "has_feature": sup["has_feature"],
            "value": sup["value"],
            "has_value": sup["has_value"],
        }
    )
    out.update(_future_arrays(raw.future_supervision, dim))
    return out


def to_tensors(arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.asarray(arrays[k], dtype=np.float32)) for k in SAMPLE_KEYS}
