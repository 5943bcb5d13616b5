"""Recipes parse; bad values are refused with the dotted field named."""

import pytest
import yaml

from efficientfuser.config import Config, ConfigError, config_from_dict, load_config, recipe_names


def test_every_recipe_parses_and_round_trips(tmp_path):
    names = recipe_names()
    for expected in (
        "paper",
        "wider_view",
        "ablation_no_cross_attention",
        "ablation_m5_m4",
        "ablation_depth1",
        "ablation_depth4",
        "ablation_depth12",
        "ablation_no_tokens",
        "ablation_tcp_mixing",
        "cpu_tiny",
    ):
        assert expected in names
    for name in names:
        cfg = load_config(name)
        assert cfg.name == name
        path = cfg.save(tmp_path / name / "config.yaml")
        assert load_config(path) == cfg


def test_recipes_set_what_the_paper_rows_change():
    assert load_config("wider_view").model.main_size == (256, 768)
    assert load_config("ablation_no_cross_attention").model.cross_attention is False
    assert load_config("ablation_m5_m4").model.main_backbone == "efficientvit_m5"
    assert load_config("ablation_depth12").model.decoder_depth == 12
    assert load_config("ablation_no_tokens").model.learnable_tokens is False
    assert load_config("ablation_tcp_mixing").control.mixing == "tcp"
    train = load_config("paper").train
    assert (
        train.lr,
        train.lr_second_phase,
        train.second_phase_epoch,
        train.halve_every,
        train.epochs,
        train.batch_size,
        train.weight_decay,
    ) == (5e-4, 1e-4, 60, 30, 120, 256, 1e-7)


