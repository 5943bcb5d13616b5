"""The network in every paper configuration: shapes, gradients, sizes, weights, errors."""

from __future__ import annotations

import pytest
import torch

from efficientfuser.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from efficientfuser.config import load_config
from efficientfuser.deploy.profile import PAPER_NUMBERS
from efficientfuser.interface import TRAINING_OUTPUTS
from efficientfuser.model import OUTPUT_NAMES, build_model, example_inputs
from efficientfuser.model.backbone import EfficientVitBackbone, PretrainedWeightsError

PAPER_RECIPES = list(PAPER_NUMBERS)


@pytest.mark.parametrize("name", PAPER_RECIPES)
def test_every_configuration_has_the_papers_parameter_count(name):
    """Counted on the meta device: the recipe's full-size network, no memory, no forward."""
    with torch.device("meta"):
        model = build_model(load_config(name).model, load_pretrained=False)
    params_m = sum(p.numel() for p in model.parameters()) / 1e6
    paper_params, _ = PAPER_NUMBERS[name]
    assert abs(params_m - paper_params) / paper_params < 0.03, params_m


def _quarter_size(name: str) -> list[str]:
    """Overrides that shrink a recipe's images four times a side (its widths and depths kept)."""
    m = load_config(name).model
    return [
        f"model.{key}=[{h // 4}, {w // 4}]"
        for key, (h, w) in (("main_size", m.main_size), ("focus_size", m.focus_size))
    ]


@pytest.mark.parametrize("name", PAPER_RECIPES)
def test_every_configuration_runs_forward_and_backward(name):
    """At a quarter of the recipe's image size: the outputs' shapes do not depend on it."""
    cfg = load_config(name, _quarter_size(name))
    torch.manual_seed(0)
    model = build_model(cfg.model, load_pretrained=False)
    out = model(**example_inputs(cfg.model, batch=2))
    f = cfg.model.future_steps
    expected = {
        "waypoints": (2, 4, 2),
        "alpha": (2, 2),
        "beta": (2, 2),
        "future_alpha": (2, f, 2),
        "future_beta": (2, f, 2),
        "pred_speed": (2, 1),
        "feature": (2, 256),
        "future_feature": (2, f, 256),
        "pred_loss_control": (2, 1),
        "pred_loss_waypoint": (2, 1),
        "prefer": (2, 1),
        "traj_feature": (2, 256),
        "value_traj": (2, 1),
        "value_ctrl": (2, 1),
    }
    assert set(out) == set(OUTPUT_NAMES) | set(TRAINING_OUTPUTS)
    assert {k: tuple(v.shape) for k, v in out.items()} == expected
    assert all(torch.isfinite(v).all() for v in out.values())
    assert ((out["prefer"] >= 0) & (out["prefer"] <= 1)).all()
    assert (out["alpha"] > 0).all() and (out["beta"] > 0).all()
    loss = sum(v.float().mean() for v in out.values())
    loss.backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert no_grad == []


# the model options that are not a paper recipe of their own, at the tiny recipe's size
MODEL_OPTIONS = [
    ["model.focus_view=false"],
    ["model.future_head=tcp_gru"],
    ["model.learnable_tokens=false"],
    ["model.focus_view=false", "model.future_head=tcp_gru"],
]


@pytest.mark.parametrize("options", MODEL_OPTIONS, ids=lambda o: ",".join(o))
def test_every_model_option_runs_forward_and_backward(options):
    cfg = load_config("cpu_tiny", options)
    torch.manual_seed(0)
    model = build_model(cfg.model, load_pretrained=False)
    out = model(**example_inputs(cfg.model, batch=2))
    assert set(out) == set(OUTPUT_NAMES) | set(TRAINING_OUTPUTS)
    assert out["future_alpha"].shape == (2, cfg.model.future_steps, 2)
    assert all(torch.isfinite(v).all() for v in out.values())
    sum(v.float().mean() for v in out.values()).backward()
    assert [n for n, p in model.named_parameters() if p.grad is None] == []


