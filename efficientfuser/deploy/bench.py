"""Batch-1 CPU latency of EfficientFuser against TCP's perception network, in the same run.

The reference is timm's ``resnet34`` on a 3x256x900 image: 21.8 M of TCP's 25.8 M parameters
and 17.05 of its 17.06 GMACs. Every candidate runs on the machine's cores with the thread count
(1..cores) that suits it best, chosen by a short probe: a chain of small operators (ours) can
run slower on two threads than on one, while the reference's large convolutions gain from
two. The candidates are then timed interleaved, in bursts of ``burst`` runs each in turn (the
first run of a burst, which pays for the caches the previous candidate evicted, is not
counted), so load changes on the machine touch them alike; the median is reported.

Candidates: eager PyTorch and onnxruntime, for ours (one graph, and the two-lane runtime of
``deploy/lane_runtime.py``, both exported lean: ``deploy/lean.py``) and for the reference
(``deploy/reference.py``); and the one graph exported as built
(``efficientfuser_onnx_as_built_ms``), so that each run measures what the lean rewrite gains.
``efficientfuser_onnx_ms`` is the faster of our two lean onnxruntime forms; ``nodes`` gives
both graphs' node counts. An onnxruntime MatMul of 512x512x512 on each thread count is timed
in the same bursts (``matmul_peak_<t>t_ms``); ``compute`` turns it and both networks' MACs
into rates and shares of the cores' peak (``deploy/peak.py``).
``--sweep`` measures the cost against the batch, the input and the threads instead
(``deploy/sweep.py``).
"""

from __future__ import annotations

import json as jsonlib
import os
import statistics
import tempfile
from pathlib import Path
from typing import Optional

import torch
from tqdm import tqdm

from efficientfuser.config import load_config
from efficientfuser.deploy.export import export_onnx
from efficientfuser.deploy.lane_runtime import LaneRuntime
from efficientfuser.deploy.lanes import export_lanes
from efficientfuser.deploy.peak import PEAK_SIZE, compute_shares, matmul_runner
from efficientfuser.deploy.profile import count_macs, macs_of_call
from efficientfuser.deploy.reference import REFERENCE_SIZE, export_reference, reference_model
from efficientfuser.deploy.runtime import OnnxModel, node_counts
from efficientfuser.deploy.session import cpu_session
from efficientfuser.deploy.sweep import SweepPlan, sweep_command
from efficientfuser.deploy.timing import Runner, call_times_ms, median_ms
from efficientfuser.machine import machine_name
from efficientfuser.model import INPUT_NAMES, build_model, example_inputs


def _best(options: dict[int, Runner], warmup: int, probe: int = 10) -> tuple[int, Runner]:
    """The thread count whose runner has the lowest median over a short probe."""
    scores = {}
    for threads, fn in options.items():
        for _ in range(warmup):
            fn()
        scores[threads] = median_ms(fn, probe)
    threads = min(scores, key=scores.get)
    return threads, options[threads]


def _eager(fn: Runner, threads: int) -> Runner:
    def run() -> object:
        torch.set_num_threads(threads)
        return fn()

    return run


def _peak_key(threads: int) -> str:
    return f"matmul_peak_{threads}t_ms"


