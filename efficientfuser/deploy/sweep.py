"""``efficientfuser bench --sweep``: how the cost grows with the batch, the input and the threads.

For each recipe (the paper's 256x256 views, the wider 768x256 view, the demo's cameras), each
batch size, each backend (eager PyTorch; one onnxruntime graph, exported for that batch; the
two-lane runtime, batch 1 and two cores by design) and each thread count, it measures the
median latency of one call, the throughput (samples/s) and the peak memory that the call
adds; TCP's ResNet-34 (the reference of ``bench``) is measured the same way in the same run,
up to ``--reference-max-batch``. Writes ``sweep.json``, ``sweep.md`` and ``sweep.png``.

Peak memory is the rise of the process's peak resident size (``VmHWM``, reset through
``/proc/self/clear_refs``) over its resident size before the cell was built, once the C
allocator has handed the previous cells' freed memory back (``malloc_trim``): the graph's
session, its arena and the activations, without the eager model's weights, which every eager
cell of a recipe shares. None where Linux's counters are not there.
"""

from __future__ import annotations

import gc
import json as jsonlib
import os
import statistics
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import torch
from tqdm import tqdm

from efficientfuser.atomic import atomic_path, write_text
from efficientfuser.config import ConfigError, load_config, recipe_names
from efficientfuser.deploy.export import export_onnx
from efficientfuser.deploy.lane_runtime import LaneRuntime
from efficientfuser.deploy.lanes import export_lanes
from efficientfuser.deploy.reference import Reference, export_reference
from efficientfuser.deploy.runtime import OnnxModel
from efficientfuser.deploy.session import cpu_session
from efficientfuser.deploy.timing import Runner, call_times_ms
from efficientfuser.machine import machine_name
from efficientfuser.model import INPUT_NAMES, build_model, example_inputs

BACKENDS = ("eager", "onnx", "lanes")


@dataclass
class SweepPlan:
    """What ``bench --sweep`` measures (each field a flag)."""

    batches: list[int] = field(default_factory=lambda: [1, 8, 32, 128])
    recipes: list[str] = field(default_factory=lambda: ["paper", "wider_view", "sim_demo"])
    thread_counts: list[int] = field(default_factory=lambda: [1, 2])
    # a ResNet-34 call on 256x900 costs 17 GMACs a sample: batch 128 takes ~30 s a call here
    reference_max_batch: int = 8
    min_runs: int = 3  # timed calls a cell, at least ...
    min_seconds: float = 1.0  # ... and at least this long
    out: Path = Path("outputs/bench_sweep")

    def __post_init__(self):
        for name in ("batches", "thread_counts"):
            values = getattr(self, name)
            if not values or any(int(v) < 1 for v in values):
                raise ConfigError(f"--{name.replace('_', '-')}: give one or more integers >= 1, got {values}")
        unknown = [r for r in self.recipes if r not in recipe_names()]
        if not self.recipes or unknown:
            raise ConfigError(f"--recipes: unknown {unknown or 'none given'}; one of {recipe_names()}")
        if self.reference_max_batch < 0:
            raise ConfigError(f"--reference-max-batch: must be >= 0 (0: no reference), got {self.reference_max_batch}")
        if self.min_runs < 1 or self.min_seconds < 0:
            raise ConfigError(
                f"--min-runs / --min-seconds: need >= 1 and >= 0, got {self.min_runs}, {self.min_seconds}"
            )
        self.out = Path(self.out)


class PeakMemory:
    """The rise of peak RSS within the block, in MB (None without Linux's /proc counters)."""

    def __enter__(self) -> PeakMemory:
        gc.collect()
        _trim_heap()
        self.rise_mb: Optional[float] = None
        try:
            Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
            self._start = _status_kb("VmRSS")
        except OSError:
            self._start = None
        return self

    def __exit__(self, *exc) -> None:
        if self._start is not None:
            self.rise_mb = max(0.0, round((_status_kb("VmHWM") - self._start) / 1024, 1))


def _trim_heap() -> None:
    """Return the freed heap to the system (glibc), so that memory an earlier cell freed is
    not reused unseen by the next."""
    import ctypes
    import ctypes.util

    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise OSError(f"/proc/self/status has no {key}")


@dataclass
class Cell:
    model: str  # "efficientfuser" or "resnet34 (TCP)"
    recipe: str
    input: str  # e.g. "256x256 + 256x256"
    backend: str
    batch: int
    threads: int
    latency_ms: float = 0.0
    throughput_per_s: float = 0.0
    peak_mb: Optional[float] = None
    runs: int = 0


@dataclass
class Planned:
    cell: Cell
    build: Callable[[], Runner]  # load what runs (measured)
    prepare: Optional[Callable[[], object]] = None  # write the graph it needs (not measured)


