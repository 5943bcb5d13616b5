"""``carla-eval --ray`` and ``b2d-eval --ray``: each shard of the routes a task of a Ray cluster.

A shard's task asks its node for ``server_cpus`` CPUs, ``server_gpus`` GPUs (Ray picks the
device; 0.5 lets two servers share one) and one ``carla`` resource, which a node offers once per
CARLA server it can run (``ray start --resources '{"carla": 2}'``). On the node it claims a free
port slot (a lock file per slot, held while the task runs: two shards on one node never share
a port), starts its server and evaluator with the same :class:`~.carla_runner.Runner` as the
local command (restarts, resumes, a route that fails every try recorded as failed with the
reason), and sends back the shard's results file, logs and the folders its evaluator writes
besides (``EvalPlan.shard_folders``: Bench2Drive's metric files), which the caller writes where
the local command writes them. The checkpoint travels through Ray's object store; CARLA, the
leaderboard, scenario_runner, the scenarios file and the evaluator's Python must be installed
at the same paths on every node that offers ``carla``.

A node keeps its shard's folder (``$TMPDIR/efficientfuser-carla/<run>/shard_<k>``, the run
named by the caller's host, ``--out`` and plan) between tasks, so a shard sent there again goes
on from whichever results are further along: the node's or the ones the caller sent. A node
lost mid-shard: Ray runs the task again elsewhere, from the results the caller had.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import socket
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

from efficientfuser.agents.carla_plan import CarlaEvalOptions, EvalPlan, read_progress, shard_finished
from efficientfuser.agents.carla_runner import Runner, ShardState, port_open
from efficientfuser.atomic import write_bytes
from efficientfuser.cluster import Shipment, TaskNeeds, connect, node_name, ray_map

CARLA_RESOURCE = "carla"
PORT_SLOTS = 64  # shards one node may run at once


@dataclass(frozen=True)
class ShardJob:
    """What a node needs for the run's shards: the plan (the caller's paths) and the options."""

    plan: EvalPlan
    options: CarlaEvalOptions
    origin: str  # the caller's host: with the plan's --out, whose shard folders a node keeps


@dataclass(frozen=True)
class ShardTask:
    """One shard sent to a node: its routes file and the results it has so far (None: none)."""

    index: int
    routes_xml: bytes
    results: Optional[bytes]


def _with_checkpoint(job: ShardJob, folder: str) -> ShardJob:
    checkpoint = Path(folder) if job.plan.checkpoint.is_dir() else Path(folder) / job.plan.checkpoint.name
    return replace(job, plan=replace(job.plan, checkpoint=checkpoint))


_node: dict = {}


def _init_node(job: ShardJob) -> None:
    _node["job"] = job


@contextlib.contextmanager
def claimed_slot(o: CarlaEvalOptions) -> Iterator[int]:
    """A port slot of this node no other task holds and whose ports are free: slot i's server
    listens on ``base_port + port_step * i``, its traffic manager on ``base_tm_port + port_step * i``."""
    folder = Path(tempfile.gettempdir()) / "efficientfuser-carla-slots"
    folder.mkdir(parents=True, exist_ok=True)
    for slot in range(PORT_SLOTS):
        port, tm_port = o.base_port + o.port_step * slot, o.base_tm_port + o.port_step * slot
        handle = open(folder / f"slot{slot}.lock", "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        if port_open(port) or port_open(port + 1) or port_open(tm_port):  # taken by something else
            handle.close()
            continue
        try:
            yield slot
        finally:
            handle.close()
        return
    raise RuntimeError(f"{node_name()}: no free CARLA port slot of {PORT_SLOTS}")


def _gpu() -> Optional[int]:
    import ray

    ids = ray.get_gpu_ids()
    return int(ids[0]) if ids else None


def _run_shard(task: ShardTask) -> dict:
    """One shard run to its end on this node: its state and files (results, logs) to send back."""
    job: ShardJob = _node["job"]
    o = job.options
    key = hashlib.sha256(repr((job.origin, str(job.plan.out), job.plan.to_json())).encode()).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) / "efficientfuser-carla" / key / f"shard_{task.index}"
    shard = job.plan.shards[task.index]
    lines: list[str] = []
    with claimed_slot(o) as slot:
        local = replace(
            shard,
            routes_file=folder / shard.routes_file.name,
            results_file=folder / shard.results_file.name,
            port=o.base_port + o.port_step * slot,
            tm_port=o.base_tm_port + o.port_step * slot,
            server_log=folder / "logs" / shard.server_log.name,
            evaluator_log=folder / "logs" / shard.evaluator_log.name,
            gpu=_gpu(),
        )
        write_bytes(local.routes_file, task.routes_xml)
        if task.results is not None:  # the caller's results, unless this node's are further along
            sent = write_bytes(folder / "sent.json", task.results)
            if _done(sent) >= _done(local.results_file):
                os.replace(sent, local.results_file)
        plan = replace(job.plan, out=folder, shards=[local])
        problems = plan.missing()
        if problems:
            return {"index": task.index, "status": "failed", "messages": problems, "log": [], "files": {}}
        runner = Runner.from_options(plan, o, log=lambda line: lines.append(f"[{node_name()}] {line}"))
        state = runner.run(resume=local.results_file.exists())[0]
    sent = {"results": local.results_file, "server_log": local.server_log, "evaluator_log": local.evaluator_log}
    for name in plan.shard_folders:  # the files the evaluator wrote there (Bench2Drive's metrics)
        sent.update({f"out/{p.relative_to(folder).as_posix()}": p for p in (folder / name).rglob("*") if p.is_file()})
    return {
        "index": task.index,
        "status": state.status,
        "server_starts": state.server_starts,
        "messages": state.messages,
        "log": lines,
        "files": {name: path.read_bytes() for name, path in sent.items() if path.exists()},
    }


def _done(results: Path) -> int:
    return (read_progress(results) or (0, 0))[0]


def run_shards_on_ray(plan: EvalPlan, o: CarlaEvalOptions, log=print) -> list[ShardState]:
    """Every shard of ``plan`` not finished yet (or all, without ``o.resume``) as a task of the
    Ray cluster at ``o.ray``; the shards' states, their files written under ``plan.out``."""
    connect(o.ray)
    states = [ShardState(s) for s in plan.shards]
    tasks = []
    for st in states:
        if o.resume and shard_finished(st.shard, plan.repetitions):
            st.status = "done"
            log(f"[shard {st.shard.index}] already finished ({st.shard.results_file.name})")
            continue
        results = st.shard.results_file.read_bytes() if o.resume and st.shard.results_file.exists() else None
        tasks.append(ShardTask(st.shard.index, st.shard.routes_file.read_bytes(), results))
    folder = plan.checkpoint if plan.checkpoint.is_dir() else plan.checkpoint.parent
    shipment = Shipment.of_folder(folder, _with_checkpoint)
    needs = TaskNeeds(o.server_cpus, o.server_gpus, ((CARLA_RESOURCE, 1.0),))
    log(f"{len(tasks)} shards as tasks of the Ray cluster at {o.ray} (each: {needs.options()})")
    job = ShardJob(plan, o, socket.gethostname())
    for result in ray_map(_run_shard, tasks, _init_node, job, shipment, False, None, needs):
        st = states[result["index"]]
        for line in result["log"]:
            log(line)
        targets = {"results": st.shard.results_file, "server_log": st.shard.server_log}
        targets["evaluator_log"] = st.shard.evaluator_log
        for name, data in result["files"].items():
            write_bytes(targets.get(name) or plan.out / name.removeprefix("out/"), data)
        st.status, st.messages = result["status"], result["messages"]
        st.server_starts = result.get("server_starts", 0)
        log(f"[shard {st.shard.index}] {st.status} on the cluster")
    return states
