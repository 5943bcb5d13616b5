"""Routes driven on worker processes: each worker is set up once (its own simulator and
driver) and then drives the routes it is handed."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterator

from tqdm import tqdm

from efficientfuser.sim.suites import Route


def map_routes(
    fn: Callable,
    routes: list[Route],
    init: Callable,
    job,
    workers: int,
    desc: str,
    progress: bool,
    ordered: bool = True,
) -> Iterator:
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