def _candidates(
    cfg_name: str, tmp: Path, cores: int, warmup: int, nodes: dict[str, dict[str, int]], macs: dict[str, int]
) -> dict[str, tuple[int, Runner]]:
    cfg = load_config(cfg_name)
    model = build_model(cfg.model, load_pretrained=False).eval()
    x = example_inputs(cfg.model, batch=1)
    feeds = {k: x[k].numpy() for k in INPUT_NAMES}
    graph = export_onnx(model, cfg, tmp / "efficientfuser.onnx")
    as_built = export_onnx(model, cfg, tmp / "as_built.onnx", lean=False)
    nodes.update(lean=node_counts(graph), as_built=node_counts(as_built))
    lanes = LaneRuntime(export_lanes(model, cfg, tmp / "lanes"))

    ref = reference_model()
    image = torch.rand(1, 3, *REFERENCE_SIZE)
    macs.update(efficientfuser=count_macs(model, x), reference=macs_of_call(ref, (image,)))
    reference = export_reference(ref, tmp / "resnet34.onnx")
    threads = range(1, cores + 1)
    ref_sessions = {t: cpu_session(reference, t) for t in threads}
    ours_sessions = {t: OnnxModel(graph, t) for t in threads}
    built_sessions = {t: OnnxModel(as_built, t) for t in threads}
    peaks = {_peak_key(t): (t, matmul_runner(t)[0]) for t in threads}
    return peaks | {
        "efficientfuser_eager_ms": _best({t: _eager(lambda: model(**x), t) for t in threads}, warmup),
        "efficientfuser_onnx_single_ms": _best({t: (lambda s=ours_sessions[t]: s(feeds)) for t in threads}, warmup),
        "efficientfuser_onnx_as_built_ms": _best({t: (lambda s=built_sessions[t]: s(feeds)) for t in threads}, warmup),
        "efficientfuser_onnx_lanes_ms": (2, lambda: lanes(feeds)),
        "reference_eager_ms": _best({t: _eager(lambda: ref(image), t) for t in threads}, warmup),
        "reference_onnx_ms": _best(
            {t: (lambda s=ref_sessions[t]: s.run(None, {"image": image.numpy()})) for t in threads}, warmup
        ),
    }


def bench_command(
    config: str = "paper",
    runs: int = 50,
    warmup: int = 5,
    burst: int = 5,
    json: bool = False,
    sweep: bool = False,
    plan: Optional[SweepPlan] = None,
) -> int:
    """Median batch-1 latency (ms) of the model and of TCP's resnet34, eager and onnxruntime.

    --sweep: latency, throughput and peak memory against --batches, --recipes and
    --thread-counts for each backend, TCP's ResNet-34 beside it (up to --reference-max-batch),
    written to --out as sweep.json, sweep.md and sweep.png."""
    if sweep:
        return sweep_command(plan or SweepPlan(), json)
    cores = os.cpu_count() or 1
    nodes: dict[str, dict[str, int]] = {}
    macs: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp, torch.inference_mode():
        candidates = _candidates(config, Path(tmp), cores, warmup, nodes, macs)
        times: dict[str, list[float]] = {k: [] for k in candidates}
        for _ in range(warmup):
            for _, fn in candidates.values():
                fn()
        rounds = max(1, -(-runs // burst))
        for _ in tqdm(range(rounds), desc="bench", disable=json):
            for name, (_, fn) in candidates.items():
                fn()  # re-warm after the previous candidate
                times[name] += call_times_ms(fn, burst)
    torch.set_num_threads(cores)
    result: dict[str, object] = {k: round(statistics.median(v), 3) for k, v in times.items()}
    best_form = min(("single", "lanes"), key=lambda f: result[f"efficientfuser_onnx_{f}_ms"])
    result["efficientfuser_onnx_ms"] = result[f"efficientfuser_onnx_{best_form}_ms"]
    result["efficientfuser_onnx_form"] = best_form
    result["ratio_onnx"] = round(result["efficientfuser_onnx_ms"] / result["reference_onnx_ms"], 4)
    result["ratio_eager"] = round(result["efficientfuser_eager_ms"] / result["reference_eager_ms"], 4)
    result["lean_gain"] = round(result["efficientfuser_onnx_as_built_ms"] / result["efficientfuser_onnx_single_ms"], 3)
    result["compute"] = compute_shares(
        {t: result[_peak_key(t)] for t in range(1, cores + 1)},
        PEAK_SIZE,
        macs["efficientfuser"],
        result["efficientfuser_onnx_ms"],
        macs["reference"],
        result["reference_onnx_ms"],
    ).as_dict()
    result["nodes"] = nodes
    result["threads"] = {k: t for k, (t, _) in candidates.items()}
    result["cores"] = cores
    result["machine"] = machine_name()
    result["runs"] = rounds * burst
    if json:
        print(jsonlib.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:32s} {v}")
    return 0