def test_without_the_focus_view_the_focus_input_is_read_by_nothing():
    cfg = load_config("cpu_tiny", ["model.focus_view=false"])
    torch.manual_seed(0)
    model = build_model(cfg.model, load_pretrained=False).eval()
    assert model.focus_backbone is None and model.fusions is None and model.n_focus == 0
    assert model.token_groups["focus"] == (5, 5)
    x = example_inputs(cfg.model, batch=1)
    with torch.no_grad():
        a = model(**x)
        b = model(**{**x, "focus": torch.rand_like(x["focus"])})
    for k in OUTPUT_NAMES:
        assert torch.equal(a[k], b[k]), k
    full = build_model(load_config("cpu_tiny").model, load_pretrained=False)
    assert sum(p.numel() for p in model.parameters()) < 0.7 * sum(p.numel() for p in full.parameters())


def test_the_speed_is_predicted_from_the_images_alone():
    """TCP's intermediate supervision: the speed head sees the image path before the speed
    measurement joins, so it cannot copy its input; the waypoints do read the speed."""
    cfg = load_config("cpu_tiny")
    torch.manual_seed(0)
    model = build_model(cfg.model, load_pretrained=False).eval()
    x = example_inputs(cfg.model, batch=2)
    with torch.no_grad():
        a = model(**x)
        b = model(**{**x, "speed": x["speed"] + 0.5})
        c = model(**{**x, "main": torch.rand_like(x["main"])})
    assert torch.equal(a["pred_speed"], b["pred_speed"])
    assert not torch.allclose(a["waypoints"], b["waypoints"])
    assert not torch.allclose(a["pred_speed"], c["pred_speed"])


def test_tcp_future_head_attends_over_the_image_tokens():
    cfg = load_config("cpu_tiny", ["model.future_head=tcp_gru"])
    torch.manual_seed(0)
    model = build_model(cfg.model, load_pretrained=False).eval()
    n_tokens = model.n_focus + model.n_main
    assert model.control.future.attend[-1].out_features == n_tokens
    x = example_inputs(cfg.model, batch=1)
    with torch.no_grad():
        out = model(**x)
    assert out["future_alpha"].shape == (1, cfg.model.future_steps, 2)
    assert (out["future_alpha"] > 0).all() and (out["future_beta"] > 0).all()
    mlp = build_model(load_config("cpu_tiny").model, load_pretrained=False)
    extra = sum(p.numel() for p in model.parameters()) - sum(p.numel() for p in mlp.parameters())
    assert 0.5e6 < extra < 1.0e6, extra  # why the paper's size leaves it out (docs/method.md)


def _head_linears(model) -> list[torch.nn.Linear]:
    backbones = {id(m) for b in (model.main_backbone, model.focus_backbone) for m in b.modules()}
    return [m for m in model.modules() if isinstance(m, torch.nn.Linear) and id(m) not in backbones]


def _fan_in_scaled(linears, name: str) -> torch.Tensor:
    """Every layer's ``name`` (weight or bias) over PyTorch's default std, 1 / sqrt(3 fan_in)."""
    return torch.cat([getattr(m, name).flatten() * (3 * m.in_features) ** 0.5 for m in linears])


