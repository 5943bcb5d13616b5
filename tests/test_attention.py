"""Decoder attention maps (paper Fig. 5): numbers, the figure, the command and its errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from efficientfuser import cli
from efficientfuser.checkpoint import load_checkpoint, save_checkpoint
from efficientfuser.config import load_config
from efficientfuser.data.features import model_inputs
from efficientfuser.data.synthetic import make_synthetic_dataset, synthetic_image
from efficientfuser.eval.attention import (
    AttentionError,
    attention_command,
    attention_for,
    attention_maps,
    image_attention,
    upsample,
)
from efficientfuser.model import build_model


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A cpu_tiny model saved as a checkpoint, reloaded, and a front camera PNG for it."""
    root = tmp_path_factory.mktemp("attention")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batch-1 forwards: one thread is ~50x faster on busy shared cores
    cfg = load_config("cpu_tiny")
    torch.manual_seed(0)
    save_checkpoint(root / "ckpt", build_model(cfg.model, load_pretrained=False), cfg)
    model, cfg = load_checkpoint(root / "ckpt")
    rgb = synthetic_image(cfg.data.camera_size, 0.7, np.random.default_rng(0))
    Image.fromarray(rgb).save(root / "frame.png")
    inputs = {k: torch.from_numpy(v) for k, v in model_inputs(rgb, 5.0, np.array([12.0, -2.0]), 4, cfg).items()}
    yield {"root": root, "cfg": cfg, "model": model, "rgb": rgb, "inputs": inputs}
    torch.set_num_threads(threads)


def test_attention_rows_are_softmax_and_match_the_forward_pass(tiny):
    model, inputs = tiny["model"], tiny["inputs"]
    groups = model.token_groups
    n = groups["main"][1]
    full = attention_maps(model, inputs)
    layers, heads = len(model.decoder.blocks), model.decoder.blocks[0].attn.heads
    assert full.shape == (layers, heads, n, n)
    with torch.no_grad():
        ref = model(**{k: v[None] for k, v in inputs.items()}, need_attention=True)["attention"][0]
    for layer in range(layers):
        for head in range(heads):
            att = (
                attention_for(model, inputs, layer, head)
                if (layer, head) in ((0, 0), (layers - 1, heads - 1))
                else full[layer, head]
            )
            assert att.shape == (n, n)
            assert (att >= 0).all()
            np.testing.assert_allclose(att.sum(axis=1), 1.0, atol=1e-5)
            np.testing.assert_allclose(att, ref[layer, head].numpy(), atol=1e-6)
    # a batch of one gives the same as the unbatched item
    np.testing.assert_allclose(
        attention_for(model, {k: v[None] for k, v in inputs.items()}, 1, 2), full[1, 2], atol=1e-6
    )


def test_group_boundaries_and_grids_follow_the_model(tiny):
    model = tiny["model"]
    groups = model.token_groups
    hf, wf = model.focus_backbone.grids[-1]
    hm, wm = model.main_backbone.grids[-1]
    assert list(groups) == ["prediction", "measurement", "focus", "main"]
    assert groups["prediction"] == (0, 2) and groups["measurement"] == (2, 5)
    assert groups["focus"] == (5, 5 + hf * wf) and groups["main"] == (5 + hf * wf, 5 + hf * wf + hm * wm)

    # a hand-made matrix: each column's value is its index, so the folded grids are checkable
    n = groups["main"][1]
    att = np.tile(np.arange(n, dtype=np.float64), (n, 1))
    att[1] *= 3.0  # the control token's row differs
    each = image_attention(model, att, "each")
    assert each["focus"].shape == (2, hf, wf) and each["main"].shape == (2, hm, wm)
    f0, m0 = groups["focus"][0], groups["main"][0]
    np.testing.assert_array_equal(each["focus"][0], np.arange(f0, f0 + hf * wf).reshape(hf, wf))
    np.testing.assert_array_equal(each["main"][1], 3 * np.arange(m0, m0 + hm * wm).reshape(hm, wm))
    mean = image_attention(model, att, "mean")
    np.testing.assert_allclose(mean["main"], each["main"].mean(axis=0))
    np.testing.assert_array_equal(image_attention(model, att, 1)["focus"], each["focus"][1])


def test_image_attention_is_the_prediction_rows_share(tiny):
    model, inputs = tiny["model"], tiny["inputs"]
    groups = model.token_groups
    att = attention_for(model, inputs, 0, 0)
    maps = image_attention(model, att)
    i0 = groups["focus"][0]
    expected = att[:2, i0:].sum(axis=1).mean()
    assert maps["focus"].sum() + maps["main"].sum() == pytest.approx(expected, rel=1e-5)
    assert 0.0 < expected <= 1.0
    heat = upsample(maps["main"], (128, 128))
    assert heat.shape == (128, 128)
    assert heat.min() >= maps["main"].min() - 1e-6 and heat.max() <= maps["main"].max() + 1e-6
    assert upsample(image_attention(model, att, "each")["focus"], (64, 32)).shape == (2, 64, 32)
    with pytest.raises(AttentionError, match=r"expected \(\d+, \d+\)"):
        image_attention(model, att[:-1])


