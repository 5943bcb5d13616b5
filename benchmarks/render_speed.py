"""Time the simulator's pictures per step: the recipe's cameras against the top-down views.

    .venv/bin/python benchmarks/render_speed.py [--config sim_demo] [--routes 4] [--steps 80]

The expert drives the first ``--routes`` signalised routes of sim-short (traffic and lights in
view) for up to ``--steps`` steps each; at every step both the recipe's rig (``sim.views:
camera``) and the top-down views of ``sim_bev`` (the reference, in the same run) are drawn for
the same scene and timed, on one thread. Prints the median and 90th percentile milliseconds per
step of each and their ratio.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from efficientfuser.config import load_config  # noqa: E402
from efficientfuser.rig import camera_rig  # noqa: E402
from efficientfuser.sim.drivers import Expert  # noqa: E402
from efficientfuser.sim.suites import get_suite  # noqa: E402
from efficientfuser.sim.world import SimWorld  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="sim_demo")
    ap.add_argument("--routes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=80)
    args = ap.parse_args()
    cfg, bev = load_config(args.config), load_config("sim_bev")
    camera_world = SimWorld(cfg.sim, cfg.agent, camera_rig(cfg))
    topdown_world = SimWorld(bev.sim, bev.agent)
    times = {"camera": [], "topdown": []}
    routes = [r for r in get_suite("sim-short") if r.map_name == "signal"][: args.routes]
    for route in routes:
        obs = camera_world.reset(route)
        topdown_world.reset(route)
        expert = Expert(cfg.sim)
        camera_world.draw_views = topdown_world.draw_views = False
        for _ in range(args.steps):
            if camera_world.done:
                break
            control = expert.step(obs)
            obs = camera_world.step(control)
            topdown_world.step(control)
            for name, world in (("camera", camera_world), ("topdown", topdown_world)):
                t0 = time.perf_counter()
                world.views()
                times[name].append(time.perf_counter() - t0)
    camera_world.close()
    topdown_world.close()
    rig = camera_rig(cfg)
    sizes = " + ".join(f"{c.id} {c.width}x{c.height} FOV {c.fov:g}" for c in rig.cameras)
    print(f"{len(times['camera'])} steps over {len(routes)} routes; {args.config}: {sizes}")
    for name, ts in times.items():
        ms = np.array(ts) * 1e3
        print(f"{name:8s} median {np.median(ms):6.2f} ms   p90 {np.percentile(ms, 90):6.2f} ms")
    print(f"camera / topdown (medians): {np.median(times['camera']) / np.median(times['topdown']):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