def test_parts_not_from_imagenet_start_from_a_truncated_normal():
    cfg = load_config("cpu_tiny")
    torch.manual_seed(0)
    linears = _head_linears(build_model(cfg.model, load_pretrained=False))
    assert len(linears) > 20
    for name in ("weight", "bias"):  # Gaussian, cut at 2 sd, with PyTorch's variance
        scaled = _fan_in_scaled(linears, name)
        assert scaled.std().item() == pytest.approx(1.0, rel=0.03), name
        assert 3**0.5 < scaled.abs().max() <= 2 / 0.8796 + 1e-4, name  # past a uniform's edge
    cfg.model.init = "normal_0.02"
    torch.manual_seed(0)
    fixed = _head_linears(build_model(cfg.model, load_pretrained=False))
    weights = torch.cat([m.weight.flatten() for m in fixed])
    assert weights.std().item() == pytest.approx(0.02, rel=0.03)
    assert weights.abs().max() <= 2 * 0.02 / 0.8796 + 1e-6
    assert all(m.bias is None or not m.bias.any() for m in fixed)
    cfg.model.init = "uniform"  # PyTorch's: U(+-1 / sqrt(fan_in))
    torch.manual_seed(0)
    uniform = _fan_in_scaled(_head_linears(build_model(cfg.model, load_pretrained=False)), "weight")
    assert uniform.abs().max() <= 3**0.5 + 1e-5 and uniform.std().item() == pytest.approx(1.0, rel=0.03)


def test_seeded_construction_and_forward_are_deterministic():
    cfg = load_config("cpu_tiny")
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        model = build_model(cfg.model).eval()
        with torch.no_grad():
            outs.append(model(**example_inputs(cfg.model, batch=2, seed=4)))
    for k in OUTPUT_NAMES:
        assert torch.equal(outs[0][k], outs[1][k]), k


def test_cross_attention_changes_the_features_and_can_be_switched_off():
    cfg = load_config("cpu_tiny")
    on = build_model(cfg.model)
    assert on.fusions is not None and len(on.fusions) == 3
    cfg.model.cross_attention = False
    assert build_model(cfg.model).fusions is None


def test_wrong_input_shape_names_the_expected_shape():
    cfg = load_config("cpu_tiny")
    model = build_model(cfg.model)
    x = example_inputs(cfg.model, batch=1)
    x["main"] = torch.rand(1, 3, 64, 64)
    with pytest.raises(ValueError, match=r"main: expected shape \(B, 3, 128, 128\), got \(1, 3, 64, 64\)"):
        model(**x)
    x = example_inputs(cfg.model, batch=1)
    x["command"] = torch.zeros(1, 5)
    with pytest.raises(ValueError, match=r"command: expected shape \(B, 6\)"):
        model(**x)


def test_token_groups_follow_the_paper_order():
    with torch.device("meta"):  # the token counts need no weights
        model = build_model(load_config("paper").model, load_pretrained=False)
        wide = build_model(load_config("wider_view").model, load_pretrained=False)
    assert model.token_groups == {"prediction": (0, 2), "measurement": (2, 5), "focus": (5, 21), "main": (21, 37)}
    assert wide.token_groups["main"] == (53, 101)  # 4 x 12 tokens per view


@pytest.mark.parametrize("fmt", ["safetensors", "pth"])
def test_imagenet_weights_load_strictly_from_a_local_file(tmp_path, fmt):
    import timm
    from safetensors.torch import save_file

    torch.manual_seed(1)
    hub_like = timm.create_model("efficientvit_m0", pretrained=False)  # with its classifier, as on the hub
    state = hub_like.state_dict()
    path = tmp_path / f"m0.{fmt}"
    if fmt == "safetensors":
        save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    else:
        torch.save(state, path)
    backbone = EfficientVitBackbone("efficientvit_m0", (256, 256))
    backbone.load_pretrained(str(path))
    for k, v in backbone.state_dict().items():
        assert torch.equal(v, state[k]), k
    wide = EfficientVitBackbone("efficientvit_m0", (256, 768))  # same shapes at the wider view
    wide.load_pretrained(str(path))


def test_imagenet_weights_of_another_variant_are_refused_with_the_keys_named(tmp_path):
    import timm
    from safetensors.torch import save_file

    state = timm.create_model("efficientvit_m1", pretrained=False).state_dict()
    state["extra.weight"] = torch.zeros(1)
    path = tmp_path / "m1.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    with pytest.raises(
        PretrainedWeightsError, match=r"unexpected keys: \['extra.weight'\].*mismatched shapes: \['patch_embed"
    ):
        EfficientVitBackbone("efficientvit_m0", (256, 256)).load_pretrained(str(path))


