"""The one path from sensor readings to model inputs, shared by the dataset and the policy.

Inputs are raw: an (H, W, 3) uint8 RGB front camera image (``data.camera_size``), optionally a
second, narrow camera for the focus view, the speed in m/s, the target point already in the ego
frame (x forward, y left, metres; use :func:`global_to_ego`) and a CARLA RoadOption value.
Outputs are un-normalised float32 arrays in [0, 1] (the network applies ImageNet mean/std).
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from efficientfuser.config import Config
from efficientfuser.road_option import LANEFOLLOW, NAMES, VOID

from .images import centre_crop, cover, resize

# TCP's one-hot order of the commands: RoadOption value - 1, VOID taken as LANEFOLLOW
VALID_COMMANDS = tuple(NAMES)
COMMAND_NAMES = tuple(NAMES[v] for v in sorted(NAMES) if v != VOID)
INPUT_KEYS = ("main", "focus", "speed", "target_point", "command")


def _check_rgb(rgb: np.ndarray, field: str, expected_hw: Optional[tuple[int, int]]) -> None:
    if not isinstance(rgb, np.ndarray):
        raise ValueError(f"{field}: must be a numpy array, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise ValueError(f"{field}: must be uint8, got {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{field}: must be (H, W, 3) RGB, got shape {tuple(rgb.shape)}")
    if expected_hw is not None and tuple(rgb.shape[:2]) != tuple(expected_hw):
        raise ValueError(
            f"{field}: must be {expected_hw[0]}x{expected_hw[1]} (data.recorded_size, else data.camera_size), "
            f"got {rgb.shape[0]}x{rgb.shape[1]}"
        )


def _to_chw(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1]."""
    return np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0)


def main_crop(front_rgb: np.ndarray, cfg: Config) -> np.ndarray:
    """(H, W, 3) camera -> (Hm, Wm, 3) centre crop of model.main_size (upscaled first if smaller)."""
    size = cfg.model.main_size
    return centre_crop(cover(front_rgb, size), size)


def focus_from_main(main_rgb: np.ndarray, cfg: Config) -> np.ndarray:
    """(Hm, Wm, 3) main crop -> (Hf, Wf, 3): centre crop of fraction data.focus_crop, resized."""
    hm, wm = main_rgb.shape[:2]
    f = cfg.data.focus_crop
    crop_hw = (max(1, int(round(hm * f))), max(1, int(round(wm * f))))
    return resize(centre_crop(main_rgb, crop_hw), cfg.model.focus_size)


def views_from_images(
    front_rgb: np.ndarray, cfg: Config, focus_rgb: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Main (3, Hm, Wm) and focus (3, Hf, Wf) float32 views in [0, 1].

    The focus view comes from ``focus_rgb`` (a second camera, resized to model.focus_size)
    when given, else from the centre of the main view.
    """
    _check_rgb(front_rgb, "front_rgb", cfg.data.recorded_hw)
    main = main_crop(resize(front_rgb, cfg.data.camera_size), cfg)  # (Hm, Wm, 3) uint8
    if focus_rgb is None:
        focus = focus_from_main(main, cfg)  # (Hf, Wf, 3) uint8
    else:
        _check_rgb(focus_rgb, "focus_rgb", None)
        focus = resize(focus_rgb, cfg.model.focus_size)
    return _to_chw(main), _to_chw(focus)


def global_to_ego(points_xy: np.ndarray, ego_xy: np.ndarray, theta: float) -> np.ndarray:
    """Global (north, east) metres (..., 2) -> ego (forward, left) metres (..., 2).

    ``theta`` is the compass heading, radians clockwise from north:
    forward = cos(theta) dx + sin(theta) dy, left = sin(theta) dx - cos(theta) dy,
    with (dx, dy) = point - ego in (north, east).
    """
    points = np.asarray(points_xy, dtype=np.float64)
    ego = np.asarray(ego_xy, dtype=np.float64)
    if points.shape[-1:] != (2,):
        raise ValueError(f"points_xy: last axis must be 2 (north, east), got shape {points.shape}")
    if ego.shape != (2,):
        raise ValueError(f"ego_xy: must be (2,) (north, east), got shape {ego.shape}")
    if not math.isfinite(float(theta)):
        raise ValueError(f"theta: must be finite, got {theta}")
    d = points - ego  # (..., 2)
    c, s = math.cos(theta), math.sin(theta)
    forward = c * d[..., 0] + s * d[..., 1]
    left = s * d[..., 0] - c * d[..., 1]
    return np.stack([forward, left], axis=-1)


def command_index(command: int) -> int:
    """CARLA RoadOption value -> TCP index 0..5 (VOID -> LANEFOLLOW)."""
    value = int(command)
    if value != command or value not in VALID_COMMANDS:
        raise ValueError(f"command: must be a RoadOption value in {list(VALID_COMMANDS)}, got {command!r}")
    if value == VOID:
        value = LANEFOLLOW
    return value - 1


def command_one_hot(command: int) -> np.ndarray:
    """(6,) float32 one-hot in TCP order LEFT, RIGHT, STRAIGHT, LANEFOLLOW, CHANGELANELEFT/RIGHT."""
    out = np.zeros(6, dtype=np.float32)
    out[command_index(command)] = 1.0
    return out


def _finite(value: np.ndarray | float, field: str) -> None:
    if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
        raise ValueError(f"{field}: must be finite, got {value}")


def model_inputs(
    front_rgb: np.ndarray,
    speed: float,
    target_point_ego: np.ndarray,
    command: int,
    cfg: Config,
    focus_rgb: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """One unbatched model input: main (3,Hm,Wm), focus (3,Hf,Wf), speed (1,) = speed /
    data.speed_scale, target_point (2,) ego metres, command (6,) one-hot; all float32."""
    _finite(speed, "speed")
    target = np.asarray(target_point_ego, dtype=np.float64)
    if target.shape != (2,):
        raise ValueError(f"target_point_ego: must be (2,) (forward, left), got shape {target.shape}")
    _finite(target, "target_point_ego")
    try:
        _finite(command, "command")
    except (TypeError, ValueError) as exc:
        if "must be finite" in str(exc):
            raise
        raise ValueError(f"command: must be a number, got {command!r}") from exc
    main, focus = views_from_images(front_rgb, cfg, focus_rgb)
    return {
        "main": main,
        "focus": focus,
        "speed": np.array([float(speed) / cfg.data.speed_scale], dtype=np.float32),
        "target_point": target.astype(np.float32),
        "command": command_one_hot(command),
    }
