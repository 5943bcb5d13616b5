"""The export form (each module's ``prepare_export``, deploy/lean.py): the same outputs as the
network as built, fewer nodes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from timm.models.efficientvit_msra import CascadedGroupAttention, ConvNorm

from efficientfuser.config import load_config
from efficientfuser.deploy.export import export_onnx
from efficientfuser.deploy.lean import lean_copy
from efficientfuser.deploy.runtime import OnnxModel, node_counts
from efficientfuser.model import INPUT_NAMES, OUTPUT_NAMES, build_model, example_inputs
from efficientfuser.model.group_attention import ExportGroupAttention


def _trained_like(recipe: str, overrides: tuple[str, ...] = ()) -> torch.nn.Module:
    """A network whose BatchNorm statistics, attention-bias tables and fusion gates are not at
    their initial values, so that every fold has something to fold."""
    cfg = load_config(recipe, list(overrides))
    torch.manual_seed(0)
    model = build_model(cfg.model, load_pretrained=False).eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.num_features, generator=g) - 0.5)
            if isinstance(m, CascadedGroupAttention):
                m.attention_biases.copy_(torch.randn(m.attention_biases.shape, generator=g))
                m.attention_bias_cache = {}
            if isinstance(getattr(m, "gate", None), torch.nn.Parameter):
                m.gate.copy_(torch.rand(m.gate.shape, generator=g))
    return model


def _max_difference(a: dict, b: dict) -> dict[str, float]:
    return {k: float((a[k] - b[k]).abs().max()) for k in OUTPUT_NAMES}


@pytest.mark.parametrize(
    "recipe,overrides",
    [
        ("paper", ()),  # windows padded at 256 px, last block pruned
        ("wider_view", ()),  # 768 x 256: windows along the width
        ("cpu_tiny", ("model.learnable_tokens=false",)),  # heads read every token: nothing pruned
        ("cpu_tiny", ("model.future_head=tcp_gru",)),  # the GRU attends over the image tokens
        ("cpu_tiny", ("model.focus_view=false",)),
    ],
)
def test_the_lean_copy_computes_what_the_network_computes(recipe, overrides):
    model = _trained_like(recipe, overrides)
    lean = lean_copy(model)
    x = example_inputs(model.cfg, batch=2, seed=3)
    with torch.no_grad():
        diff = _max_difference(model(**x), lean(**x))
    assert max(diff.values()) < 1e-5, diff
    assert not any(isinstance(m, (ConvNorm, CascadedGroupAttention)) for m in lean.modules())
    assert any(isinstance(m, ExportGroupAttention) for m in lean.modules())


def test_the_lean_copy_leaves_the_network_as_it_was():
    model = _trained_like("cpu_tiny")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    lean_copy(model)
    after = model.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert any(isinstance(m, ConvNorm) for m in model.modules())


def test_the_lean_graph_has_fewer_nodes_and_the_same_outputs(tmp_path):
    model = _trained_like("cpu_tiny")
    cfg = load_config("cpu_tiny")
    as_built = export_onnx(model, cfg, tmp_path / "as_built.onnx", dynamo=False, lean=False)
    lean = export_onnx(model, cfg, tmp_path / "lean.onnx", dynamo=False)
    before, after = node_counts(as_built), node_counts(lean)
    assert after["file"] < 0.8 * before["file"], (before, after)
    assert after["onnxruntime"] < 0.9 * before["onnxruntime"], (before, after)
    x = example_inputs(cfg.model, batch=1, seed=4)
    with torch.no_grad():
        ref = model(**x)
    got = OnnxModel(lean, threads=1)({k: x[k].numpy() for k in INPUT_NAMES})
    for name in OUTPUT_NAMES:
        np.testing.assert_allclose(got[name], ref[name].numpy(), atol=1e-4, rtol=0, err_msg=name)


def test_the_lean_decoder_refuses_attention_maps():
    lean = lean_copy(_trained_like("cpu_tiny"))
    with pytest.raises(ValueError, match="attention maps"):
        lean(**example_inputs(lean.cfg), need_attention=True)


def test_the_export_form_is_made_once_and_prunes_the_last_block_where_nothing_reads_the_rest():
    model = _trained_like("cpu_tiny")
    lean = lean_copy(model)
    assert lean.decoder.keep_last == model.n_pred > 0
    x = example_inputs(model.cfg, seed=3)
    with torch.no_grad():
        once = lean(**x)
        lean.prepare_export()
        twice = lean(**x)
    assert all(torch.equal(once[k], twice[k]) for k in OUTPUT_NAMES)
    assert lean_copy(_trained_like("cpu_tiny", ("model.future_head=tcp_gru",))).decoder.keep_last is None
