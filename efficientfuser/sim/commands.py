"""``efficientfuser collect`` and ``efficientfuser evaluate`` on the embedded simulator.

Evaluation spreads the routes over worker processes (each with its own simulator and policy);
every route is seeded on its own, so the results do not depend on the number of workers. The
results file is in the CARLA leaderboard's format and is scored by the same code.
"""
from __future__ import annotations

import json as jsonlib
import multiprocessing as mp
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from tqdm import tqdm

from efficientfuser.config import AgentConfig, Config, ConfigError, SimConfig, load_config
from efficientfuser.rig import Rig, camera_rig
from efficientfuser.sim.suites import Route, get_suite, training_routes

DRIVERS = ("model", "expert", "blind", "tracker")
INTERVENTION_SEED0 = 60_000    # training-route seeds of the interventions (expert data: 50k, 90k)


def sim_config_of(cfg: Config) -> SimConfig:
    """The simulator settings of ``cfg`` (its ``sim`` section), checked against the rest: top-down
    views must have the camera's size (``data.camera_size``; the cameras are the rig's), and
    the waypoint interval must be the step of the collected frames."""
    sim = cfg.sim
    if sim.views == "topdown" and tuple(sim.main_size) != tuple(cfg.data.camera_size):
        raise ConfigError(f"sim.main_size {list(sim.main_size)} must equal data.camera_size "
                          f"{list(cfg.data.camera_size)}: the sim's main view is the camera")
    # The collector saves every control step, so the waypoints (every data.waypoint_stride-th
    # saved frame) are stride steps apart; the tracker turns their spacing into a desired speed
    # with this interval.
    stride = cfg.data.waypoint_stride
    if abs(cfg.control.waypoint_dt - stride * sim.dt) > 1e-9:
        raise ConfigError(f"control.waypoint_dt {cfg.control.waypoint_dt} must equal data.waypoint_stride "
                          f"{stride} x the sim's step 1 / sim.policy_frequency = {stride * sim.dt:g} s: "
                          "the collected waypoints are that far apart")
    return sim


def check_model(checkpoint: str | Path, backend: Optional[str]) -> None:
    """Load the checkpoint's policy once here, so that a refused file (truncated weights, a
    foreign network, a missing ONNX graph) is one named error before any folder is made or any
    worker starts (a worker that fails to start is restarted by the pool, endlessly)."""
    from efficientfuser.control.policy import DrivingPolicy

    DrivingPolicy.from_checkpoint(checkpoint, backend=backend)


def checkpoint_config(checkpoint: str | Path) -> Config:
    """The configuration saved with a checkpoint (its ``config.yaml``), its simulator settings
    checked (:func:`sim_config_of`)."""
    from efficientfuser.checkpoint import resolve_checkpoint

    cfg = load_config(resolve_checkpoint(checkpoint)[1])
    sim_config_of(cfg)
    return cfg


def repeated(routes: list[Route], repetitions: int) -> list[Route]:
    """Each route ``repetitions`` times with its traffic reseeded (rep 0 is the suite's seed)."""
    out = []
    for rep in range(repetitions):
        for r in routes:
            out.append(r if rep == 0 else r.with_(route_id=f"{r.route_id}_rep{rep}", seed=r.seed + 7919 * rep,
                                                   index=r.index + rep * len(routes)))
    return out


# -- evaluation workers ---------------------------------------------------------------------
@dataclass
class EvalJob:
    """What an evaluation worker needs to drive its routes (picklable: workers are spawned)."""

    driver: str
    checkpoint: Optional[str]
    sim: SimConfig
    backend: Optional[str]
    config: Optional[str] = None      # the recipe whose control settings the "tracker" driver uses
    agent: AgentConfig = field(default_factory=AgentConfig)   # the route planner's distances
    rig: Optional[Rig] = None         # the cameras (sim.views "camera")


_worker_state: dict = {}


def make_driver(job: EvalJob):
    from efficientfuser.sim.drivers import BlindDriver, Expert

    if job.driver == "model":
        from efficientfuser.agents.sim_agent import SimAgent

        return SimAgent.from_checkpoint(job.checkpoint, backend=job.backend, threads=1)
    if job.driver == "expert":
        return Expert(job.sim)
    if job.driver == "tracker":
        from efficientfuser.sim.drivers import PlanTracker

        cfg = load_config(job.config)
        return PlanTracker(job.sim, cfg.control, cfg.model.num_waypoints)
    return BlindDriver()