@pytest.mark.parametrize(
    "data, message",
    [
        ({"model": {"decoder_depth": 0}}, r"model.decoder_depth: must be >= 1"),
        ({"model": {"main_size": [100, 256]}}, r"model.main_size: must be \[height, width\], multiples of 32"),
        ({"model": {"dpeth": 3}}, r"model.dpeth: unknown field"),
        (
            {"control": {"mixing": "average"}},
            r"control.mixing: must be one of \('dynamic', 'tcp', 'control', 'trajectory'\)",
        ),
        ({"model": {"attention_window": 0}}, r"model.attention_window: must be >= 1, got 0"),
        (
            {"model": {"attention_window": 8, "pretrained": "timm-hub"}},
            r"model.attention_window: ImageNet weights hold 7x7 attention-bias tables: keep 7",
        ),
        ({"train": {"batch_size": 256, "micro_batch_size": 100}}, r"train.micro_batch_size: must divide"),
        ({"train": {"loss": {"speed": -1}}}, r"train.loss.speed: must be >= 0"),
        ({"train": {"epochs": "ten"}}, r"train.epochs: must be an integer"),
    ],
)
def test_bad_values_name_the_field(data, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(data)


def test_overrides_and_unknown_recipe():
    cfg = load_config("paper", ["model.decoder_depth=4", "train.lr=0.001"])
    assert cfg.model.decoder_depth == 4 and cfg.train.lr == 0.001
    # 1e-4 is a number on the command line too (PyYAML alone reads it as a string)
    cfg = load_config("paper", ["train.lr=1e-4", "train.lr_second_phase=2.5E+1", "name=1e5x"])
    assert cfg.train.lr == 1e-4 and cfg.train.lr_second_phase == 25.0 and cfg.name == "1e5x"
    with pytest.raises(ConfigError, match="no recipe of that name"):
        load_config("nonexistent")
    assert Config().model.decoder_depth == 8


def test_a_recipe_states_only_what_differs_from_its_base(tmp_path, monkeypatch):
    import efficientfuser.config.recipes as recipes

    demo, bev = load_config("sim_demo"), load_config("sim_bev")
    assert bev.name == "sim_bev" and bev.sim.views == "topdown" and demo.sim.views == "camera"
    assert (bev.model, bev.train, bev.control, bev.demo) == (demo.model, demo.train, demo.control, demo.demo)
    path = bev.save(tmp_path / "run" / "config.yaml")
    assert "base" not in yaml.safe_load(path.read_text())
    monkeypatch.setattr(recipes, "RECIPES_DIR", tmp_path / "no_recipes")
    assert load_config(path) == bev  # the saved config stands alone


def _recipes(folder, monkeypatch, **files):
    import efficientfuser.config.recipes as recipes

    folder.mkdir(exist_ok=True)
    for name, text in files.items():
        (folder / f"{name}.yaml").write_text(text)
    monkeypatch.setattr(recipes, "RECIPES_DIR", folder)


def test_a_base_is_merged_key_by_key(tmp_path, monkeypatch):
    from efficientfuser.config import recipe_overrides, recipe_summary

    _recipes(
        tmp_path,
        monkeypatch,
        root="name: root\nsummary: the root\nmodel: {decoder_depth: 2, main_size: [128, 128]}\ntrain: {lr: 1.0e-3}\n",
        mid="base: root\nmodel: {decoder_depth: 3}\ndata: {camera_size: [128, 288]}\n",
        leaf="base: mid\nsummary: a leaf\nmodel: {future_head: tcp_gru, focus_size: [64, 64]}\n"
        "train: {lr: 1.0e-4}\ncontrol: {mixing: 'tcp'}\n",
    )
    leaf = load_config("leaf")
    assert leaf.name == "leaf"  # a name is not inherited, nor a summary
    assert (leaf.model.decoder_depth, leaf.model.main_size, leaf.model.focus_size) == (3, (128, 128), (64, 64))
    assert (leaf.model.future_head, leaf.data.camera_size, leaf.train.lr) == ("tcp_gru", (128, 288), 1e-4)
    assert recipe_summary("leaf") == "a leaf" and recipe_summary("mid") == "mid"
    # what a recipe states beside its base, as overrides, gives the same configuration over the base
    overrides = recipe_overrides("leaf")
    assert overrides[:2] == ["model.future_head=tcp_gru", "model.focus_size=[64, 64]"]
    assert load_config("mid", [*overrides, "name=leaf"]) == leaf


@pytest.mark.parametrize(
    "files, message",
    [
        ({"a": "base: b\n", "b": "base: a\n"}, r"b.yaml: base: 'a' makes a cycle \(a -> b -> a\)$"),
        ({"a": "base: a\n"}, r"a.yaml: base: 'a' makes a cycle \(a -> a\)$"),
        ({"a": "base: nope\n"}, r"a.yaml: base: no recipe 'nope' \(recipes: a\)$"),
        ({"a": "base: [paper]\n"}, r"a.yaml: base: must be the name of a recipe, got \['paper'\]$"),
        ({"a": "base: b\n", "b": "model: {dpeth: 3}\n"}, r"a.yaml: model.dpeth: unknown field"),
        ({"a": "summary: 3\n"}, r"a.yaml: summary: must be one line of text"),
    ],
)
def test_a_bad_base_is_one_line_naming_the_file_and_field(tmp_path, monkeypatch, files, message):
    from efficientfuser.config import recipe_summary

    _recipes(tmp_path, monkeypatch, **files)
    with pytest.raises(ConfigError, match=message) as caught:
        recipe_summary("a") if "summary" in files["a"] else load_config("a")
    assert "\n" not in str(caught.value)


def test_set_flag_can_be_repeated():
    from efficientfuser.cli import build_parser

    argv = ["train", "--data", "d", "--set", "train.lr=1e-4", "--set", "train.epochs=2", "model.k_c=2"]
    parser, _ = build_parser(argv)
    assert parser.parse_args(argv).set == ["train.lr=1e-4", "train.epochs=2", "model.k_c=2"]
    assert parser.parse_args(["train", "--data", "d"]).set is None


@pytest.mark.slow
def test_warm_bytecode_caches_what_the_project_imports(tmp_path):
    """``make venv`` installs without pip's byte-compilation and then runs this module: the
    bytecode of the project's imports (torch, onnxruntime, the simulator, the project) must be
    written, even where PYTHONDONTWRITEBYTECODE is set. PYTHONPYCACHEPREFIX keeps the test's
    caches in tmp_path."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", PYTHONPYCACHEPREFIX=str(tmp_path))
    done = subprocess.run(
        [sys.executable, "-m", "efficientfuser.warm_bytecode"], env=env, capture_output=True, text=True, check=True
    )
    assert "byte-compiled the imports of" in done.stdout
    cached = {p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.pyc")}
    for module in (
        "torch/__init__",
        "onnxruntime/__init__",
        "highway_env/__init__",
        "lightning/__init__",
        "efficientfuser/cli",
        "efficientfuser/demo",
    ):
        assert any(f"/{module}." in "/" + path for path in cached), module