def _measure(p: Planned, plan: SweepPlan) -> Cell:
    cell = p.cell
    if p.prepare is not None:
        p.prepare()
    torch.set_num_threads(cell.threads)
    with PeakMemory() as peak, torch.inference_mode():
        fn = p.build()
        fn()  # warm-up
        times = call_times_ms(fn, plan.min_runs, plan.min_seconds)
        cell.latency_ms, cell.runs = statistics.median(times), len(times)
    del fn
    cell.peak_mb = peak.rise_mb
    cell.latency_ms = round(cell.latency_ms, 3)
    cell.throughput_per_s = float(f"{cell.batch * 1000.0 / cell.latency_ms:.4g}")
    return cell


def _once(path: Path, write: Callable[[Path], object]) -> Callable[[], Path]:
    """``write(path)`` the first time it is called."""

    def prepare() -> Path:
        if not path.exists():
            write(path)
        return path

    return prepare


def _graph_runner(graph: Callable[[], Path], feeds: dict, threads: int) -> Callable[[], Runner]:
    """Opens our graph on ``threads`` threads; the runner calls it on ``feeds``."""

    def build() -> Runner:
        model = OnnxModel(graph(), threads)
        return lambda: model(feeds)

    return build


def _lanes_runner(folder: Callable[[], Path], feeds: dict) -> Callable[[], Runner]:
    """Opens the lanes folder; the runner calls it on ``feeds``."""

    def build() -> Runner:
        runtime = LaneRuntime(folder())
        return lambda: runtime(feeds)

    return build


def _session_runner(graph: Callable[[], Path], feed: dict, threads: int) -> Callable[[], Runner]:
    """Opens a plain graph (the reference's) on ``threads`` threads; the runner runs it on ``feed``."""

    def build() -> Runner:
        session = cpu_session(graph(), threads)
        return lambda: session.run(None, feed)

    return build


def _ours(recipe: str, plan: SweepPlan, tmp: Path, cores: int) -> list[Planned]:
    cfg = load_config(recipe)
    model = build_model(cfg.model, load_pretrained=False).eval()
    m = cfg.model
    size = f"{m.main_size[0]}x{m.main_size[1]}" + (f" + {m.focus_size[0]}x{m.focus_size[1]}" if m.focus_view else "")
    planned = []
    for batch in plan.batches:
        x = example_inputs(m, batch=batch)
        feeds = {k: x[k].numpy() for k in INPUT_NAMES}
        # the TorchScript exporter (the demo's): a graph a batch size in seconds, not a minute
        graph = _once(
            tmp / f"{recipe}_b{batch}.onnx",
            lambda path, batch=batch: export_onnx(model, cfg, path, batch=batch, dynamo=False),
        )
        for threads in plan.thread_counts:
            planned.append(
                Planned(Cell("efficientfuser", recipe, size, "eager", batch, threads), lambda x=x: lambda: model(**x))
            )
            planned.append(
                Planned(
                    Cell("efficientfuser", recipe, size, "onnx", batch, threads),
                    _graph_runner(graph, feeds, threads),
                    graph,
                )
            )
        if batch == 1 and m.focus_view and cores >= 2 and 2 in plan.thread_counts:
            folder = _once(tmp / f"{recipe}_lanes", lambda path: export_lanes(model, cfg, path, dynamo=False))
            planned.append(
                Planned(Cell("efficientfuser", recipe, size, "lanes", 1, 2), _lanes_runner(folder, feeds), folder)
            )
    return planned


def _reference(plan: SweepPlan, tmp: Path, reference: Reference) -> list[Planned]:
    ref = reference.build()
    size = f"{reference.size[0]}x{reference.size[1]}"
    planned = []
    for batch in [b for b in plan.batches if b <= plan.reference_max_batch]:
        image = torch.rand(batch, 3, *reference.size)
        feed = {"image": image.numpy()}
        graph = _once(
            tmp / f"reference_b{batch}.onnx",
            lambda path, batch=batch: export_reference(ref, path, batch, dynamo=False, size=reference.size),
        )
        for threads in plan.thread_counts:
            planned.append(
                Planned(
                    Cell(reference.name, "reference", size, "eager", batch, threads),
                    lambda image=image: lambda: ref(image),
                )
            )
            planned.append(
                Planned(
                    Cell(reference.name, "reference", size, "onnx", batch, threads),
                    _session_runner(graph, feed, threads),
                    graph,
                )
            )
    return planned


