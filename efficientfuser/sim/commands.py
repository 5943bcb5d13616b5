"""``efficientfuser collect``, ``interventions`` and ``evaluate`` on the embedded simulator: the
command-line layer over :mod:`efficientfuser.sim.collect_routes` and
:mod:`efficientfuser.sim.evaluation`."""

from __future__ import annotations

import json as jsonlib
import time
from pathlib import Path
from typing import Optional

from efficientfuser.config import Config, ConfigError, load_config
from efficientfuser.sim.collect import describe
from efficientfuser.sim.collect_routes import collect_expert_drives, intervention_block
from efficientfuser.sim.driver_factory import DriverSpec, checkpoint_config
from efficientfuser.sim.evaluation import evaluate
from efficientfuser.sim.report import write_report


def evaluate_command(
    suite: str = "test-short",
    out: Path = Path("outputs/eval/results.json"),
    checkpoint: Optional[Path] = None,
    driver: str = "model",
    workers: int = 1,
    repetitions: int = 1,
    backend: Optional[str] = None,
    report: bool = True,
    json: bool = False,
    limit: int = 0,
    config: str = "sim_demo",
    compare: Optional[list[Path]] = None,
    ray: Optional[str] = None,
) -> int:
    """Drive a route suite (test-short, test-long, val-short, sim-short, sim-long: `sim suites`)
    closed loop and score it like the leaderboard.

    --driver model (needs --checkpoint), expert, baseline (constant throttle, zero steer: it
    drives blind) or tracker (the expert's plan as waypoints through the waypoint tracker of
    --config's control settings: how well the tracker alone drives).
    Writes the results file (leaderboard format) and, with --report, a Markdown report beside
    it with the score table, the infraction chart and a GIF of one route. --limit N drives only
    the suite's first N routes (a quick check; the score is not the suite's).
    --compare A.json B.json drives nothing: it pairs the two results files' drives (route,
    repetition, traffic seed) and prints DS A - DS B with its 95 % interval (--json: as JSON).
    --ray ADDRESS drives the routes as tasks of a Ray cluster instead of --workers processes:
    auto or host:port joins a running one, local starts one here (docs/cluster.md); the
    checkpoint travels to the workers with the tasks, and each record names its node.
    """
    if compare is not None:
        from efficientfuser.eval.paired import compare_files, format_difference

        difference = compare_files(compare)
        print(jsonlib.dumps(difference.to_json(), indent=2) if json else format_difference(difference))
        return 0
    cfg = load_config(config) if driver == "tracker" else None
    summary = evaluate(driver, suite, out, checkpoint, workers, repetitions, backend, cfg=cfg, limit=limit, ray=ray)
    if report:
        # the GIF's driver in the world it was evaluated in (a model on its config's backend)
        world = checkpoint_config(checkpoint) if driver == "model" else cfg or Config()
        gif = DriverSpec(driver, world, str(checkpoint) if checkpoint else None)
        write_report(out.parent, {driver: summary}, suite, gif_driver=gif)
    if json:
        print(
            jsonlib.dumps(
                {k: summary[k] for k in ("driving_score", "route_completion", "infraction_penalty", "routes")}, indent=2
            )
        )
    else:
        print(
            f"{driver} on {suite}: DS {summary['driving_score']:.1f}  RC {summary['route_completion']:.1f}  "
            f"penalty {summary['infraction_penalty']:.3f}  ({summary['routes']} routes, {summary['wall_s']} s)"
        )
    return 0


def collect_command(
    out: Path = Path("outputs/data"),
    episodes: int = 64,
    waiting_episodes: int = 32,
    config: str = "sim_demo",
    noise_fraction: float = 0.5,
    seed: int = 0,
    workers: int = 2,
    set: Optional[list[str]] = None,
    town: Optional[str] = None,
    ray: Optional[str] = None,
) -> int:
    """Collect expert drives in TCP layout (training seeds, disjoint from the suites), in the
    simulator of --config (with --set overrides, e.g. --set sim.trail_s=0), on the training
    towns' routes in turn (--town T: T's only; a test town is refused). Each episode records
    its town and split in its episode.json. --ray ADDRESS drives the routes as tasks of a Ray
    cluster (docs/cluster.md); each episode comes back and is written under --out.

    --waiting-episodes adds drives in dense traffic with a timed challenger at the junction,
    where the expert has to yield. --workers spreads the routes over processes; the data does
    not depend on it (each episode's noise is seeded by --seed and its route)."""
    t0 = time.time()
    cfg = load_config(config, set or [])
    stats = collect_expert_drives(
        "expert", cfg, out, episodes, waiting_episodes, noise_fraction, seed, workers, town=town, ray=ray
    )
    print(
        f"{stats.kept}/{stats.episodes} episodes kept ({stats.crashed} crashed, dropped), "
        f"{stats.frames} frames, {stats.waiting_frames} of them yielding; in {out} "
        f"({time.time() - t0:.1f} s)"
    )
    return 0


def interventions_command(
    *,
    checkpoint: Path,
    out: Path = Path("outputs/data/interventions"),
    episodes: int = 24,
    waiting_episodes: int = 8,
    workers: int = 2,
    backend: Optional[str] = None,
    route_block: int = 0,
    town: Optional[str] = None,
    ray: Optional[str] = None,
) -> int:
    """Collect the expert's takeovers of a model's drives (HG-DAgger) in TCP layout, on the
    training towns' routes (--town T: T's only; a test town is refused).

    The model of --checkpoint drives other training routes than the expert drives, and each
    stretch where the expert had to take over becomes an episode labelled with the expert's
    actions (the simulator's settings come from the checkpoint's config); --backend onnx drives
    it with the checkpoint folder's model.onnx. --route-block K drives the K-th block of
    training routes instead of the first (routes K x --episodes onwards, and K x
    --waiting-episodes onwards of the waiting ones): other traffic, other routes of the
    training towns. --ray ADDRESS drives the routes as tasks of a Ray cluster (auto, host:port,
    or local), the checkpoint sent along and the takeovers written here."""
    if route_block < 0:
        raise ConfigError(f"--route-block: must be >= 0, got {route_block}")
    t0 = time.time()
    stats = intervention_block(checkpoint, out, episodes, waiting_episodes, route_block, workers, backend, town, ray)
    print(f"{describe(stats)}; in {out} ({time.time() - t0:.1f} s)")
    return 0