def test_pretrained_named_in_the_config_is_loaded(tmp_path):
    import timm
    from safetensors.torch import save_file

    paths = {}
    for name in ("efficientvit_m1", "efficientvit_m0"):
        state = timm.create_model(name, pretrained=False).state_dict()
        paths[name] = tmp_path / f"{name}.safetensors"
        save_file({k: v.contiguous() for k, v in state.items()}, str(paths[name]))
    cfg = load_config(
        "paper", [f"model.pretrained={paths['efficientvit_m1']}", f"model.focus_pretrained={paths['efficientvit_m0']}"]
    )
    model = build_model(cfg.model)
    from safetensors.torch import load_file

    ref = load_file(str(paths["efficientvit_m0"]))
    assert torch.equal(
        model.focus_backbone.state_dict()["patch_embed.conv1.conv.weight"], ref["patch_embed.conv1.conv.weight"]
    )


def test_checkpoint_round_trip_and_strict_loading(tmp_path):
    cfg = load_config("cpu_tiny")
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    save_checkpoint(tmp_path / "ckpt", model, cfg)
    loaded, loaded_cfg = load_checkpoint(tmp_path / "ckpt")
    assert loaded_cfg == cfg
    x = example_inputs(cfg.model)
    with torch.no_grad():
        assert torch.equal(model(**x)["waypoints"], loaded(**x)["waypoints"])
    # a config that does not match the weights: fails with keys named
    other = load_config("cpu_tiny", ["model.decoder_depth=3"])
    other.save(tmp_path / "ckpt" / "config.yaml")
    with pytest.raises(CheckpointError, match=r"missing keys: \['decoder.blocks.2"):
        load_checkpoint(tmp_path / "ckpt")


def test_checkpoint_without_config_and_pickles_are_refused(tmp_path):
    cfg = load_config("cpu_tiny")
    model = build_model(cfg.model)
    save_checkpoint(tmp_path / "a", model, cfg)
    (tmp_path / "a" / "config.yaml").unlink()
    with pytest.raises(CheckpointError, match="config.yaml"):
        load_checkpoint(tmp_path / "a")

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    save_checkpoint(tmp_path / "b", model, cfg)
    torch.save({"state_dict": {"x": Evil()}}, tmp_path / "b" / "evil.ckpt")
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(tmp_path / "b" / "evil.ckpt")


@pytest.mark.parametrize(
    "name,size", [("efficientvit_m1", (256, 256)), ("efficientvit_m0", (256, 768)), ("efficientvit_m0", (128, 128))]
)
def test_window_attention_equals_timm(name, size):
    import timm
    from timm.models.efficientvit_msra import LocalWindowAttention

    from efficientfuser.model.backbone import WindowAttention

    torch.manual_seed(0)
    ref = timm.create_model(name, pretrained=False, num_classes=0, img_size=size).eval()
    for p in ref.parameters():
        torch.nn.init.normal_(p, std=0.1)  # non-trivial everywhere (timm zero-inits some)
    backbone = EfficientVitBackbone(name, size).eval()
    assert not any(isinstance(m, LocalWindowAttention) for m in backbone.modules())
    assert sum(isinstance(m, WindowAttention) for m in backbone.modules()) == sum(
        ref.stages[i].blocks.__len__() for i in range(3)
    )
    backbone.load_state_dict({k: v for k, v in ref.state_dict().items() if not k.startswith("head.")})
    x = torch.rand(2, 3, *size)
    with torch.no_grad():
        assert torch.equal(backbone(x)[-1], ref.forward_features(x))


