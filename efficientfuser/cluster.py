"""Work spread over a Ray cluster: the same units of work the local process pool runs
(``sim.pool.map_routes``), each a Ray task that asks for one CPU.

``connect(address)`` joins a running cluster (``auto``, or ``host:port``) or starts one on this
machine (``local``, every Ray process on the loopback address). ``ray_map`` runs ``fn(item)``
for every item as a task: a worker process sets itself up once per job (``init(job)``) and keeps
that state for the job's later tasks, as a pool worker does. Files the job needs (a checkpoint)
travel through Ray's object store (:class:`Shipment`), so a worker needs no shared file system:
it writes them into a folder of its own and runs the job on that copy. A task whose worker or
node is lost runs again elsewhere (Ray's task retries); the caller receives each item's result
once. Ray is an optional dependency (``pip install 'efficientfuser[cluster]'``), imported only
here and only when a command is given ``--ray``.
"""

from __future__ import annotations

import hashlib
import os
import socket
import sys
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from efficientfuser.errors import UserError

LOCAL = "local"
TASK_RETRIES = 3  # a task lost with its worker or node runs again, this many times at most
# Ray takes the machine's interface address unless told; a cluster started here stays on the
# loopback address (Ray reads this before it starts its processes, which inherit it)
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


class ClusterError(UserError):
    """--ray: no cluster there, or Ray is not installed."""


def _ray():
    try:
        import ray
    except ImportError:
        raise ClusterError("--ray: Ray is not installed; pip install 'efficientfuser[cluster]'") from None
    return ray


def connect(address: str) -> None:
    """Join the cluster at ``address`` (``auto``, ``host:port``) or start one here (``local``);
    a process already connected stays on its cluster."""
    if not address:
        raise ClusterError("--ray: give auto, host:port, or local")
    if address == LOCAL:
        for key, value in LOOPBACK_ENV.items():
            os.environ.setdefault(key, value)
    ray = _ray()
    if ray.is_initialized():
        return
    if address not in (LOCAL, "auto"):
        _probe(address)
    try:
        if address == LOCAL:
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False)
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ClusterError(f"--ray: no Ray cluster at {address!r} ({str(exc).splitlines()[0]})") from None


PROBE_S = 5.0  # how long --ray host:port may take to answer before it is called unreachable


