"""Profile targets, ONNX parity, and the policy on the ONNX backend."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from efficientfuser.checkpoint import save_checkpoint
from efficientfuser.cli import main
from efficientfuser.config import load_config
from efficientfuser.control.policy import DrivingPolicy, SensorReadings
from efficientfuser.deploy.export import export_onnx
from efficientfuser.deploy.runtime import OnnxModel
from efficientfuser.model import INPUT_NAMES, OUTPUT_NAMES, build_model, example_inputs


@pytest.mark.slow
def test_profile_rows_are_within_the_paper_targets(capsys):
    assert main(["profile", "--all", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["config"] for r in rows} >= {"paper", "wider_view", "ablation_m5_m4", "ablation_depth1"}
    for r in rows:
        assert set(r) == {"config", "params_m", "gmacs", "paper_params_m", "paper_gmacs"}
        assert abs(r["params_m"] - r["paper_params_m"]) / r["paper_params_m"] < 0.03, r
        if r["paper_gmacs"] is not None:
            assert abs(r["gmacs"] - r["paper_gmacs"]) / r["paper_gmacs"] < 0.08, r
    paper = next(r for r in rows if r["config"] == "paper")
    assert 0.47 < paper["gmacs"] < 0.55


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    cfg = load_config("cpu_tiny")
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    folder = tmp_path_factory.mktemp("ckpt")
    save_checkpoint(folder, model, cfg)
    export_onnx(model, cfg, folder / "model.onnx")
    return model, cfg, folder


def _assert_matches_eager(runtime, model, cfg, seed: int) -> None:
    """``runtime``'s outputs (an ONNX form of ``model``) on seeded inputs, within 1e-4 of eager."""
    x = example_inputs(cfg.model, batch=1, seed=seed)
    with torch.no_grad():
        ref = model(**x)
    got = runtime({k: x[k].numpy() for k in INPUT_NAMES})
    for name in OUTPUT_NAMES:
        np.testing.assert_allclose(got[name], ref[name].numpy(), atol=1e-4, rtol=0, err_msg=name)


def test_onnxruntime_matches_eager_pytorch(tiny_export):
    model, cfg, folder = tiny_export
    onnx_model = OnnxModel(folder / "model.onnx")
    assert onnx_model.config == cfg  # the config travels in the graph
    for seed in range(3):
        _assert_matches_eager(onnx_model, model, cfg, seed)
    with pytest.raises(ValueError, match="batch 1"):
        onnx_model({k: np.repeat(v.numpy(), 2, axis=0) for k, v in example_inputs(cfg.model).items()})


def test_torchscript_exporter_matches_eager_pytorch(tiny_export, tmp_path):
    model, cfg, _ = tiny_export
    onnx_model = OnnxModel(export_onnx(model, cfg, tmp_path / "ts.onnx", dynamo=False), threads=1)
    assert not any(m.training for m in model.modules())  # the exporter leaves the network as it was
    assert onnx_model.config == cfg
    _assert_matches_eager(onnx_model, model, cfg, seed=5)


def test_a_model_without_the_focus_view_exports_without_its_input(tmp_path):
    from efficientfuser.config import ConfigError
    from efficientfuser.deploy.lanes import export_lanes

    cfg = load_config("cpu_tiny", ["model.focus_view=false"])
    torch.manual_seed(0)
    model = build_model(cfg.model, load_pretrained=False).eval()
    onnx_model = OnnxModel(export_onnx(model, cfg, tmp_path / "main_only.onnx", dynamo=False), threads=1)
    assert onnx_model.inputs == ["main", "speed", "target_point", "command"]
    _assert_matches_eager(onnx_model, model, cfg, seed=2)  # fed every input, the focus one left out
    with pytest.raises(ConfigError, match="focus_view is false"):
        export_lanes(model, cfg, tmp_path / "lanes")


def test_policy_drives_the_same_on_torch_and_onnx(tiny_export):
    _, cfg, folder = tiny_export
    h, w = cfg.data.camera_size
    rgb = (np.random.default_rng(0).random((h, w, 3)) * 255).astype(np.uint8)
    readings = SensorReadings(
        front_rgb=rgb,
        focus_rgb=None,
        speed=3.0,
        gps=None,
        position=(0.0, 0.0),
        compass=0.0,
        timestamp=1.0,
        stamps=dict.fromkeys(("front_rgb", "speed", "position", "compass"), 1.0),
    )
    route = [((0.0, 0.0), 4), ((20.0, 0.0), 4), ((40.0, 5.0), 1)]
    results = {}
    for backend in ("torch", "onnx"):
        policy = DrivingPolicy.from_checkpoint(folder, backend=backend)
        policy.set_route(route)
        controls, diag = policy.step(readings)
        assert diag["branch"] != "safety", diag
        results[backend] = (controls, diag)
    (ct, dt), (co, do) = results["torch"], results["onnx"]
    np.testing.assert_allclose(np.asarray(dt["waypoints"]), np.asarray(do["waypoints"]), atol=1e-4)
    assert ct.steer == pytest.approx(co.steer, abs=1e-3)
    assert ct.throttle == pytest.approx(co.throttle, abs=1e-3) and ct.brake == pytest.approx(co.brake, abs=1e-3)


@pytest.mark.slow
def test_two_lane_runtime_matches_eager_and_drives(tiny_export, tmp_path):
    from efficientfuser.deploy.lane_runtime import LaneRuntime
    from efficientfuser.deploy.lanes import export_lanes

    model, cfg, folder = tiny_export
    lanes = LaneRuntime(export_lanes(model, cfg, folder / "lanes"))
    assert lanes.config == cfg
    assert lanes.embed_halves is not None  # 128 rows: the main embedding is split
    _assert_matches_eager(lanes, model, cfg, seed=7)
    from efficientfuser.config import load_config as load

    load(folder / "config.yaml", ["control.onnx_path=lanes"]).save(folder / "config.yaml")  # a lanes folder too
    policy = DrivingPolicy.from_checkpoint(folder, backend="onnx")
    assert type(policy.model).__name__ == "LaneRuntime"


@pytest.mark.parametrize("recipe", ["paper", "wider_view", "cpu_tiny"])
def test_the_main_embedding_split_by_rows_is_exact(recipe):
    from efficientfuser.deploy.lanes import _EmbedRows, embed_split_rows
    from efficientfuser.deploy.lean import lean_copy

    cfg = load_config(recipe)
    torch.manual_seed(0)
    model = lean_copy(build_model(cfg.model, load_pretrained=False))
    stride, rows = embed_split_rows(model), cfg.model.main_size[0]
    assert stride == 16
    image = example_inputs(cfg.model, seed=2)["main"]
    with torch.no_grad():
        whole = model.main_backbone.embed(model.normalize(image))
        halves = torch.cat(
            [_EmbedRows(model, 0, rows // 2, 0)(image), _EmbedRows(model, rows // 2 - stride, rows, 1)(image)], dim=2
        )
    assert halves.shape == whole.shape
    assert float((halves - whole).abs().max()) < 1e-6
