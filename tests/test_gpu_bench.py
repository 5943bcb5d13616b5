"""benchmarks/gpu_bench.py runs only where a GPU is lent; its code runs here on the CPU."""

from __future__ import annotations

import importlib.util
import json
import types
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_bench.py"


def _script():
    spec = importlib.util.spec_from_file_location("gpu_bench", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_gpu_script_measures_inference_and_training_on_the_cpu(tmp_path, monkeypatch):
    from efficientfuser.deploy import timing

    clock = types.SimpleNamespace(now=0.0)

    def perf_counter() -> float:  # each reading 0.5 s on: each call 500 ms
        clock.now += 0.5
        return clock.now

    monkeypatch.setattr(timing, "time", types.SimpleNamespace(perf_counter=perf_counter))
    out = tmp_path / "gpu.json"
    result = _script().main(
        [
            "--device",
            "cpu",
            "--recipe",
            "cpu_tiny",
            "--train-batch",
            "6",
            "--runs",
            "2",
            "--steps",
            "1",
            "--no-compile",
            "--out",
            str(out),
        ]
    )
    assert json.loads(out.read_text()) == result
    assert result["device"] == "cpu" and result["train_batch"] == 6
    assert (result["eager_fp32_ms"], result["eager_bf16_ms"]) == (500.0, 500.0)
    assert result["train_eager_amp_samples_per_s"] == 12.0  # 6 samples in 500 ms


def test_the_training_batch_has_the_loaders_keys_and_size():
    import torch

    batch = _script().training_batch("cpu_tiny", 10, torch.device("cpu"))
    assert {"main", "focus", "speed", "target_point", "command", "waypoints", "action"} <= set(batch)
    assert all(v.shape[0] == 10 for v in batch.values())


def test_without_a_gpu_it_says_so(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit, match="no CUDA device"):
        _script().main(["--recipe", "cpu_tiny"])
