"""``bench --sweep``: the cells it measures, what it writes, and its flags' errors (on a fake clock,
with a small reference network in place of TCP's ResNet-34)."""

from __future__ import annotations

import json
import types

import pytest
import torch

from efficientfuser.cli import main
from efficientfuser.deploy import bench, timing
from efficientfuser.deploy.reference import Reference
from efficientfuser.deploy.sweep import Cell, PeakMemory, SweepPlan, markdown, sweep_command

TICK_S = 0.5  # every reading of the fake clock moves it on this far: each call 500 ms


def _small_reference() -> torch.nn.Module:
    return torch.nn.Sequential(
        torch.nn.Conv2d(3, 4, 3, stride=2), torch.nn.ReLU(), torch.nn.AdaptiveAvgPool2d(1), torch.nn.Flatten()
    ).eval()


@pytest.fixture
def ticking_clock(monkeypatch):
    clock = types.SimpleNamespace(now=0.0)

    def perf_counter() -> float:
        clock.now += TICK_S
        return clock.now

    monkeypatch.setattr(timing, "time", types.SimpleNamespace(perf_counter=perf_counter))


def test_the_sweep_measures_every_cell_and_writes_its_tables(tmp_path, ticking_clock):
    out = tmp_path / "sweep"
    plan = SweepPlan(
        batches=[1, 2],
        recipes=["cpu_tiny"],
        thread_counts=[1, 2],
        reference_max_batch=1,
        min_runs=1,
        min_seconds=0.0,
        out=out,
    )
    assert sweep_command(plan, reference=Reference("small", (16, 24), _small_reference)) == 0
    data = json.loads((out / "sweep.json").read_text())
    rows = data["rows"]
    ours = {(r["backend"], r["batch"], r["threads"]) for r in rows if r["model"] == "efficientfuser"}
    assert ours == {(b, n, t) for b in ("eager", "onnx") for n in (1, 2) for t in (1, 2)} | {("lanes", 1, 2)}
    reference = {(r["backend"], r["batch"], r["threads"]) for r in rows if r["model"] == "small"}
    assert reference == {(b, 1, t) for b in ("eager", "onnx") for t in (1, 2)}  # batch 2 > --reference-max-batch
    assert {r["input"] for r in rows if r["model"] == "small"} == {"16x24"}
    for r in rows:  # one timed call of 500 ms each
        assert (r["latency_ms"], r["runs"], r["throughput_per_s"]) == (500.0, 1, 2.0 * r["batch"])
    assert data["meta"]["plan"]["batches"] == [1, 2]
    table = (out / "sweep.md").read_text()
    assert "| efficientfuser | cpu_tiny | 128x128 + 128x128 | eager | 1 | 1 | 500.00 | 2.0 |" in table
    assert "- `cpu_tiny` in a car (batch 1): eager on 1 thread(s), 500.00 ms." in table  # the first of equals
    assert "- `cpu_tiny` for throughput: eager, batch 2, 1 thread(s), 4 samples/s." in table
    assert (out / "sweep.png").stat().st_size > 10_000


def test_the_sweep_flags_make_its_plan(tmp_path, monkeypatch):
    planned = []
    monkeypatch.setattr(bench, "sweep_command", lambda plan, json: planned.append((plan, json)) or 0)
    assert (
        main(
            [
                "bench",
                "--sweep",
                "--json",
                "--recipes",
                "cpu_tiny",
                "--batches",
                "1",
                "2",
                "--thread-counts",
                "1",
                "--reference-max-batch",
                "1",
                "--min-runs",
                "4",
                "--min-seconds",
                "0.5",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    ((plan, json_flag),) = planned
    assert plan == SweepPlan(
        batches=[1, 2],
        recipes=["cpu_tiny"],
        thread_counts=[1],
        reference_max_batch=1,
        min_runs=4,
        min_seconds=0.5,
        out=tmp_path,
    )
    assert json_flag is True


def test_peak_memory_sees_an_allocation():
    import mmap

    size = 64 * 2**20
    with PeakMemory() as peak:
        block = mmap.mmap(-1, size)  # fresh pages, not memory the heap already holds
        block.write(b"x" * size)  # touched, so resident
        block.close()
    if peak.rise_mb is None:
        pytest.skip("no /proc/self/clear_refs here")
    assert 64 <= peak.rise_mb < 64 + 70  # the bytes literal is another 64 MB at most


def test_the_pick_lines_name_the_fastest_call_and_the_widest_throughput():
    def cell(backend, batch, threads, ms):
        return Cell("efficientfuser", "paper", "256x256 + 256x256", backend, batch, threads, ms, batch * 1000 / ms)

    rows = [
        cell("eager", 1, 2, 60.0),
        cell("onnx", 1, 1, 20.0),
        cell("lanes", 1, 2, 15.0),
        cell("onnx", 32, 2, 400.0),
        cell("eager", 32, 2, 900.0),
    ]
    text = markdown(rows, {"machine": "m", "onnxruntime": "x", "torch": "y"})
    assert "`paper` in a car (batch 1): lanes on 2 thread(s), 15.00 ms." in text
    assert "`paper` for throughput: onnx, batch 32, 2 thread(s), 80 samples/s." in text


@pytest.mark.parametrize(
    "flags,named",
    [
        (["--batches", "0"], "--batches"),
        (["--recipes", "no_such_recipe"], "--recipes"),
        (["--thread-counts", "0"], "--thread-counts"),
        (["--reference-max-batch", "-1"], "--reference-max-batch"),
    ],
)
def test_a_bad_sweep_flag_is_one_line_naming_it(flags, named, capsys):
    assert main(["bench", "--sweep", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert named in err and len(err.splitlines()) == 1