def _probe(address: str) -> None:
    """Refuse an address nothing answers at (Ray itself retries for minutes)."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ClusterError(f"--ray: give auto, host:port, or local; got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=PROBE_S).close()
    except OSError as exc:
        raise ClusterError(f"--ray: no Ray cluster at {address!r} ({exc.strerror or exc})") from None


def node_name() -> str:
    """The node this process runs on: the host, and under Ray the node's id (two nodes may
    share a host)."""
    host = socket.gethostname()
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return f"{host}:{ray.get_runtime_context().get_node_id()[:12]}"
    return host


@dataclass(frozen=True)
class Shipment:
    """Files a job needs on the workers: ``files`` (name -> bytes) of one folder, sent through the
    object store; ``relocate(job, folder)`` gives the job with that folder in place of
    ``source``."""

    source: str
    files: dict[str, bytes]
    relocate: Callable[[Any, str], Any]
    key: str = field(init=False)

    def __post_init__(self) -> None:
        digest = hashlib.sha256()
        for name in sorted(self.files):
            digest.update(name.encode() + b"\0" + hashlib.sha256(self.files[name]).digest())
        object.__setattr__(self, "key", digest.hexdigest()[:16])

    @classmethod
    def of_folder(cls, folder: str | Path, relocate: Callable[[Any, str], Any], only: tuple[str, ...] = ()) -> Shipment:
        """The files of ``folder`` (its subfolders' too, named by their path inside it), or of
        its subfolders ``only``."""
        folder = Path(folder)
        roots = [folder / part for part in only] if only else [folder]
        files = {
            path.relative_to(folder).as_posix(): path.read_bytes()
            for root in roots
            for path in sorted(root.rglob("*"))
            if path.is_file()
        }
        return cls(str(folder), files, relocate)

    def unpack(self) -> str:
        """The files written into this node's own folder for them (once per node: the folder is
        named by their content)."""
        target = Path(tempfile.gettempdir()) / "efficientfuser-shipments" / self.key
        if not (target / ".complete").exists():
            for name, data in self.files.items():
                final = target / name
                final.parent.mkdir(parents=True, exist_ok=True)
                part = final.with_name(f".{final.name}.{os.getpid()}.part")
                part.write_bytes(data)
                os.replace(part, final)
            (target / ".complete").write_text("")
        return str(target)


_worker: dict[str, Any] = {}  # a Ray worker's state: the job it was set up for


def _run_task(
    init: Callable, job, job_key: str, shipment: Optional[Shipment], fn: Callable, position: int, item
) -> tuple:
    key = (id(init), job_key)
    if _worker.get("key") != key:
        if shipment is not None:
            job = shipment.relocate(job, shipment.unpack())
        init(job)
        _worker["key"] = key
    return position, fn(item)


@dataclass(frozen=True)
class TaskNeeds:
    """What one task asks of its node: CPUs, GPUs, and custom resources (``{"carla": 1}``: a
    node offers one per CARLA server it can run, ``ray start --resources '{"carla": 2}'``)."""

    cpus: float = 1.0
    gpus: float = 0.0
    resources: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if self.cpus < 0 or self.gpus < 0 or any(v <= 0 for _, v in self.resources):
            raise ClusterError(f"a task's needs must be positive: {self}")

    def options(self) -> dict:
        return {"num_cpus": self.cpus, "num_gpus": self.gpus, "resources": dict(self.resources)}


ONE_CPU = TaskNeeds()


def task_cpus() -> Optional[int]:
    """The CPUs Ray gave the task this process runs (None outside a Ray task): what its torch
    threads may use on a node that runs other tasks beside it."""
    ray = sys.modules.get("ray")
    if ray is None or not ray.is_initialized():
        return None
    context = ray.get_runtime_context()
    if context.get_task_id() is None:  # the driver
        return None
    return max(1, int(context.get_assigned_resources().get("CPU", 1)))


def ray_map(
    fn: Callable,
    items: list,
    init: Callable,
    job,
    shipment: Optional[Shipment] = None,
    ordered: bool = True,
    on_done: Optional[Callable[[], None]] = None,
    needs: TaskNeeds = ONE_CPU,
) -> Iterator:
    """``fn(item)`` for each item as a Ray task (asking ``needs`` of its node: one CPU by
    default), on workers set up by ``init(job)``; yields the results, in item order when
    ``ordered``, else as they finish. ``on_done`` is called after each finished task (a
    progress bar). A task may itself call ``ray_map`` (an ablation run spreads its drives):
    Ray lends its CPUs to the tasks it waits for."""
    ray = _ray()
    task = ray.remote(max_retries=TASK_RETRIES, retry_exceptions=False)(_run_task).options(**needs.options())
    job_ref = ray.put(job)
    ship_ref = ray.put(shipment) if shipment is not None else None
    # the job's identity, worked out once here: a worker set up for it is not set up again
    job_key = hashlib.sha256(repr((job, shipment.key if shipment else None)).encode()).hexdigest()
    pending = {task.remote(init, job_ref, job_key, ship_ref, fn, i, item): i for i, item in enumerate(items)}
    done: dict[int, Any] = {}
    following = 0
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            position, result = ray.get(ready[0])
            del pending[ready[0]]
            if on_done is not None:
                on_done()
            if not ordered:
                yield result
                continue
            done[position] = result
            while following in done:
                yield done.pop(following)
                following += 1
    finally:
        for ref in pending:  # stopped or failed: nothing left running for this call
            ray.cancel(ref, force=True)
