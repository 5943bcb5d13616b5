"""Inputs built to exhaust memory or time (YAML alias bombs, huge texts, JSON nested deep or
holding integers of thousands of digits) are refused quickly, with one line naming the file or
the field, never expanded."""

from __future__ import annotations

import time

import pytest

from efficientfuser import cli
from efficientfuser.config import ConfigError, load_config
from efficientfuser.config.yaml_io import MAX_YAML_CHARS, parse_yaml, read_yaml


def alias_bomb(levels: int = 9, width: int = 9) -> str:
    """Nine levels of nine aliases: a few hundred bytes standing for 9**9 values (never built)."""
    lines = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * width)}]")
    return "\n".join(lines) + "\n"


def _refused_quickly(call, match: str) -> str:
    start = time.perf_counter()
    with pytest.raises(ConfigError, match=match) as err:
        call()
    assert time.perf_counter() - start < 2.0
    assert "\n" not in str(err.value)
    return str(err.value)


def test_an_alias_bomb_in_a_recipe_file_is_refused(tmp_path):
    recipe = tmp_path / "bomb.yaml"
    recipe.write_text("name: bomb\nextra:\n  " + alias_bomb().replace("\n", "\n  "))
    message = _refused_quickly(lambda: load_config(recipe), "aliases")
    assert message.startswith(str(recipe))


def test_an_alias_bomb_in_a_set_value_is_refused():
    bomb = "{" + alias_bomb().strip().replace("\n", ", ") + "}"
    message = _refused_quickly(lambda: load_config("paper", [f"extra.notes={bomb}"]), "aliases")
    assert message.startswith("--set")


def test_an_alias_bomb_in_a_checkpoints_config_is_refused(tmp_path):
    folder = tmp_path / "ckpt"
    folder.mkdir()
    load_config("paper").save(folder / "config.yaml")
    with (folder / "config.yaml").open("a") as f:
        f.write("bomb:\n  " + alias_bomb().replace("\n", "\n  "))
    message = _refused_quickly(lambda: load_config(folder), "aliases")
    assert message.startswith(str(folder / "config.yaml"))


def test_the_cli_prints_one_line_and_exits_2_for_a_bomb(tmp_path, capsys):
    recipe = tmp_path / "bomb.yaml"
    recipe.write_text("extra:\n  " + alias_bomb().replace("\n", "\n  "))
    assert cli.main(["data", "check", str(tmp_path), "--config", str(recipe)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {recipe}") and "aliases" in err and "\n" not in err


def test_an_oversize_yaml_file_or_set_value_is_refused_unread(tmp_path):
    big = tmp_path / "big.yaml"
    big.write_text("name: big\nextra: {notes: '" + "x" * MAX_YAML_CHARS + "'}\n")
    _refused_quickly(lambda: load_config(big), "more than")
    value = "x" * (1 << 20)
    message = _refused_quickly(lambda: load_config("paper", [f"extra.notes={value}"]), "more than")
    assert message.startswith("--set extra.notes:") and len(message) < 200


def test_plain_yaml_still_reads_and_anchors_alone_are_harmless(tmp_path):
    assert parse_yaml("a: &x 1\nb: [1, 2]\n", "t") == {"a": 1, "b": [1, 2]}
    (tmp_path / "empty.yaml").write_text("")
    assert read_yaml(tmp_path / "empty.yaml") is None


def test_hostile_json_records_and_files_are_refused_naming_the_file(tmp_path):
    from efficientfuser.ablate import read_record
    from efficientfuser.safe_json import DuplicateKeyError, JSONFileError, loads, read_json

    deep = tmp_path / "seed0.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ConfigError, match=f"^{deep}: not a JSON record .*nested deeper than 64"):
        read_record(deep)
    with pytest.raises(JSONFileError, match="nested deeper than 64"):
        loads("[" * 65 + "]" * 65, "t")  # under the parser's own recursion bound
    assert loads("[" * 64 + "]" * 64, "t") is not None
    with pytest.raises(DuplicateKeyError) as err:
        loads('{"a": {"b": 1, "b": 2}}', "t")
    assert err.value.key == "b"
    big = tmp_path / "big.json"
    big.write_text("[" + "0, " * 100 + "0]")
    with pytest.raises(JSONFileError, match="more than 100 bytes"):
        read_json(big, max_bytes=100)
    assert loads('{"a": [1, 2.5, -3, null, true, "x"], "b": {}}', "t") == {"a": [1, 2.5, -3, None, True, "x"], "b": {}}
