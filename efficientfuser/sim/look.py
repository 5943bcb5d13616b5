"""``efficientfuser sim render``: what the network sees on one drive, frame by frame."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

from efficientfuser.atomic import write_text
from efficientfuser.config import ConfigError, load_config
from efficientfuser.config.sim_checks import checked_sim_config
from efficientfuser.rig import camera_rig
from efficientfuser.sim.driver_factory import DriverSpec, check_driver, checkpoint_config
from efficientfuser.sim.route_gif import recorded_drive, side_by_side, write_gif, write_png
from efficientfuser.sim.suites import get_suite, route_pool
from efficientfuser.sim.town_commands import write_town_picture
from efficientfuser.sim.towns import get_town


def render_command(
    suite: str = "test-short",
    route: int = 0,
    out: Path = Path("outputs/render"),
    config: str = "sim_demo",
    driver: str = "expert",
    checkpoint: Optional[Path] = None,
    every: int = 1,
    set: Optional[list[str]] = None,
    town: Optional[str] = None,
) -> int:
    """Drive route --route of --suite (with --town T: route --route of that town's data routes,
    and T's overview from above as town.png) and write its camera frames: front/NNNN.png and (with a
    focus camera) focus/NNNN.png every --every steps, drive.gif (front | focus), and
    camera.json (each camera's size, field of view, intrinsics K and mount) under --out.

    The rig and the simulator are --config's (with --set overrides), or the checkpoint's when
    --driver model drives with --checkpoint; --driver expert (default), baseline or tracker."""
    check_driver(driver)
    if driver == "model" and checkpoint is None:
        raise ConfigError("--checkpoint: needed to render the model's drive")
    if every < 1:
        raise ConfigError(f"--every: must be >= 1, got {every}")
    cfg = checkpoint_config(checkpoint) if driver == "model" else load_config(config, set or [])
    routes = list(route_pool("train", get_town(town).name)) if town else get_suite(suite)
    where = f"town {town}" if town else suite
    if not 0 <= route < len(routes):
        raise ConfigError(f"--route: {where} has routes 0..{len(routes) - 1}, got {route}")
    checked_sim_config(cfg)
    result = recorded_drive(DriverSpec(driver, cfg, str(checkpoint) if checkpoint else None), routes[route])
    out = Path(out)
    if town:
        write_town_picture(get_town(town), out / "town.png")
    frames = result.frames[::every]
    for name, k in (("front", 0), ("focus", 1)):
        if frames and frames[0][k] is not None:
            (out / name).mkdir(parents=True, exist_ok=True)
            for i, pair in enumerate(frames):
                write_png(out / name / f"{i * every:04d}.png", pair[k])
    write_gif(out / "drive.gif", [side_by_side(*pair) for pair in frames], duration=0.2 * every)
    rig = camera_rig(cfg)
    cameras = {
        "views": cfg.sim.views,
        "cameras": [c.describe() for c in rig.cameras] if cfg.sim.views == "camera" else [],
    }
    write_text(out / "camera.json", json.dumps(cameras, indent=2) + "\n")
    print(
        f"{routes[route].route_id} ({routes[route].scenario}) driven by {driver}: {len(frames)} frames, "
        f"route completion {result.route_completion:.0f} %, in {out}"
    )
    return 0
