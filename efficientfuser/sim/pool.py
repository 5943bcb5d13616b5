"""Routes driven on worker processes: each worker is set up once (its own simulator and
driver) and then drives the routes it is handed.

A stopped command stops its workers. SIGTERM (while no other handler is installed) is turned
into ``SystemExit(143)`` in the main process, and any exception there (Ctrl-C's
KeyboardInterrupt included) terminates and joins the pool before it goes on. A worker dies with
its parent: on Linux the kernel sends it SIGTERM when the parent dies (``PR_SET_PDEATHSIG``),
and everywhere it checks its parent between routes and exits when the parent is gone. Workers
ignore SIGINT, so that Ctrl-C reaches the parent alone and is handled there once.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import multiprocessing as mp
import os
import signal
import threading
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Optional

from tqdm import tqdm

from efficientfuser.cluster import Shipment

if TYPE_CHECKING:  # the simulator's modules are not imported by a worker that needs none
    from efficientfuser.sim.suites import Route

SIGTERM_STATUS = 128 + signal.SIGTERM  # the exit status of a command stopped by SIGTERM
PR_SET_PDEATHSIG = 1  # prctl(2)


def _terminated(signum, frame) -> None:
    raise SystemExit(SIGTERM_STATUS)


@contextlib.contextmanager
def stop_on_sigterm() -> Iterator[None]:
    """SIGTERM raises ``SystemExit(143)`` here (so that ``finally`` blocks run and workers are
    stopped), unless another handler is installed or this is not the main thread."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        yield
        return
    signal.signal(signal.SIGTERM, _terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _die_with_parent(parent: int) -> None:
    """Ask the kernel for SIGTERM when the parent dies (Linux), and exit if it is gone already."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the check between routes remains
        pass
    if os.getppid() != parent:
        os._exit(SIGTERM_STATUS)


def _worker_init(parent: int, init: Callable, job) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent)
    init(job)


def _checked(parent: int, fn: Callable, route):
    """``fn(route)`` on a worker whose parent is still there."""
    if os.getppid() != parent:
        os._exit(SIGTERM_STATUS)
    return fn(route)


def map_routes(
    fn: Callable,
    routes: list[Route],
    init: Callable,
    job,
    workers: int,
    desc: str,
    progress: bool,
    ordered: bool = True,
    ray: Optional[str] = None,
    shipment: Optional[Shipment] = None,
) -> Iterator:
    """``fn(route)`` for each route, on ``workers`` spawned processes (each set up by
    ``init(job)``) or here, or with ``ray`` (an address, ``efficientfuser.cluster.connect``) as
    tasks of that Ray cluster, the files of ``shipment`` sent along; yields the results, in route
    order when ``ordered``."""
    bar = tqdm(total=len(routes), desc=desc, disable=not progress)
    try:
        with stop_on_sigterm():
            if ray is not None:
                from efficientfuser.cluster import connect, ray_map

                connect(ray)
                yield from ray_map(fn, routes, init, job, shipment, ordered, on_done=bar.update)
                return
            if workers <= 1 or len(routes) <= 1:
                init(job)
                for route in routes:
                    yield fn(route)
                    bar.update()
                return
            yield from _pooled(fn, routes, init, job, workers, ordered, bar)
    finally:
        bar.close()


def _pooled(fn: Callable, routes: list, init: Callable, job, workers: int, ordered: bool, bar) -> Iterator:
    parent = os.getpid()
    size = min(workers, len(routes))
    pool = mp.get_context("spawn").Pool(size, initializer=_worker_init, initargs=(parent, init, job))
    try:
        for result in (pool.imap if ordered else pool.imap_unordered)(functools.partial(_checked, parent, fn), routes):
            yield result
            bar.update()
    finally:  # done, stopped, or failed: no worker outlives this
        pool.terminate()
        pool.join()
