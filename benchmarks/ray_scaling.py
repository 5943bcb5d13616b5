"""Drives per second of `evaluate` on the local pool and on Ray clusters of 1 and 2 one-CPU
nodes on this machine (every Ray process on the loopback address), and Ray's per-task overhead.

    .venv/bin/python benchmarks/ray_scaling.py [--routes 32] [--driver baseline] [--json]

Each row drives the same routes of test-short (the blind baseline by default: the simulator
alone, no network) into a fresh folder; the overhead is the mean round trip of an empty task
on a warm worker. Needs the cluster extra (`pip install 'efficientfuser[cluster]'`).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def _drive(driver: str, routes: int, **kw) -> float:
    from efficientfuser.sim.evaluation import evaluate

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        evaluate(driver, "test-short", Path(tmp) / "results.json", progress=False, limit=routes, **kw)
        return time.perf_counter() - t0


def _empty() -> None:
    return None


def _overhead(tasks: int = 200) -> float:
    import ray

    remote = ray.remote(num_cpus=1)(_empty)
    ray.get([remote.remote() for _ in range(10)])  # warm
    t0 = time.perf_counter()
    for _ in range(tasks):
        ray.get(remote.remote())
    return (time.perf_counter() - t0) / tasks


def _on_cluster(nodes: int, driver: str, routes: int) -> tuple[float, float]:
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    for _ in range(nodes - 1):
        cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    try:
        seconds = _drive(driver, routes, ray=cluster.address)
        return seconds, _overhead()
    finally:
        ray.shutdown()
        cluster.shutdown()


def main() -> None:
    from efficientfuser.cluster import LOOPBACK_ENV
    from efficientfuser.machine import machine_name

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--routes", type=int, default=32)
    parser.add_argument("--driver", default="baseline")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    for key, value in LOOPBACK_ENV.items():
        os.environ.setdefault(key, value)
    rows = [("local pool, 1 worker", _drive(args.driver, args.routes, workers=1), None)]
    rows.append(("local pool, 2 workers", _drive(args.driver, args.routes, workers=2), None))
    for nodes in (1, 2):
        seconds, overhead = _on_cluster(nodes, args.driver, args.routes)
        rows.append((f"Ray, {nodes} one-CPU node{'s' if nodes > 1 else ''}", seconds, overhead))
    table = [
        {
            "how": how,
            "seconds": round(s, 2),
            "drives_per_s": round(args.routes / s, 2),
            "task_overhead_ms": o and 1e3 * o,
        }
        for how, s, o in rows
    ]
    if args.json:
        print(json.dumps({"machine": machine_name(), "routes": args.routes, "driver": args.driver, "rows": table}))
        return
    print(f"{machine_name()}: {args.routes} routes of test-short, driver {args.driver}")
    print("| how | s | drives / s | empty task's round trip |")
    print("|---|---|---|---|")
    for r in table:
        overhead = f"{r['task_overhead_ms']:.1f} ms" if r["task_overhead_ms"] else ""
        print(f"| {r['how']} | {r['seconds']:.1f} | {r['drives_per_s']:.2f} | {overhead} |")


if __name__ == "__main__":
    main()
