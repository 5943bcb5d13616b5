"""Several data roots and list files of them, links in a dataset, and the towns of ``data check``."""

from __future__ import annotations

import copy
import json
import logging

import numpy as np
import pytest

from efficientfuser.data.check import check_dataset
from efficientfuser.data.commands import check_command
from efficientfuser.data.dataset import SAMPLE_KEYS, DrivingDataset
from efficientfuser.data.errors import DataError
from efficientfuser.data.sources import MultiSource, describe_empty
from efficientfuser.data.synthetic import make_synthetic_dataset
from efficientfuser.data.tcp import find_routes, town_of
from tests.test_data import CFG, make_tcp_town, pack_tcp_town


@pytest.fixture
def two_roots(tmp_path):
    """``one``: 2 routes of 6 frames (4 samples) as folders; ``two``: TCP's town01 packed
    (routes_a, sub/routes_b: 4 samples)."""
    make_synthetic_dataset(tmp_path / "one", 2, 6, CFG)
    a, b = make_tcp_town(tmp_path / "two")
    town = tmp_path / "two" / "town01"
    return tmp_path / "one", pack_tcp_town(town, [a, b], town)


# ----------------------------------------------------------------------------------------------
# several roots


def test_two_roots_give_the_sum_of_their_samples_in_order(two_roots):
    one, two = two_roots
    first, second = DrivingDataset(one, CFG, train=False), DrivingDataset(two, CFG, train=False)
    both = DrivingDataset([one, two], CFG, train=False)
    assert (len(first), len(second), len(both)) == (4, 4, 8)
    assert isinstance(both.source, MultiSource) and both.roots == [one, two]
    assert [both.describe(i) for i in range(8)] == (
        [first.describe(i) for i in range(4)] + [second.describe(i) for i in range(4)]
    )
    for i, (part, j) in enumerate([(first, 0), (first, 3), (second, 0), (second, 3)]):
        k = [0, 3, 4, 7][i]
        for key in SAMPLE_KEYS:
            np.testing.assert_array_equal(both[k][key].numpy(), part[j][key].numpy(), err_msg=key)
    # route names stay relative to each root, so data.weights globs read as for one root
    assert [both.source.route_name(i) for i in (0, 2, 4, 6)] == ["route_000", "route_001", "routes_a", "sub/routes_b"]
    cfg = copy.deepcopy(CFG)
    cfg.data.weights = {"route_001": 2.0, "sub/*": 0.5}
    assert DrivingDataset([one, two], cfg, train=True).weights.tolist() == [1, 1, 2, 2, 1, 1, 0.5, 0.5]
    cfg.data.stationary_keep = 0.5  # reads every sample's state: nothing stands
    assert len(DrivingDataset([one, two], cfg, train=True)) == 8


def test_a_list_file_names_roots_relative_to_itself(two_roots, tmp_path):
    one, two = two_roots
    (tmp_path / "lists").mkdir()
    listed = tmp_path / "lists" / "train.txt"
    listed.write_text(f"# TCP's towns\n\n  ../one  \n{two}\n# the end\n")
    ds = DrivingDataset(listed, CFG, train=False)
    assert ds.roots == [tmp_path / "lists" / ".." / "one", two] and len(ds) == 8
    assert len(DrivingDataset([str(listed)], CFG, train=False)) == 8  # as --data passes it
    from efficientfuser.cli import build_parser

    argv = ["train", "--data", "a", "b.txt", "--val", "c", "d"]
    args = build_parser(argv)[0].parse_args(argv)
    assert (args.data, args.val) == (["a", "b.txt"], ["c", "d"])


def test_repeated_empty_and_overlapping_roots_are_refused_by_name(two_roots, tmp_path):
    one, two = two_roots
    with pytest.raises(DataError, match=f"{one}: the same data root given twice$"):
        DrivingDataset([one, two, one], CFG, train=False)
    alias = tmp_path / "alias"
    alias.symlink_to(one, target_is_directory=True)
    with pytest.raises(DataError, match=f"{alias}: the same data root given twice \\(first as {one}\\)"):
        DrivingDataset([str(one), str(alias)], CFG, train=False)
    with pytest.raises(DataError, match="data: no data roots given"):
        DrivingDataset([], CFG, train=False)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing yet\n\n")
    with pytest.raises(DataError, match=f"{empty}: lists no data roots") as err:
        DrivingDataset(empty, CFG, train=False)
    assert err.value.kind == "no_samples"
    with pytest.raises(DataError, match="missing.txt: no such list file") as err:
        DrivingDataset(tmp_path / "missing.txt", CFG, train=False)
    assert err.value.kind == "missing_file"
    (tmp_path / "bare").mkdir()  # one root of several without samples
    with pytest.raises(DataError, match=f"{tmp_path / 'bare'}: no samples \\(no route folders"):
        DrivingDataset([one, tmp_path / "bare"], CFG, train=False)
    with pytest.raises(DataError, match=r"route_000: the same route folder as .*: it lies under two data roots"):
        DrivingDataset([tmp_path, one], CFG, train=False)


def test_open_data_takes_several_roots_for_training_and_validation(two_roots):
    from efficientfuser.train.run import open_data

    one, two = two_roots
    train, val = open_data(CFG, [str(one), str(two)], [str(two)])
    assert (len(train), len(val), train.train, val.train) == (8, 4, True, False)
    assert open_data(CFG, str(one), None)[1] is None


