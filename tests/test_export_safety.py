"""Exported graphs: one self-contained file (or lanes folder) that can be copied, nothing temporary
left beside it, and driven only with the checkpoint it was exported from."""

from __future__ import annotations

import shutil

import numpy as np
import onnx
import pytest
import torch

from efficientfuser.atomic import atomic_path
from efficientfuser.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from efficientfuser.cli import main
from efficientfuser.config import load_config
from efficientfuser.control.policy import DrivingPolicy
from efficientfuser.deploy.export import export_onnx
from efficientfuser.deploy.fingerprint import GraphError
from efficientfuser.deploy.graph_writer import write_graph
from efficientfuser.deploy.session import cpu_session
from efficientfuser.errors import UserError
from efficientfuser.interface import INPUT_NAMES, OUTPUT_NAMES
from efficientfuser.model import build_model, example_inputs


def _small_module() -> torch.nn.Module:
    torch.manual_seed(0)  # weights large enough for the dynamo exporter to put them in a data file
    return torch.nn.Sequential(torch.nn.Conv2d(3, 64, 3), torch.nn.ReLU(), torch.nn.Conv2d(64, 64, 3)).eval()


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    """The system's temporary folder, for the exporter's private one: empty after every export."""
    import tempfile

    folder = tmp_path / "scratch"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


def test_a_dynamo_graph_is_one_file_that_runs_where_it_is_copied(tmp_path, scratch):
    module, x = _small_module(), torch.rand(1, 3, 16, 16)
    with atomic_path(tmp_path / "out" / "g.onnx") as tmp:
        write_graph(module, (x,), tmp, ["x"], ["y"], dynamo=True)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["g.onnx"]  # no data file, no orphan
    shutil.copytree(tmp_path / "out", tmp_path / "copy")
    shutil.rmtree(tmp_path / "out")
    (y,) = cpu_session(tmp_path / "copy" / "g.onnx", threads=1).run(None, {"x": x.numpy()})
    with torch.no_grad():
        np.testing.assert_allclose(y, module(x).numpy(), atol=1e-5)
    assert list(scratch.iterdir()) == []


def _fake_exporter(module, args, f, **kwargs):  # writes a graph and its data file, then fails
    open(f, "wb").write(b"graph")
    open(f"{f}.data", "wb").write(b"weights")
    raise RuntimeError("exporter failed")


def _half_save(proto, path, **kwargs):  # writes half the graph, then the disk is full
    open(path, "wb").write(proto.SerializeToString()[:100])
    raise OSError(28, "No space left on device")


