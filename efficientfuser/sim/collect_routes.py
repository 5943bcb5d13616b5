"""Training data from many routes at once: the expert's drives and its takeovers of a model's
drives (:mod:`efficientfuser.sim.collect`) spread over worker processes.

Each episode is seeded by its route alone, so the data is the same for any number of workers.
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
import zlib
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Optional

import numpy as np

from efficientfuser.atomic import write_bytes
from efficientfuser.cluster import Shipment
from efficientfuser.config import Config
from efficientfuser.config.sim_checks import checked_sim_config
from efficientfuser.data.sources import needed_future
from efficientfuser.data.writer import PARTIAL_PREFIX
from efficientfuser.rig import camera_rig
from efficientfuser.sim.collect import (
    CollectStats,
    InterventionStats,
    collect,
    collect_interventions,
    done_marker,
)
from efficientfuser.sim.driver_factory import check_model, checkpoint_config
from efficientfuser.sim.pool import map_routes
from efficientfuser.sim.suites import Route, data_routes


def episode_seed(seed: int, route: Route) -> int:
    """The noise seed of ``route``'s episode: a function of (``seed``, the route) only, so the
    collected data does not depend on how the routes are split over workers."""
    return int(
        np.random.SeedSequence([int(seed), int(route.seed), zlib.crc32(route.route_id.encode())]).generate_state(1)[0]
    )


@dataclass
class CollectJob:
    """What a collection worker needs to drive its routes (picklable: workers are spawned)."""

    out: str
    cfg: Config  # the simulator, the route planner and the cameras
    noise_fraction: float
    seed: int
    checkpoint: Optional[str] = None  # set: the model drives, the expert takes over
    backend: Optional[str] = None  # the model's ("torch" / "onnx"; default: its config's)
    run_on: int = 0  # expert episodes: steps recorded past the route's end


_collect_job: dict = {}


def _init_collector(job: CollectJob) -> None:
    _collect_job["job"] = job
    if job.checkpoint is not None:
        # imported here: an expert's worker never loads the policy's modules
        from efficientfuser.agents.sim_agent import SimAgent

        _collect_job["agent"] = SimAgent.from_checkpoint(job.checkpoint, backend=job.backend, threads=1)


def _collect_route(route: Route) -> dict:
    """One route's expert episode (on a worker): its CollectStats as a dict."""
    job: CollectJob = _collect_job["job"]
    stats = collect(
        [route],
        Path(job.out),
        job.cfg.sim,
        noise_fraction=job.noise_fraction,
        seed=episode_seed(job.seed, route),
        run_on=job.run_on,
        agent_cfg=job.cfg.agent,
        rig=camera_rig(job.cfg),
    )
    return asdict(stats)


def _packed(fn: Callable[[Route], object], route: Route) -> tuple[object, dict[str, bytes]]:
    """``fn(route)`` on a cluster worker, which need not see the driver's folder: its episodes
    written into a folder of the worker's own, then sent back as their files (path -> bytes)."""
    job: CollectJob = _collect_job["job"]
    with tempfile.TemporaryDirectory() as tmp:
        _collect_job["job"] = replace(job, out=tmp)
        try:
            stats = fn(route)
        finally:
            _collect_job["job"] = job
        files = {p.relative_to(tmp).as_posix(): p.read_bytes() for p in sorted(Path(tmp).rglob("*")) if p.is_file()}
    return stats, files


def _unpack_episodes(out: Path, files: dict[str, bytes]) -> None:
    """Episodes sent back by a cluster worker, each published whole under ``out`` as the
    writer publishes one (a hidden partial folder, then renamed); then the files beside them
    (a route's ``.done`` marker), so that a marker never stands without its episodes."""
    by_episode: dict[str, dict[str, bytes]] = {}
    markers: dict[str, bytes] = {}
    for name, data in files.items():
        episode, _, rest = name.partition("/")
        if rest:
            by_episode.setdefault(episode, {})[rest] = data
        else:
            markers[name] = data
    for episode, contents in by_episode.items():
        final, partial = out / episode, out / f"{PARTIAL_PREFIX}{episode}"
        if final.exists():
            continue
        shutil.rmtree(partial, ignore_errors=True)
        for rest, data in contents.items():
            (partial / rest).parent.mkdir(parents=True, exist_ok=True)
            (partial / rest).write_bytes(data)
        os.replace(partial, final)
    for name, data in markers.items():
        write_bytes(out / name, data)


def _spread(
    fn: Callable[[Route], object],
    routes: list[Route],
    out: Path,
    job: CollectJob,
    workers: int,
    desc: str,
    progress: bool,
    ray: Optional[str],
    shipment: Optional[Shipment] = None,
) -> Iterator:
    """``fn(route)``'s results for ``routes``, as they finish: on ``workers`` processes writing
    into ``out``, or with ``ray`` as tasks of that cluster whose episodes come back and are
    written here."""
    if ray is None:
        yield from map_routes(fn, routes, _init_collector, job, workers, desc, progress, ordered=False)
        return
    packed = functools.partial(_packed, fn)
    for stats, files in map_routes(packed, routes, _init_collector, job, workers, desc, progress, False, ray, shipment):
        _unpack_episodes(out, files)
        yield stats