def _init_worker(job: EvalJob) -> None:
    """A worker runs on one core (``threads=1`` for a model); torch is imported only for a model
    driven in torch, so the ONNX, expert and baseline workers start seconds faster."""
    from efficientfuser.sim.world import SimWorld

    _worker_state["driver"] = make_driver(job)
    _worker_state["world"] = SimWorld(job.sim, job.agent, job.rig)


def _run_route(route: Route) -> dict:
    from efficientfuser.sim.world import run_episode

    result = run_episode(route, _worker_state["driver"], world=_worker_state["world"])
    return result.to_record()


def _map_routes(fn, routes: list[Route], init, job, workers: int, desc: str, progress: bool,
                ordered: bool = True):
    """``fn(route)`` for each route, on ``workers`` spawned processes (each set up by
    ``init(job)``) or here; yields the results, in route order when ``ordered``."""
    bar = tqdm(total=len(routes), desc=desc, disable=not progress)
    try:
        if workers <= 1 or len(routes) <= 1:
            init(job)
            for route in routes:
                yield fn(route)
                bar.update()
            return
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(routes)), initializer=init, initargs=(job,)) as pool:
            for result in (pool.imap if ordered else pool.imap_unordered)(fn, routes):
                yield result
                bar.update()
    finally:
        bar.close()


def evaluate_routes(job: EvalJob, routes: list[Route], workers: int = 1, progress: bool = True) -> list[dict]:
    """Leaderboard records of ``routes`` in route order, driven on ``workers`` processes."""
    return list(_map_routes(_run_route, routes, _init_worker, job, workers, f"evaluate {job.driver}",
                            progress))


def evaluate(driver: str, suite: str, out: Path, checkpoint: Optional[Path] = None, workers: int = 1,
             repetitions: int = 1, backend: Optional[str] = None, cfg: Optional[Config] = None,
             progress: bool = True, limit: int = 0, config: str = "sim_demo") -> dict:
    """Drive ``suite`` (its first ``limit`` routes when > 0) with ``driver``; writes ``out``
    (leaderboard results) and returns the summary of :func:`efficientfuser.eval.scoring.summarize`.
    The simulator and the route planner are the checkpoint's (``model``), ``config``'s
    (``tracker``), else ``cfg``'s (default: the defaults)."""
    from efficientfuser.eval.records import write_results
    from efficientfuser.eval.scoring import summarize

    if driver not in DRIVERS:
        raise ConfigError(f"--driver: must be one of {', '.join(DRIVERS)}, got {driver!r}")
    if driver == "model":
        if checkpoint is None:
            raise ConfigError("--checkpoint: needed to evaluate the model")
        cfg = checkpoint_config(checkpoint)
        check_model(checkpoint, backend)
    if driver == "tracker":
        cfg = load_config(config)
    cfg = cfg or Config()
    sim = sim_config_of(cfg) if driver in ("model", "tracker") else cfg.sim
    if limit < 0:
        raise ConfigError(f"--limit: must be >= 0 (0 = the whole suite), got {limit}")
    routes = repeated(get_suite(suite)[:limit or None], repetitions)
    job = EvalJob(driver, str(checkpoint) if checkpoint else None, sim, backend, config, cfg.agent,
                  camera_rig(cfg))
    t0 = time.time()
    records = evaluate_routes(job, routes, workers, progress)
    write_results(out, records, total_routes=len(routes))
    summary = summarize(records)
    summary["wall_s"] = round(time.time() - t0, 1)
    return summary