def run_sweep(plan: SweepPlan, show_progress: bool = True, reference: Optional[Reference] = None) -> list[Cell]:
    """Every cell of ``plan``, measured in turn; ``reference``: the network timed beside ours
    (default: TCP's ResNet-34)."""
    cores = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        planned: list[Planned] = []
        for recipe in plan.recipes:
            planned += _ours(recipe, plan, tmp, cores)
        if plan.reference_max_batch:
            planned += _reference(plan, tmp, reference or Reference())
        rows = [_measure(p, plan) for p in tqdm(planned, desc="bench sweep", disable=not show_progress)]
    torch.set_num_threads(cores)
    return rows


def markdown(rows: list[Cell], meta: dict) -> str:
    lines = [
        f"Machine: {meta['machine']}; onnxruntime {meta['onnxruntime']}, torch {meta['torch']}. Median "
        "latency of one call; throughput = batch / latency; peak = memory the cell adds.",
        "",
        "| model | recipe | input | backend | threads | batch | latency ms | samples/s | peak MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        peak = "" if r.peak_mb is None else f"{r.peak_mb:.0f}"
        lines.append(
            f"| {r.model} | {r.recipe} | {r.input} | {r.backend} | {r.threads} | {r.batch} | "
            f"{r.latency_ms:.2f} | {r.throughput_per_s:.1f} | {peak} |"
        )
    lines += ["", "What to pick:", ""]
    for recipe in dict.fromkeys(r.recipe for r in rows if r.model == "efficientfuser"):
        ours = [r for r in rows if r.recipe == recipe]
        car = min((r for r in ours if r.batch == 1), key=lambda r: r.latency_ms, default=None)
        farm = max(ours, key=lambda r: r.throughput_per_s)
        if car is not None:
            lines.append(
                f"- `{recipe}` in a car (batch 1): {car.backend} on {car.threads} thread(s), {car.latency_ms:.2f} ms."
            )
        lines.append(
            f"- `{recipe}` for throughput: {farm.backend}, batch {farm.batch}, {farm.threads} thread(s), "
            f"{farm.throughput_per_s:.0f} samples/s."
        )
    return "\n".join(lines) + "\n"


def plot(rows: list[Cell], out_png: Path) -> Path:
    """Left: batch-1 latency per recipe and backend; right: throughput against the batch."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12.0, 4.4), dpi=110)
    FigureCanvasAgg(fig)
    ax, bx = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    ones = [r for r in rows if r.batch == 1]
    ax.barh(range(len(ones)), [r.latency_ms for r in ones], color="#4c72b0")
    ax.set_yticks(range(len(ones)))
    ax.set_yticklabels([f"{r.recipe} {r.backend} {r.threads}t" for r in ones], fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("batch-1 latency, ms (log)")
    ax.invert_yaxis()
    recipes = list(dict.fromkeys(r.recipe for r in rows))
    colours = dict(zip(recipes, ("#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860")))
    for key in dict.fromkeys((r.recipe, r.backend, r.threads) for r in rows):
        series = sorted((r for r in rows if (r.recipe, r.backend, r.threads) == key), key=lambda r: r.batch)
        if len(series) > 1:  # colour: recipe; line: backend; marker: threads
            bx.plot(
                [r.batch for r in series],
                [r.throughput_per_s for r in series],
                "-" if key[1] == "onnx" else ":",
                marker="o" if key[2] == 1 else "s",
                markersize=4,
                color=colours.get(key[0], "grey"),
                label=f"{key[0]} {key[1]} {key[2]}t",
            )
    bx.set_xscale("log", base=2)
    bx.set_yscale("log")
    bx.set_xlabel("batch")
    bx.set_ylabel("samples / s (log)")
    bx.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    return out_png


def sweep_command(plan: SweepPlan, json: bool = False, reference: Optional[Reference] = None) -> int:
    """Measure ``plan`` (:func:`run_sweep`) and write ``sweep.json``, ``sweep.md`` and ``sweep.png``
    into ``plan.out``."""
    import onnxruntime

    rows = run_sweep(plan, show_progress=not json, reference=reference)
    meta = {
        "machine": machine_name(),
        "onnxruntime": onnxruntime.__version__,
        "torch": torch.__version__,
        "plan": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(plan).items()},
    }
    plan.out.mkdir(parents=True, exist_ok=True)
    write_text(plan.out / "sweep.json", jsonlib.dumps({"meta": meta, "rows": [asdict(r) for r in rows]}, indent=2))
    table = markdown(rows, meta)
    write_text(plan.out / "sweep.md", table)
    plot(rows, plan.out / "sweep.png")
    if json:
        print(jsonlib.dumps([asdict(r) for r in rows], indent=2))
    else:
        print(table)
        print(f"wrote sweep.json, sweep.md and sweep.png in {plan.out}")
    return 0