def _intervene_route(route: Route) -> InterventionStats:
    """One route driven by the model with the expert's takeovers (on a worker)."""
    job: CollectJob = _collect_job["job"]
    agent = _collect_job["agent"]
    return collect_interventions(
        [route],
        Path(job.out),
        agent,
        job.cfg.sim,
        agent_cfg=job.cfg.agent,
        min_frames=needed_future(agent.policy.cfg) + 1,
        rig=camera_rig(job.cfg),
    )


def collect_routes(
    routes: list[Route],
    out: Path,
    cfg: Config,
    noise_fraction: float = 0.5,
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    run_on: int = 0,
    ray: Optional[str] = None,
) -> CollectStats:
    """Expert episodes of ``routes`` (in ``cfg``'s simulator, with its route planner) written
    under ``out`` by ``workers`` processes; the summed
    :class:`~efficientfuser.sim.collect.CollectStats`. Each episode's noise is seeded by
    :func:`episode_seed`, so the data is the same for any number of workers. ``run_on``: see
    :func:`~efficientfuser.sim.collect.collect`. ``ray``: the routes as tasks of that Ray
    cluster instead, each episode sent back and written here (a route with an episode here
    already is not driven again)."""
    checked_sim_config(cfg)
    job = CollectJob(str(out), cfg, float(noise_fraction), int(seed), run_on=int(run_on))
    total = CollectStats()
    Path(out).mkdir(parents=True, exist_ok=True)
    if ray is not None:  # a worker cannot see which episodes are here
        routes = [r for r in routes if not any((Path(out) / f"{r.route_id}{s}").exists() for s in ("", "_noise"))]
    for d in _spread(_collect_route, routes, Path(out), job, workers, "collect", progress, ray):
        for k, v in d.items():
            setattr(total, k, getattr(total, k) + v)
    return total


def collect_expert_drives(
    use: str,
    cfg: Config,
    out: Path,
    episodes: int,
    waiting_episodes: int,
    noise_fraction: float = 0.5,
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    town: Optional[str] = None,
    ray: Optional[str] = None,
) -> CollectStats:
    """The expert's drives of ``use``'s training routes
    (:func:`~efficientfuser.sim.suites.data_routes`; ``town``: that town's, never a test
    town's) into ``out``, each recorded on past the
    route's end for the frames its last samples' waypoints need (the route's last 1.6 s were
    never samples, and a network trained without them stopped short of the end)."""
    routes = data_routes(use, episodes, waiting_episodes, town=town)
    return collect_routes(routes, out, cfg, noise_fraction, seed, workers, progress, needed_future(cfg), ray)


def intervention_routes(
    routes: list[Route],
    out: Path,
    checkpoint: Path,
    workers: int = 2,
    progress: bool = True,
    backend: Optional[str] = None,
    ray: Optional[str] = None,
) -> InterventionStats:
    """The model of ``checkpoint`` drives ``routes`` and the expert's takeovers are written under
    ``out`` (:func:`efficientfuser.sim.collect.collect_interventions`); the summed InterventionStats. Every
    route is seeded on its own, so the data does not depend on ``workers``. ``ray``: the routes
    as tasks of that Ray cluster, the checkpoint sent along and the takeovers sent back (a
    route with its ``.done`` marker here is not driven again)."""
    cfg = checkpoint_config(checkpoint)
    job = CollectJob(str(out), cfg, 0.0, 0, str(checkpoint), backend)
    check_model(checkpoint, backend)
    total = InterventionStats()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shipment = None
    if ray is not None:  # a worker cannot see which routes are done, nor clear what they left
        routes = [r for r in routes if not done_marker(out, r.route_id).exists()]
        for route in routes:
            for stale in out.glob(f"{route.route_id}_take*"):
                shutil.rmtree(stale)
        shipment = Shipment.of_folder(checkpoint, _with_checkpoint)
    for stats in _spread(_intervene_route, routes, out, job, workers, "interventions", progress, ray, shipment):
        total.add(stats)
    return total


def _with_checkpoint(job: CollectJob, folder: str) -> CollectJob:
    return replace(job, checkpoint=folder)


def intervention_block(
    checkpoint: Path,
    out: Path,
    episodes: int,
    waiting_episodes: int,
    block: int = 0,
    workers: int = 2,
    backend: Optional[str] = None,
    town: Optional[str] = None,
    ray: Optional[str] = None,
) -> InterventionStats:
    """The takeovers of the model of ``checkpoint`` on block ``block`` of the interventions'
    training routes (:func:`~efficientfuser.sim.suites.data_routes`; ``town``: that town's,
    never a test town's), into ``out`` (``ray``: :func:`intervention_routes`)."""
    routes = data_routes("interventions", episodes, waiting_episodes, block, town=town)
    return intervention_routes(routes, out, checkpoint, workers, backend=backend, ray=ray)