def test_out_of_range_layer_and_head_name_the_flag_and_range(tiny):
    model, inputs = tiny["model"], tiny["inputs"]
    layers, heads = len(model.decoder.blocks), model.decoder.blocks[0].attn.heads
    with pytest.raises(AttentionError, match=rf"--layer {layers} .*{layers} layers.*0\.\.{layers - 1}"):
        attention_for(model, inputs, layers, 0)
    with pytest.raises(AttentionError, match=r"--layer -1"):
        attention_for(model, inputs, -1, 0)
    with pytest.raises(AttentionError, match=rf"--head {heads} .*0\.\.{heads - 1}"):
        attention_for(model, inputs, 0, heads)
    with pytest.raises(AttentionError, match=r"missing \['command'\]"):
        attention_for(model, {k: v for k, v in inputs.items() if k != "command"}, 0, 0)


def _png_size(path):
    with Image.open(path) as img:
        img.verify()
    with Image.open(path) as img:
        return img.size


def test_command_on_a_frame_png_writes_the_figure(tiny, capsys):
    root = tiny["root"]
    out = root / "figs" / "frame_l1_h3.png"
    rc = attention_command(
        checkpoint=root / "ckpt",
        frame=root / "frame.png",
        speed=5.0,
        target_x=12.0,
        target_y=-2.0,
        command=4,
        layer=1,
        head=3,
        out=out,
    )
    assert rc == 0
    w, h = _png_size(out)
    assert 800 <= w <= 2500 and 400 <= h <= 2000
    assert "main view" in capsys.readouterr().out
    # the rows of each prediction token: a taller figure
    out_each = root / "figs" / "frame_each.png"
    attention_command(checkpoint=root / "ckpt", frame=root / "frame.png", layer=0, head=0, rows="each", out=out_each)
    assert _png_size(out_each)[1] > h


def test_cli_on_a_dataset_sample_and_its_errors(tiny, tmp_path, capsys):
    root, cfg = tiny["root"], tiny["cfg"]
    make_synthetic_dataset(tmp_path / "data", 1, 8, cfg)
    out = tmp_path / "sample.png"
    argv = [
        "attention",
        "--checkpoint",
        str(root / "ckpt"),
        "--data",
        str(tmp_path / "data"),
        "--index",
        "2",
        "--head",
        "1",
        "--out",
        str(out),
    ]
    assert cli.main(argv + ["--layer", "1"]) == 0
    w, h = _png_size(out)
    assert w > 800 and h > 400
    capsys.readouterr()

    out.unlink()
    assert cli.main(argv + ["--layer", "7"]) == 2
    err = capsys.readouterr().err
    assert "--layer 7 is out of range" in err and "0..1" in err
    assert not out.exists()
    assert cli.main(argv[:-2] + ["--layer", "0", "--index", "99", "--out", str(out)]) == 2
    assert "--index" in capsys.readouterr().err
    assert cli.main(argv + ["--frame", str(root / "frame.png")]) == 2
    assert "exactly one of --data" in capsys.readouterr().err
    assert (
        cli.main(["attention", "--checkpoint", str(root / "ckpt"), "--frame", str(root / "frame.png"), "--head", "99"])
        == 2
    )
    assert "--head 99 is out of range" in capsys.readouterr().err


def test_a_frame_of_the_wrong_size_is_refused(tiny, tmp_path):
    bad = tmp_path / "small.png"
    Image.fromarray(tiny["rgb"][:64]).save(bad)
    with pytest.raises(ValueError, match="camera_size"):
        attention_command(checkpoint=tiny["root"] / "ckpt", frame=bad, out=tmp_path / "x.png")


def test_model_without_prediction_tokens_still_draws_the_matrix(tmp_path):
    cfg = load_config("cpu_tiny", overrides=["model.learnable_tokens=false"])
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "ckpt", build_model(cfg.model, load_pretrained=False), cfg)
    model, cfg = load_checkpoint(tmp_path / "ckpt")
    assert model.token_groups["prediction"] == (0, 0)
    Image.fromarray(synthetic_image(cfg.data.camera_size, 0.1, np.random.default_rng(1))).save(tmp_path / "f.png")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert attention_command(checkpoint=tmp_path / "ckpt", frame=tmp_path / "f.png", out=tmp_path / "a.png") == 0
        inputs = model_inputs(
            synthetic_image(cfg.data.camera_size, 0.1, np.random.default_rng(1)), 0.0, np.array([10.0, 0.0]), 4, cfg
        )
        att = attention_for(model, inputs, 0, 0)  # numpy inputs work too
    finally:
        torch.set_num_threads(threads)
    np.testing.assert_allclose(att.sum(axis=1), 1.0, atol=1e-5)
    assert _png_size(tmp_path / "a.png")[0] > 800
    with pytest.raises(AttentionError, match="no prediction tokens"):
        image_attention(model, att)