def evaluate_command(suite: str = "sim-short", out: Path = Path("outputs/eval/results.json"),
                     checkpoint: Optional[Path] = None, driver: str = "model", workers: int = 1,
                     repetitions: int = 1, backend: Optional[str] = None, report: bool = True,
                     json: bool = False, limit: int = 0, config: str = "sim_demo") -> int:
    """Drive a route suite (sim-short, sim-long) closed loop and score it like the leaderboard.

    --driver model (needs --checkpoint), expert, blind (constant throttle, zero steer) or
    tracker (the expert's plan as waypoints through the waypoint tracker of --config's
    control settings: how well the tracker alone drives).
    Writes the results file (leaderboard format) and, with --report, a Markdown report beside
    it with the score table, the infraction chart and a GIF of one route. --limit N drives only
    the suite's first N routes (a quick check; the score is not the suite's).
    """
    summary = evaluate(driver, suite, out, checkpoint, workers, repetitions, backend, limit=limit,
                       config=config)
    if report:
        from efficientfuser.sim.report import write_report

        write_report(out.parent, {driver: summary}, suite,
                     gif_driver=(driver, str(checkpoint) if checkpoint else None))
    if json:
        print(jsonlib.dumps({k: summary[k] for k in ("driving_score", "route_completion",
                                                     "infraction_penalty", "routes")}, indent=2))
    else:
        print(f"{driver} on {suite}: DS {summary['driving_score']:.1f}  RC {summary['route_completion']:.1f}  "
              f"penalty {summary['infraction_penalty']:.3f}  ({summary['routes']} routes, {summary['wall_s']} s)")
    return 0


# -- collection -----------------------------------------------------------------------------
def episode_seed(seed: int, route: Route) -> int:
    """The noise seed of ``route``'s episode: a function of (``seed``, the route) only, so the
    collected data does not depend on how the routes are split over workers."""
    import zlib

    import numpy as np

    return int(np.random.SeedSequence([int(seed), int(route.seed), zlib.crc32(route.route_id.encode())])
               .generate_state(1)[0])


@dataclass
class CollectJob:
    """What a collection worker needs to drive its routes (picklable: workers are spawned)."""

    out: str
    sim: SimConfig
    noise_fraction: float
    seed: int
    checkpoint: Optional[str] = None     # set: the model drives, the expert takes over
    backend: Optional[str] = None        # the model's ("torch" / "onnx"; default: its config's)
    run_on: int = 0                      # expert episodes: steps recorded past the route's end
    agent: AgentConfig = field(default_factory=AgentConfig)   # the route planner's distances
    rig: Optional[Rig] = None            # the cameras (sim.views "camera")


_collect_job: dict = {}


def _init_collector(job: CollectJob) -> None:
    _collect_job["job"] = job
    if job.checkpoint is not None:
        from efficientfuser.agents.sim_agent import SimAgent

        _collect_job["agent"] = SimAgent.from_checkpoint(job.checkpoint, backend=job.backend, threads=1)


def _collect_route(route: Route) -> dict:
    """One route's expert episode (on a worker): its CollectStats as a dict."""
    from dataclasses import asdict

    from efficientfuser.sim.collect import collect

    job: CollectJob = _collect_job["job"]
    stats = collect([route], Path(job.out), job.sim, noise_fraction=job.noise_fraction,
                    seed=episode_seed(job.seed, route), run_on=job.run_on, agent_cfg=job.agent,
                    rig=job.rig)
    return asdict(stats)


def _intervene_route(route: Route):
    """One route driven by the model with the expert's takeovers (on a worker)."""
    from efficientfuser.data.sources import needed_future
    from efficientfuser.sim.collect import collect_interventions

    job: CollectJob = _collect_job["job"]
    agent = _collect_job["agent"]
    return collect_interventions([route], Path(job.out), agent, job.sim, agent_cfg=job.agent,
                                 min_frames=needed_future(agent.policy.cfg) + 1, rig=job.rig)


def collect_routes(routes: list[Route], out: Path, cfg: Config, noise_fraction: float = 0.5,
                   seed: int = 0, workers: int = 2, progress: bool = True, run_on: int = 0):
    """Expert episodes of ``routes`` (in ``cfg``'s simulator, with its route planner) written
    under ``out`` by ``workers`` processes; the summed
    :class:`~efficientfuser.sim.collect.CollectStats`. Each episode's noise is seeded by
    :func:`episode_seed`, so the data is the same for any number of workers. ``run_on``: see
    :func:`~efficientfuser.sim.collect.collect`."""
    from efficientfuser.sim.collect import CollectStats

    job = CollectJob(str(out), sim_config_of(cfg), float(noise_fraction), int(seed), run_on=int(run_on),
                      agent=cfg.agent, rig=camera_rig(cfg))
    total = CollectStats()
    Path(out).mkdir(parents=True, exist_ok=True)
    for d in _map_routes(_collect_route, routes, _init_collector, job, workers, "collect", progress,
                         ordered=False):
        for k, v in d.items():
            setattr(total, k, getattr(total, k) + v)
    return total