def test_describe_empty_names_each_empty_root(tmp_path):
    make_synthetic_dataset(tmp_path / "short", 1, 3, CFG)
    (tmp_path / "bare").mkdir()
    from efficientfuser.data.sources import FolderSource

    multi = MultiSource([FolderSource(tmp_path / "short", CFG), FolderSource(tmp_path / "bare", CFG)])
    assert len(multi) == 0
    why = describe_empty(multi, CFG)
    assert f"{tmp_path / 'short'}: 1 route folder(s), none with more than 4 frames" in why
    assert f"{tmp_path / 'bare'}: no route folders" in why


# ----------------------------------------------------------------------------------------------
# links


def test_a_dataset_reached_through_links_is_read(tmp_path):
    routes = make_synthetic_dataset(tmp_path / "real", 2, 6, CFG)
    (tmp_path / "linked").mkdir()
    (tmp_path / "linked" / "town01").symlink_to(tmp_path / "real", target_is_directory=True)
    (tmp_path / "root_link").symlink_to(tmp_path / "real", target_is_directory=True)
    assert find_routes(tmp_path / "linked") == [tmp_path / "linked" / "town01" / r.name for r in routes]
    through = DrivingDataset(tmp_path / "linked", CFG, train=False)
    direct = DrivingDataset(tmp_path / "real", CFG, train=False)
    assert len(through) == len(DrivingDataset(tmp_path / "root_link", CFG, train=False)) == len(direct) == 4
    np.testing.assert_array_equal(through[3]["main"].numpy(), direct[3]["main"].numpy())
    assert through.source.route_name(0) == "town01/route_000"


def test_two_links_to_one_route_folder_read_it_once_and_log_the_other(tmp_path, caplog):
    (route,) = make_synthetic_dataset(tmp_path / "real", 1, 6, CFG)
    root = tmp_path / "root"
    (root / "b").mkdir(parents=True)
    (root / "a").symlink_to(route, target_is_directory=True)
    (root / "b" / "again").symlink_to(route, target_is_directory=True)
    with caplog.at_level(logging.WARNING):
        assert find_routes(root) == [root / "a"]  # the first the sorted walk reaches
    assert f"{root / 'b' / 'again'} is the folder {route} again" in caplog.text
    assert f"read once, as {root / 'a'}" in caplog.text
    assert len(DrivingDataset(root, CFG, train=False)) == 2


def test_a_link_loop_is_refused_naming_the_link(tmp_path):
    make_synthetic_dataset(tmp_path / "data" / "town01", 1, 6, CFG)
    link = tmp_path / "data" / "town01" / "deeper" / "back"
    link.parent.mkdir()
    link.symlink_to(tmp_path / "data", target_is_directory=True)
    message = f"{link}: symlink loop: {link} points back to {tmp_path / 'data'}$"
    with pytest.raises(DataError, match=message) as err:
        DrivingDataset(tmp_path / "data", CFG, train=False)
    assert err.value.path == str(link)
    report = check_dataset(tmp_path / "data", CFG)
    assert not report.ok and [str(p) for p in report.problems] == [str(err.value)]


# ----------------------------------------------------------------------------------------------
# towns


@pytest.mark.parametrize(
    "route, root, town",
    [
        ("town01/routes_town01_03_11_long", "tcp_carla_data", "Town01"),
        ("routes_town05_tiny_0", "anywhere", "Town05"),
        ("town05_addition/r", "", "Town05"),
        ("Town10HD/r", "", "Town10HD"),
        ("town10/r", "", "Town10"),
        ("x/town7_val/r", "", "Town07"),
        ("route_000", "data/town02_val", "Town02"),  # the root's own name, when none below it
        ("downtown5/route_000", "expert", "(no town)"),
    ],
)
def test_town_of_a_route_folder(route, root, town):
    assert town_of(route, root) == town


def test_data_check_reports_the_towns_of_folders_and_packed_indexes(tmp_path, capsys):
    data = tmp_path / "tcp_carla_data"
    make_synthetic_dataset(data / "town01", 2, 6, CFG)
    make_synthetic_dataset(data / "town05_addition", 1, 7, CFG)
    make_synthetic_dataset(data / "misc", 1, 5, CFG)
    report = check_dataset(data, CFG)
    assert report.ok and report.as_dict()["towns"] == {"Town01": 12, "Town05": 7, "(no town)": 5}
    assert report.as_dict()["town_routes"] == {"Town01": 2, "Town05": 1, "(no town)": 1}
    assert list(report.as_dict()["towns"]) == ["Town01", "Town05", "(no town)"]
    assert report.as_dict()["splits"] == {} and report.as_dict()["warnings"] == []
    # a packed index: from its image paths (TCP's, relative to the dataset root)
    a, b = make_tcp_town(tmp_path / "tcp")
    packed = pack_tcp_town(tmp_path / "tcp" / "town01", [a, b], tmp_path / "tcp")
    packed_report = check_dataset(packed, CFG).as_dict()
    assert packed_report["towns"] == {"Town01": 4} and packed_report["town_routes"] == {"Town01": 2}
    # several paths at once, text and JSON
    sets = ["--set", "model.main_size=[64,64]", "model.focus_size=[64,64]", "data.camera_size=[64,160]"]
    from efficientfuser.cli import main

    assert main(["data", "check", str(data / "town01"), str(packed)] + sets) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[:2] == [
        f"{data / 'town01'}, {packed}: folders+packed, 4 routes, 16 frames, 8 samples",
        "  Town01: 4 routes, 16 frames",
    ]
    assert check_command([data / "town01", data / "misc"], json=True) == 1  # default camera size
    both = json.loads(capsys.readouterr().out)
    assert both["roots"] == [str(data / "town01"), str(data / "misc")]
    assert both["towns"] == {"Town01": 12, "(no town)": 5}
    assert both["town_routes"] == {"Town01": 2, "(no town)": 1}