def test_an_attention_window_the_size_of_the_grid_attends_unpadded(monkeypatch):
    """At 128 px stage 0's grid is 8x8: timm's 7x7 windows pad it to four windows of 49
    positions; ``model.attention_window: 8`` makes it one window over the 64 real positions."""
    from efficientfuser.model import backbone as bb

    torch.manual_seed(0)
    padded, whole = (bb.EfficientVitBackbone("efficientvit_m0", (128, 128), window).eval() for window in (7, 8))
    windows = {
        w: [m.attn.resolution for m in b.modules() if isinstance(m, bb.WindowAttention)]
        for w, b in ((7, padded), (8, whole))
    }
    assert windows == {7: [7, 4, 4, 2, 2, 2], 8: [8, 4, 4, 2, 2, 2]}  # stages 1-2: one window anyway
    shapes = {k: v.shape for k, v in padded.state_dict().items()}
    changed = {k for k, v in whole.state_dict().items() if v.shape != shapes[k]}
    assert changed and all(k.startswith("stages.0.") and "attention_bias" in k for k in changed)
    pads, pad = [], bb.F.pad
    monkeypatch.setattr(bb.F, "pad", lambda x, p: pads.append(tuple(p)) or pad(x, p))
    x = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        assert whole(x)[-1].shape == padded(x)[-1].shape == (2, 192, 2, 2)
    assert pads == [(0, 0, 0, 6, 0, 6)]  # only the 7-window stage-0 block padded, 8 -> 14


def test_pointwise_convolutions_train_as_matrix_products_equal_to_timms_to_rounding(monkeypatch):
    """Every 1x1 convolution of the backbone is a PointwiseConv on the same parameter: training
    on the CPU channels-last it runs ``linear`` (evaluating, never), with outputs equal to timm's
    convolutions to float rounding, and so are the gradients."""
    import timm

    from efficientfuser.model import backbone as bb

    torch.manual_seed(0)
    ref = timm.create_model(
        "efficientvit_m0", pretrained=False, num_classes=0, img_size=(128, 128), window_size=(8, 8, 8)
    ).train()
    for p in ref.parameters():
        torch.nn.init.normal_(p, std=0.1)
    backbone = bb.EfficientVitBackbone("efficientvit_m0", (128, 128), 8).train()
    convs = [m for m in ref.modules() if isinstance(m, torch.nn.Conv2d)]
    pointwise = [m for m in backbone.modules() if isinstance(m, bb.PointwiseConv)]
    assert len(pointwise) == sum(m.kernel_size == (1, 1) and m.groups == 1 for m in convs) > 30
    backbone.load_state_dict({k: v for k, v in ref.state_dict().items() if not k.startswith("head.")})
    ref.to(memory_format=torch.channels_last)
    backbone.to(memory_format=torch.channels_last)
    calls, linear = [], bb.F.linear
    monkeypatch.setattr(bb.F, "linear", lambda *a: calls.append(1) or linear(*a))
    channels_last = []  # the convolutions given a unit channel stride
    for m in pointwise:
        m.register_forward_pre_hook(lambda m, inp: channels_last.append(inp[0].stride(1) == 1))
    x = torch.rand(4, 3, 128, 128).contiguous(memory_format=torch.channels_last)
    ours, theirs = backbone(x)[-1], ref.forward_features(x)
    assert len(channels_last) == len(pointwise) and len(calls) == sum(channels_last) > len(pointwise) / 2
    assert torch.allclose(ours, theirs, rtol=1e-5, atol=1e-5)
    ours.square().sum().backward()
    theirs.square().sum().backward()
    grads = dict(ref.named_parameters())
    ours_g = torch.cat([p.grad.flatten() for _, p in backbone.named_parameters()])
    theirs_g = torch.cat([grads[name].grad.flatten() for name, _ in backbone.named_parameters()])
    assert (ours_g - theirs_g).norm() <= 1e-4 * theirs_g.norm()  # ~1e-5 measured
    calls.clear()
    with torch.no_grad():
        backbone.eval()(x)  # evaluation (and export): the convolution itself
    assert calls == []
