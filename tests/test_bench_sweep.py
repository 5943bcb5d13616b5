"""``bench --sweep``: the cells it measures, what it writes, and its flags' errors."""
from __future__ import annotations

import json

import pytest

from efficientfuser.cli import main
from efficientfuser.deploy.sweep import Cell, PeakMemory, markdown


def test_the_sweep_measures_every_cell_and_writes_its_tables(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["bench", "--sweep", "--recipes", "cpu_tiny", "--batches", "1", "2", "--thread-counts", "1", "2",
                 "--reference-max-batch", "1", "--min-runs", "1", "--min-seconds", "0", "--out", str(out)]) == 0
    data = json.loads((out / "sweep.json").read_text())
    rows = data["rows"]
    ours = {(r["backend"], r["batch"], r["threads"]) for r in rows if r["model"] == "efficientfuser"}
    assert ours == {(b, n, t) for b in ("eager", "onnx") for n in (1, 2) for t in (1, 2)} | {("lanes", 1, 2)}
    reference = {(r["backend"], r["batch"], r["threads"]) for r in rows if r["model"] == "resnet34 (TCP)"}
    assert reference == {(b, 1, t) for b in ("eager", "onnx") for t in (1, 2)}   # batch 2 > --reference-max-batch
    for r in rows:
        assert r["latency_ms"] > 0 and r["runs"] >= 1
        assert r["throughput_per_s"] == pytest.approx(r["batch"] * 1000 / r["latency_ms"], rel=1e-2)
    assert data["meta"]["plan"]["batches"] == [1, 2]
    table = (out / "sweep.md").read_text()
    assert "| efficientfuser | cpu_tiny |" in table and "in a car (batch 1)" in table
    assert (out / "sweep.png").stat().st_size > 10_000


def test_peak_memory_sees_an_allocation():
    import mmap

    size = 64 * 2**20
    with PeakMemory() as peak:
        block = mmap.mmap(-1, size)                # fresh pages, not memory the heap already holds
        block.write(b"x" * size)                   # touched, so resident
        block.close()
    if peak.rise_mb is None:
        pytest.skip("no /proc/self/clear_refs here")
    assert 64 <= peak.rise_mb < 64 + 70           # the bytes literal is another 64 MB at most


def test_the_pick_lines_name_the_fastest_call_and_the_widest_throughput():
    def cell(backend, batch, threads, ms):
        return Cell("efficientfuser", "paper", "256x256 + 256x256", backend, batch, threads, ms, batch * 1000 / ms)

    rows = [cell("eager", 1, 2, 60.0), cell("onnx", 1, 1, 20.0), cell("lanes", 1, 2, 15.0),
            cell("onnx", 32, 2, 400.0), cell("eager", 32, 2, 900.0)]
    text = markdown(rows, {"machine": "m", "onnxruntime": "x", "torch": "y"})
    assert "`paper` in a car (batch 1): lanes on 2 thread(s), 15.00 ms." in text
    assert "`paper` for throughput: onnx, batch 32, 2 thread(s), 80 samples/s." in text


@pytest.mark.parametrize("flags,named", [
    (["--batches", "0"], "--batches"),
    (["--recipes", "no_such_recipe"], "--recipes"),
    (["--thread-counts", "0"], "--thread-counts"),
    (["--reference-max-batch", "-1"], "--reference-max-batch"),
])
def test_a_bad_sweep_flag_is_one_line_naming_it(flags, named, capsys):
    assert main(["bench", "--sweep", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert named in err and len(err.splitlines()) == 1