@pytest.mark.parametrize("fault", ["exporter", "save"])
def test_a_graph_write_that_fails_leaves_nothing(tmp_path, scratch, monkeypatch, fault):
    if fault == "exporter":
        monkeypatch.setattr(torch.onnx, "export", _fake_exporter)
    else:
        monkeypatch.setattr(onnx, "save", _half_save)
    out = tmp_path / "out"
    with pytest.raises((RuntimeError, OSError)):
        with atomic_path(out / "g.onnx") as tmp:
            write_graph(_small_module(), (torch.rand(1, 3, 16, 16),), tmp, ["x"], ["y"], dynamo=False)
    assert list(out.iterdir()) == [] and list(scratch.iterdir()) == []


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A cpu_tiny checkpoint with its graph (the TorchScript exporter: the faster one)."""
    cfg = load_config("cpu_tiny")
    torch.manual_seed(0)
    model = build_model(cfg.model, load_pretrained=False).eval()
    folder = tmp_path_factory.mktemp("ckpt")
    save_checkpoint(folder, model, cfg)
    export_onnx(model, cfg, folder / "model.onnx", dynamo=False)
    return model, cfg, folder


@pytest.fixture
def own_copy(checkpoint, tmp_path):
    """A copy of the checkpoint folder a test may spoil."""
    return shutil.copytree(checkpoint[2], tmp_path / "ckpt")


def test_a_checkpoint_drives_its_own_graph(own_copy):
    assert type(DrivingPolicy.from_checkpoint(own_copy, backend="onnx").model).__name__ == "OnnxModel"


def test_a_graph_exported_from_other_weights_is_refused(checkpoint, own_copy):
    _, cfg, _ = checkpoint
    torch.manual_seed(1)
    save_checkpoint(own_copy, build_model(cfg.model, load_pretrained=False), cfg)  # retrained, graph kept
    with pytest.raises(GraphError, match="model.onnx: exported from other weights than"):
        DrivingPolicy.from_checkpoint(own_copy, backend="onnx")
    assert issubclass(GraphError, UserError)  # one line, exit status 2


def test_a_graph_of_another_network_is_refused(checkpoint, own_copy):
    load_config(own_copy / "config.yaml", ["model.decoder_depth=3"]).save(own_copy / "config.yaml")
    with pytest.raises(GraphError, match="model.onnx: exported from another network"):
        DrivingPolicy.from_checkpoint(own_copy, backend="onnx")
    # the control section may change after the export, and so may eq. 4's k (calibrate-mixing)
    load_config(checkpoint[2] / "config.yaml", ["control.mixing=tcp"]).save(own_copy / "config.yaml")
    DrivingPolicy.from_checkpoint(own_copy, backend="onnx")
    load_config(checkpoint[2] / "config.yaml", ["model.k_c=0.01", "model.k_w=10"]).save(own_copy / "config.yaml")
    DrivingPolicy.from_checkpoint(own_copy, backend="onnx")


def test_a_graph_without_fingerprints_is_refused(own_copy):
    proto = onnx.load(str(own_copy / "model.onnx"))
    kept = [p for p in proto.metadata_props if "sha256" not in p.key]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    onnx.save(proto, str(own_copy / "model.onnx"))
    with pytest.raises(GraphError, match="model.onnx: carries no fingerprint"):
        DrivingPolicy.from_checkpoint(own_copy, backend="onnx")


def test_non_finite_weights_are_refused_at_load_and_at_export(checkpoint, tmp_path, capsys):
    model, cfg, _ = checkpoint
    spoilt = build_model(cfg.model, load_pretrained=False).eval()
    spoilt.load_state_dict(model.state_dict())
    name, param = next(iter(spoilt.named_parameters()))
    with torch.no_grad():
        param.fill_(float("nan"))
    with pytest.raises(GraphError, match=f"tensor {name} holds non-finite"):
        export_onnx(spoilt, cfg, tmp_path / "nan.onnx", dynamo=False)
    assert not (tmp_path / "nan.onnx").exists()
    folder = save_checkpoint(tmp_path / "nan", spoilt, cfg)
    with pytest.raises(CheckpointError, match=f"model.safetensors: tensor {name} holds non-finite"):
        load_checkpoint(folder)
    assert main(["export", "--checkpoint", str(folder), "--onnx", str(tmp_path / "nan.onnx")]) == 2
    assert f"tensor {name} holds non-finite" in capsys.readouterr().err


def test_a_lanes_folder_runs_where_it_is_copied_and_is_checked(checkpoint, own_copy, tmp_path, scratch):
    from efficientfuser.deploy.lane_runtime import LANES_META, LaneRuntime
    from efficientfuser.deploy.lanes import export_lanes

    model, cfg, _ = checkpoint
    export_lanes(model, cfg, tmp_path / "lanes", dynamo=False)
    assert all(not p.name.startswith(".") for p in (tmp_path / "lanes").iterdir())
    shutil.copytree(tmp_path / "lanes", own_copy / "lanes")
    shutil.rmtree(tmp_path / "lanes")
    x = example_inputs(cfg.model, batch=1, seed=3)
    got = LaneRuntime(own_copy / "lanes")({k: x[k].numpy() for k in INPUT_NAMES})
    with torch.no_grad():
        ref = model(**x)
    np.testing.assert_allclose(got[OUTPUT_NAMES[0]], ref[OUTPUT_NAMES[0]].numpy(), atol=1e-4)
    load_config(own_copy / "config.yaml", ["control.onnx_path=lanes"]).save(own_copy / "config.yaml")
    DrivingPolicy.from_checkpoint(own_copy, backend="onnx")
    meta = own_copy / "lanes" / LANES_META  # a graph of another export beside this lanes.yaml
    meta.write_text(meta.read_text().replace("efficientfuser_weights_sha256: ", "efficientfuser_weights_sha256: 0"))
    with pytest.raises(GraphError, match="not from the same export as"):
        LaneRuntime(own_copy / "lanes")
    assert list(scratch.iterdir()) == []


# ------------------------------------------------------------------------- images and plots
def _cut_short(fname, *args, **kwargs):  # writes the start of the file, then the disk is full
    open(fname, "wb").write(b"\x89PNG\r\n\x1a\n partial")
    raise OSError(28, "No space left on device")


def _assert_nothing_written(folder) -> None:
    assert not folder.exists() or list(folder.iterdir()) == []


def test_a_plot_cut_short_leaves_no_file(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from efficientfuser.eval.plots import plot_infraction_penalties

    monkeypatch.setattr(Figure, "savefig", lambda self, fname, **kw: _cut_short(fname))
    summary = {"routes": 1, "penalties": {"red_light": 0.3}}
    with pytest.raises(OSError):
        plot_infraction_penalties(summary, tmp_path / "plots" / "penalties.png")
    _assert_nothing_written(tmp_path / "plots")


def test_an_attention_figure_cut_short_leaves_no_file(checkpoint, tmp_path, monkeypatch):
    from matplotlib.figure import Figure
    from PIL import Image

    from efficientfuser.data.synthetic import synthetic_image
    from efficientfuser.eval.attention import attention_command

    _, cfg, folder = checkpoint
    Image.fromarray(synthetic_image(cfg.data.camera_size, 0.1, np.random.default_rng(1))).save(tmp_path / "f.png")
    monkeypatch.setattr(Figure, "savefig", lambda self, fname, **kw: _cut_short(fname))
    with pytest.raises(OSError):
        attention_command(checkpoint=folder, frame=tmp_path / "f.png", out=tmp_path / "figs" / "a.png")
    _assert_nothing_written(tmp_path / "figs")


@pytest.mark.parametrize("kind", ["gif", "png"])
def test_a_drive_image_cut_short_leaves_no_file(tmp_path, monkeypatch, kind):
    import imageio.v2 as imageio
    from PIL import Image

    from efficientfuser.sim.route_gif import write_gif, write_png

    frame = np.zeros((8, 8, 3), np.uint8)
    if kind == "gif":
        monkeypatch.setattr(imageio, "mimsave", lambda uri, ims, **kw: _cut_short(uri))
        with pytest.raises(OSError):
            write_gif(tmp_path / "out" / "drive.gif", [frame, frame], duration=0.2)
    else:
        monkeypatch.setattr(Image.Image, "save", lambda self, fp, **kw: _cut_short(fp))
        with pytest.raises(OSError):
            write_png(tmp_path / "out" / "0000.png", frame)
    _assert_nothing_written(tmp_path / "out")
    monkeypatch.undo()
    write_gif(tmp_path / "out" / "drive.gif", [frame, frame], duration=0.2)
    write_png(tmp_path / "out" / "0000.png", frame)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["0000.png", "drive.gif"]


def _matmul_graph() -> onnx.ModelProto:
    """y = x @ W for a 32 x 32 W: a graph small enough to build by hand."""
    from onnx import TensorProto, helper, numpy_helper

    weight = numpy_helper.from_array(np.arange(1024, dtype=np.float32).reshape(32, 32), "W")
    node = helper.make_node("MatMul", ["x", "W"], ["y"])
    graph = helper.make_graph(
        [node],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 32])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 32])],
        [weight],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_a_graph_whose_weights_lie_elsewhere_is_refused_naming_the_file(tmp_path):
    from efficientfuser.deploy.session import GraphFileError

    inside = tmp_path / "inside.onnx"
    onnx.save(_matmul_graph(), str(inside))
    cpu_session(inside)  # a self-contained graph opens
    outside = tmp_path / "ckpt" / "model.onnx"
    outside.parent.mkdir()
    model = _matmul_graph()
    weight = model.graph.initializer[0]
    (tmp_path / "w.data").write_bytes(weight.raw_data)  # beside the checkpoint folder, not in it
    onnx.external_data_helper.set_external_data(weight, location="../w.data")
    weight.data_location, weight.raw_data = onnx.TensorProto.EXTERNAL, b""
    outside.write_bytes(model.SerializeToString())  # (onnx.save itself refuses such a path)
    with pytest.raises(GraphFileError, match=r"model.onnx: its weight W lies in an external file \(../w.data\)"):
        cpu_session(outside)


def test_a_corrupt_graph_is_one_line_naming_it(tmp_path):
    from efficientfuser.deploy.runtime import OnnxModel
    from efficientfuser.deploy.session import GraphFileError

    bad = tmp_path / "model.onnx"
    bad.write_bytes(b"\x08\x07garbage that is no protobuf" * 10)
    with pytest.raises(GraphFileError, match="model.onnx: not a readable ONNX graph"):
        OnnxModel(bad)
