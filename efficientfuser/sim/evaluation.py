"""Closed-loop evaluation on the embedded simulator: a route suite driven on worker processes
(each with its own simulator and driver) and scored like the leaderboard.

Every route is seeded on its own, so the results do not depend on the number of workers. The
results file is in the CARLA leaderboard's format and is scored by the same code. Each drive is
recorded as it finishes (:mod:`efficientfuser.sim.drives`), so a stopped evaluation run again
goes on from the drives it finished.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Optional

from efficientfuser.cluster import Shipment, node_name
from efficientfuser.config import Config, ConfigError
from efficientfuser.config.sim_checks import checked_sim_config
from efficientfuser.eval.results import write_results
from efficientfuser.eval.scoring import summarize
from efficientfuser.rig import camera_rig
from efficientfuser.sim.driver_factory import (
    DriverSpec,
    check_driver,
    check_model,
    checkpoint_config,
    make_driver,
    with_checkpoint,
)
from efficientfuser.sim.drives import DriveLog
from efficientfuser.sim.pool import map_routes
from efficientfuser.sim.suites import Route, get_suite, repeated
from efficientfuser.sim.world import SimWorld, run_episode

_worker_state: dict = {}


def _init_worker(spec: DriverSpec) -> None:
    """A worker's driver and simulator; torch is imported only for a model driven in torch, so
    the ONNX, expert and baseline workers start seconds faster."""
    _worker_state["driver"] = make_driver(spec)
    _worker_state["world"] = SimWorld(spec.cfg.sim, spec.cfg.agent, camera_rig(spec.cfg))


def _run_route(route: Route) -> dict:
    result = run_episode(route, _worker_state["driver"], world=_worker_state["world"])
    record = result.to_record()
    record["meta"].update(drive_meta(route))
    return record


def drive_meta(route: Route) -> dict:
    """What a record says of its drive beyond the leaderboard's fields: the town, the
    repetition and the traffic seed (the keys of a paired comparison, ``eval.paired``), and the
    node that drove it."""
    return {
        "town": route.town.name,
        "repetition": int(route.repetition),
        "traffic_seed": int(route.seed),
        "node": node_name(),
    }


def _run_numbered(item: tuple[int, Route]) -> tuple[int, dict]:
    position, route = item
    return position, _run_route(route)


def evaluate_routes(
    spec: DriverSpec,
    routes: list[Route],
    workers: int = 1,
    progress: bool = True,
    done: Optional[dict[int, dict]] = None,
    keep: Optional[Callable[[int, dict], None]] = None,
    ray: Optional[str] = None,
) -> list[dict]:
    """Leaderboard records of ``routes`` in route order, driven on ``workers`` processes (or,
    with ``ray``, as tasks of that Ray cluster, the checkpoint sent along); ``done``: the
    records of routes driven before, by position (not driven again); ``keep``: called with the
    position and the record of each drive as it finishes."""
    records = dict(done or {})
    todo = [(i, route) for i, route in enumerate(routes) if i not in records]
    if todo:
        desc = f"evaluate {spec.name}"
        shipment = Shipment.of_folder(spec.checkpoint, with_checkpoint) if ray and spec.checkpoint else None
        for position, record in map_routes(
            _run_numbered, todo, _init_worker, spec, workers, desc, progress, False, ray, shipment
        ):
            if keep is not None:
                keep(position, record)
            records[position] = record
    return [records[i] for i in range(len(routes))]


def driving_spec(driver: str, checkpoint: Optional[Path], backend: Optional[str], cfg: Optional[Config]) -> DriverSpec:
    """What ``driver`` drives with: the model in its checkpoint's world (the checkpoint loaded
    once here, :func:`~efficientfuser.sim.driver_factory.check_model`), the others in ``cfg``'s
    (default: the defaults); the simulator settings of the model and the tracker checked."""
    check_driver(driver)
    if driver == "model":
        if checkpoint is None:
            raise ConfigError("--checkpoint: needed to evaluate the model")
        cfg = checkpoint_config(checkpoint)
        check_model(checkpoint, backend)
    cfg = cfg or Config()
    if driver in ("model", "tracker"):
        checked_sim_config(cfg)
    return DriverSpec(driver, cfg, str(checkpoint) if checkpoint else None, backend)


def evaluate(
    driver: str,
    suite: str,
    out: Path,
    checkpoint: Optional[Path] = None,
    workers: int = 1,
    repetitions: int = 1,
    backend: Optional[str] = None,
    cfg: Optional[Config] = None,
    progress: bool = True,
    limit: int = 0,
    ray: Optional[str] = None,
) -> dict:
    """Drive ``suite`` (its first ``limit`` routes when > 0) ``repetitions`` times with ``driver``
    (:func:`driving_spec`: the model in its checkpoint's world, the others in ``cfg``'s); writes
    ``out`` (leaderboard results; stopped, it keeps the drives it finished and a rerun goes on
    from them: :mod:`efficientfuser.sim.drives`) and returns the summary of
    :func:`efficientfuser.eval.scoring.summarize`."""
    spec = driving_spec(driver, checkpoint, backend, cfg)
    if limit < 0:
        raise ConfigError(f"--limit: must be >= 0 (0 = the whole suite), got {limit}")
    routes = repeated(get_suite(suite)[: limit or None], repetitions)
    t0 = time.time()
    drives = DriveLog(Path(out), spec, routes)
    records = evaluate_routes(spec, routes, workers, progress, drives.open(), drives.keep, ray)
    write_results(out, records, total_routes=len(routes))
    drives.close()
    summary = summarize(records)
    summary["wall_s"] = round(time.time() - t0, 1)
    return summary
