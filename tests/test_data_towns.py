"""Episodes' recorded towns and splits (``episode.json``), and ``data check``'s town warnings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from efficientfuser import cli
from efficientfuser.data.check import check_dataset
from efficientfuser.data.errors import DataError
from efficientfuser.data.synthetic import synthetic_route
from efficientfuser.data.writer import EPISODE_META, EpisodeWriter, read_episode_meta
from tests.test_data import CFG, make_tcp_town, pack_tcp_town

SETS = ["--set", "model.main_size=[64,64]", "model.focus_size=[64,64]", "data.camera_size=[64,160]"]


def episode(root: Path, name: str, frames: int, town: str, split: str, seed: int = 0) -> Path:
    meta = {"town": town, "split": split, "route_id": name, "traffic_seed": np.int64(seed)}
    with EpisodeWriter(root, name, meta=meta) as writer:
        synthetic_route(writer, frames, CFG, np.random.default_rng(seed))
    return writer.final


def run_check(capsys, argv: list[str]) -> tuple[int, str, str]:
    code = cli.main(["data", "check", *argv, *SETS])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# ----------------------------------------------------------------------------------------------
# the writer


def test_the_writer_publishes_the_episode_description_with_the_frames(tmp_path):
    meta = {"town": "Hills", "split": "val", "route_id": "r7", "traffic_seed": np.int32(41)}
    with EpisodeWriter(tmp_path, "ep", meta=meta) as writer:
        assert json.loads((tmp_path / ".partial-ep" / EPISODE_META).read_text())["traffic_seed"] == 41
        synthetic_route(writer, 3, CFG, np.random.default_rng(0))
    assert read_episode_meta(tmp_path / "ep") == {"town": "Hills", "split": "val", "route_id": "r7", "traffic_seed": 41}
    with EpisodeWriter(tmp_path, "plain") as writer:
        synthetic_route(writer, 3, CFG, np.random.default_rng(0))
    assert not (tmp_path / "plain" / EPISODE_META).exists() and read_episode_meta(tmp_path / "plain") is None


@pytest.mark.parametrize(
    "meta, field",
    [
        ({"town": "Hills", "split": "dev"}, "split"),
        ({"town": ""}, "town"),
        ({"town": 3}, "town"),
        ({"traffic_seed": True}, "traffic_seed"),
        ({"traffic_seed": 1.5}, "traffic_seed"),
        ({"route_id": None}, "route_id"),
    ],
)
def test_the_writer_refuses_a_bad_description_before_writing_anything(tmp_path, meta, field):
    with pytest.raises(DataError, match=f"^meta: {field}: "):
        EpisodeWriter(tmp_path, "ep", meta=meta)
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# towns, splits and warnings


def test_the_towns_and_splits_come_from_episode_json(tmp_path):
    root = tmp_path / "town01"  # the recorded town wins over the folder's name
    episode(root, "a", 6, "Greenfield", "train")
    episode(root, "b", 5, "Hills", "train", seed=1)
    episode(root, "c", 7, "Hills", "train", seed=2)
    report = check_dataset(root, CFG).as_dict()
    assert report["ok"] and report["routes"] == 3 and report["frames"] == 18
    assert report["towns"] == {"Greenfield": 6, "Hills": 12}
    assert report["town_routes"] == {"Greenfield": 1, "Hills": 2}
    assert report["splits"] == {"train": 18}
    assert report["warnings"] == [] and report["val"] is None


def test_a_test_split_town_among_training_data_is_a_warning(tmp_path, capsys):
    root = tmp_path / "sim"
    episode(root, "a", 6, "Greenfield", "train")
    episode(root, "b", 5, "Hills", "test", seed=1)
    episode(root, "c", 6, "Hills", "test", seed=2)
    episode(root, "d", 5, "Lakes", "val", seed=3)
    expected = [
        f"{root}: 11 frames from town Hills (split test) among training data",
        f"{root}: 5 frames from town Lakes (split val) among training data",
    ]
    assert check_dataset(root, CFG).warnings == expected
    code, out, err = run_check(capsys, [str(root)])
    assert code == 0  # warnings leave the exit status as it is
    assert err.splitlines() == [f"warning: {line}" for line in expected]
    assert "  splits: test 11 frames, train 6 frames, val 5 frames" in out.splitlines()
    code, out, _ = run_check(capsys, [str(root), "--json"])
    report = json.loads(out)
    assert code == 0 and report["warnings"] == expected
    assert report["splits"] == {"test": 11, "train": 6, "val": 5}


def test_a_route_folder_and_a_town_in_both_training_and_val_are_warnings(tmp_path, capsys):
    train = tmp_path / "train"
    shared = episode(train, "a", 6, "Greenfield", "train")
    episode(train, "b", 5, "Hills", "train", seed=1)
    val = tmp_path / "val"
    episode(val, "c", 7, "Lakes", "val", seed=2)
    (val / "linked").symlink_to(shared)  # the same folder by another path
    code, out, err = run_check(capsys, [str(train), "--val", str(val), "--json"])
    report = json.loads(out)
    expected = [
        f"{shared}: route folder in both the training data and --val {val} (6 frames)",
        f"{train}: town Greenfield is in both the training data (6 frames) and --val {val} (6 frames)",
    ]
    assert code == 0 and report["warnings"] == expected
    assert report["val"]["towns"] == {"Greenfield": 6, "Lakes": 7}
    assert report["val"]["splits"] == {"train": 6, "val": 7} and report["val"]["routes"] == 2
    code, _, err = run_check(capsys, [str(train), "--val", str(val)])
    assert code == 0 and err.splitlines() == [f"warning: {line}" for line in expected]


def test_carla_towns_in_both_training_and_val_are_a_warning_packed_too(tmp_path):
    a, b = make_tcp_town(tmp_path / "train")  # town01/routes_a, town01/sub/routes_b: 6 frames each
    make_tcp_town(tmp_path / "val")
    packed = pack_tcp_town(tmp_path / "val" / "town01", [tmp_path / "val" / "town01" / "routes_a"], tmp_path / "val")
    report = check_dataset(tmp_path / "train", CFG, val=[packed])
    line = f"{tmp_path / 'train'}: town Town01 is in both the training data (12 frames) and --val {packed} (2 frames)"
    assert report.ok and report.warnings == [line]
    # a training route folder given as --val itself (its town unknown there: routes_a names none)
    assert check_dataset(tmp_path / "train", CFG, val=[a]).warnings == [
        f"{a}: route folder in both the training data and --val {a} (6 frames)"
    ]
    # a packed index's route folders (beside its images) count as route folders
    train_packed = pack_tcp_town(tmp_path / "train" / "town01", [a, b], tmp_path / "train")
    assert check_dataset(train_packed, CFG, val=[b]).warnings == [
        f"{b}: route folder in both the training data and --val {b} (2 frames)"
    ]


def test_disjoint_training_and_val_data_give_no_warning(tmp_path, capsys):
    episode(tmp_path / "train", "a", 6, "Greenfield", "train")
    make_tcp_town(tmp_path / "carla")  # Town01 by its path
    episode(tmp_path / "val", "b", 6, "Hills", "val", seed=1)
    make_tcp_town(tmp_path / "val" / "carla")
    (tmp_path / "val" / "carla" / "town01").rename(tmp_path / "val" / "carla" / "town05")  # Town05 by its path
    train = [str(tmp_path / "train"), str(tmp_path / "carla")]
    code, out, err = run_check(capsys, [*train, "--val", str(tmp_path / "val"), "--json"])
    report = json.loads(out)
    assert code == 0 and err == "" and report["warnings"] == []
    assert report["towns"] == {"Greenfield": 6, "Town01": 12} and report["val"]["towns"] == {"Hills": 6, "Town05": 12}


def test_routes_without_a_town_in_both_are_no_overlap(tmp_path):
    from efficientfuser.data.synthetic import make_synthetic_dataset

    make_synthetic_dataset(tmp_path / "train", 1, 5, CFG)
    make_synthetic_dataset(tmp_path / "val", 1, 5, CFG, seed=1)
    report = check_dataset(tmp_path / "train", CFG, val=tmp_path / "val")
    assert report.ok and report.warnings == []
    assert report.as_dict()["towns"] == {"(no town)": 5} and report.val.as_dict()["towns"] == {"(no town)": 5}


@pytest.mark.parametrize(
    "text, field",
    [
        ('{"town": "Hills", "split": "holdout"}', "split"),
        ('{"town": ["Hills"]}', "town"),
        ('["Hills"]', None),
        ('{"town": "Hills", "town": "Lakes"}', "town"),
        ('{"town": "Hil', None),
    ],
)
def test_a_malformed_episode_json_is_one_line_naming_the_file(tmp_path, capsys, text, field):
    route = episode(tmp_path / "sim", "a", 6, "Greenfield", "train")
    (route / EPISODE_META).write_text(text)
    with pytest.raises(DataError) as err:
        read_episode_meta(route)
    assert err.value.path == str(route / EPISODE_META) and err.value.field == field
    for argv in (
        [str(tmp_path / "sim")],
        [str(tmp_path / "sim"), "--json"],
        [str(tmp_path / "sim") + "x", "--val", str(tmp_path / "sim")],
    ):
        code = cli.main(["data", "check", *argv, *SETS])
        lines = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(lines) == 1
        assert lines[0].startswith(f"error: {route / EPISODE_META}: " + (f"{field}: " if field else ""))