def intervention_routes(routes: list[Route], out: Path, checkpoint: Path, workers: int = 2,
                        progress: bool = True, backend: Optional[str] = None):
    """The model of ``checkpoint`` drives ``routes`` and the expert's takeovers are written under
    ``out`` (:func:`efficientfuser.sim.collect.collect_interventions`); the summed InterventionStats. Every
    route is seeded on its own, so the data does not depend on ``workers``."""
    from efficientfuser.sim.collect import InterventionStats

    cfg = checkpoint_config(checkpoint)
    job = CollectJob(str(out), cfg.sim, 0.0, 0, str(checkpoint), backend, agent=cfg.agent, rig=camera_rig(cfg))
    check_model(checkpoint, backend)
    total = InterventionStats()
    Path(out).mkdir(parents=True, exist_ok=True)
    for stats in _map_routes(_intervene_route, routes, _init_collector, job, workers, "interventions",
                             progress, ordered=False):
        total.add(stats)
    return total


def collect_command(out: Path = Path("outputs/data"), episodes: int = 64, waiting_episodes: int = 32,
                    config: str = "sim_demo", noise_fraction: float = 0.5, seed: int = 0,
                    workers: int = 2, set: Optional[list[str]] = None) -> int:
    """Collect expert drives in TCP layout (training seeds, disjoint from the suites), in the
    simulator of --config (with --set overrides, e.g. --set sim.trail_s=0).

    --waiting-episodes adds drives in dense traffic with a timed challenger at the junction,
    where the expert has to yield. --workers spreads the routes over processes; the data does
    not depend on it (each episode's noise is seeded by --seed and its route)."""
    from efficientfuser.data.sources import needed_future

    t0 = time.time()
    cfg = load_config(config, set or [])
    routes = training_routes(episodes) + training_routes(waiting_episodes, seed0=90_000, waiting=True)
    # past the route's end, the frames the last samples' waypoints need (the route's last 1.6 s
    # were never samples, and a network trained without them stopped short of the end)
    stats = collect_routes(routes, out, cfg, noise_fraction, seed, workers, run_on=needed_future(cfg))
    print(f"{stats.kept}/{stats.episodes} episodes kept ({stats.crashed} crashed, dropped), "
          f"{stats.frames} frames, {stats.waiting_frames} of them yielding; in {out} "
          f"({time.time() - t0:.1f} s)")
    return 0


def interventions_command(*, checkpoint: Path, out: Path = Path("outputs/data/interventions"),
                          episodes: int = 24, waiting_episodes: int = 8, workers: int = 2,
                          backend: Optional[str] = None, route_block: int = 0) -> int:
    """Collect the expert's takeovers of a model's drives (HG-DAgger) in TCP layout.

    The model of --checkpoint drives other training routes than the expert drives, and each
    stretch where the expert had to take over becomes an episode labelled with the expert's
    actions (the simulator's settings come from the checkpoint's config); --backend onnx drives
    it with the checkpoint folder's model.onnx. --route-block K drives the K-th block of
    training routes instead of the first (routes K x --episodes onwards, and K x
    --waiting-episodes onwards of the waiting ones): other traffic, and over the blocks every
    scenario of sim-short."""
    from efficientfuser.sim.collect import describe

    if route_block < 0:
        raise ConfigError(f"--route-block: must be >= 0, got {route_block}")
    t0 = time.time()
    routes = training_routes(episodes, seed0=INTERVENTION_SEED0, start=route_block * episodes) + training_routes(
        waiting_episodes, seed0=INTERVENTION_SEED0 + 40_000, waiting=True, start=route_block * waiting_episodes)
    stats = intervention_routes(routes, out, checkpoint, workers, backend=backend)
    print(f"{describe(stats)}; in {out} ({time.time() - t0:.1f} s)")
    return 0
