"""A synthetic dataset in the TCP layout, written through :class:`EpisodeWriter`.

Each route drives a smooth arc at 2 Hz (positions consistent with the compass heading), with
camera-sized images of a sky/road scene that changes from frame to frame, Beta targets,
256-d features and a varying command. Used by ``data throughput`` and by tests.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from efficientfuser.config import Config

from .writer import EpisodeWriter

DT = 0.5  # seconds between saved frames (TCP: every 10th tick at 20 Hz)


def synthetic_image(hw: tuple[int, int], t: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8: sky gradient, grey road, a moving box and mild noise."""
    h, w = hw
    rows = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
    cols = np.linspace(-1.0, 1.0, w, dtype=np.float32)[None, :]
    horizon = 0.45
    sky = rows < horizon
    road = (~sky) & (np.abs(cols) < 0.15 + (rows - horizon) * 1.2)
    img = np.empty((h, w, 3), np.float32)
    img[..., 0] = np.where(sky, 120 + 80 * rows, 70.0)
    img[..., 1] = np.where(sky, 160 + 60 * rows, 110.0)
    img[..., 2] = np.where(sky, 230.0, 60.0)
    img[road] = (95.0, 95.0, 100.0)
    cx = int((0.5 + 0.3 * math.sin(t)) * w)
    cy = int((horizon + 0.15) * h)
    half = max(2, w // 30)
    img[max(0, cy - half) : cy + half, max(0, cx - half) : cx + half] = (200.0, 30.0, 30.0)
    img += rng.normal(0.0, 4.0, size=(h, w, 1)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def synthetic_route(writer: EpisodeWriter, frames: int, cfg: Config, rng: np.random.Generator) -> None:
    north, east = rng.uniform(-100, 100, size=2)
    theta = float(rng.uniform(-math.pi, math.pi))
    speed = float(rng.uniform(2.0, 8.0))
    yaw_rate = float(rng.uniform(-0.1, 0.1))  # rad/s
    dim = cfg.model.feature_dim
    for k in range(frames):
        target = (north + 20 * math.cos(theta + 0.2), east + 20 * math.sin(theta + 0.2))
        command = (-1, 1, 2, 3, 4, 5, 6)[k % 7]
        meas = {
            "x": north,
            "y": east,
            "theta": theta,
            "speed": speed,
            "x_target": target[0],
            "y_target": target[1],
            "target_command": command,
            "command": command,
            "should_brake": 0,
        }
        steer = float(np.clip(yaw_rate * 3, -1, 1))
        sup = {
            "action": np.array([0.5, steer, 0.0], np.float32),
            "action_mu": rng.uniform(0.5, 5.0, size=2).astype(np.float32),
            "action_sigma": rng.uniform(0.5, 5.0, size=2).astype(np.float32),
            "features": rng.normal(size=dim).astype(np.float32),
            "only_ap_brake": bool(k % 5 == 0),
            "value": float(rng.normal()),
        }
        writer.add(synthetic_image(cfg.data.camera_size, 0.3 * k, rng), meas, sup)
        north += speed * DT * math.cos(theta)
        east += speed * DT * math.sin(theta)
        theta += yaw_rate * DT


def make_synthetic_dataset(root: Path, routes: int, frames: int, cfg: Config, seed: int = 0) -> list[Path]:
    """Write ``routes`` routes of ``frames`` frames under ``root``; returns the route folders."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    out = []
    for r in range(routes):
        with EpisodeWriter(root, f"route_{r:03d}") as writer:
            synthetic_route(writer, frames, cfg, rng)
        out.append(writer.final)
    return out
