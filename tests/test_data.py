"""TCP layout reading (route folders and packed index), the writer, augmentation, commands."""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from efficientfuser.config import config_from_dict
from efficientfuser.data.commands import inspect_command
from efficientfuser.data.dataset import SAMPLE_KEYS, DrivingDataset
from efficientfuser.data.errors import DataError
from efficientfuser.data.images import read_rgb
from efficientfuser.data.safe_pickle import load_npy
from efficientfuser.data.synthetic import make_synthetic_dataset
from efficientfuser.data.tcp import find_routes, read_measurement, read_supervision
from efficientfuser.data.writer import EpisodeWriter
from efficientfuser.train.throughput import measure_throughput

CFG = config_from_dict({"model": {"main_size": [64, 64], "focus_size": [64, 64]}, "data": {"camera_size": [64, 160]}})
HW = (64, 160)


# ----------------------------------------------------------------------------------------------
# raw TCP files, written the way TCP's collector writes them


def tcp_frames(
    north0: float, east0: float, dn: float, de: float, theta: float, target: tuple, command: int, n: int = 6
) -> list[dict]:
    return [
        {
            "x": north0 + dn * k,
            "y": east0 + de * k,
            "theta": theta,
            "speed": 3.0 + k,
            "x_target": target[0],
            "y_target": target[1],
            "target_command": command,
            "command": command,
            "should_brake": 0,
        }
        for k in range(n)
    ]


def tcp_supervision(k: int) -> dict:
    return {
        "action": np.array([0.1 * k, -0.2, 0.0], np.float32),
        "action_mu": np.array([2.0 + k, 3.0], np.float32),
        "action_sigma": np.array([1.5, 4.0 + k], np.float32),
        "features": np.arange(256, dtype=np.float32) * (k + 1) / 256.0,
        "only_ap_brake": k == 0,
        "value": np.float32(k * 0.5),
    }


def image_for(k: int, hw: tuple = HW) -> np.ndarray:
    rng = np.random.default_rng(k)
    return rng.integers(0, 256, size=(hw[0], hw[1], 3), dtype=np.uint8)


def write_tcp_route(route: Path, frames: list[dict], seed: int = 0) -> None:
    for sub in ("rgb", "measurements", "supervision"):
        (route / sub).mkdir(parents=True, exist_ok=True)
    for k, meas in enumerate(frames):
        Image.fromarray(image_for(seed + k)).save(route / "rgb" / f"{k:04d}.png")
        (route / "measurements" / f"{k:04d}.json").write_text(json.dumps(meas))
        np.save(route / "supervision" / f"{k:04d}.npy", tcp_supervision(k), allow_pickle=True)


def make_tcp_town(root: Path) -> tuple[Path, Path]:
    """Route A heads north (theta 0), route B east (theta pi/2); 6 frames, 2 samples each."""
    a = root / "town01" / "routes_a"
    b = root / "town01" / "sub" / "routes_b"
    write_tcp_route(a, tcp_frames(100.0, 50.0, 2.0, 1.0, 0.0, (110.0, 45.0), -1), seed=0)
    write_tcp_route(b, tcp_frames(0.0, 0.0, 1.0, 2.0, math.pi / 2, (-3.0, 10.0), 1), seed=10)
    return a, b


def pack_tcp_town(town: Path, routes: list[Path], relative_to: Path, n_future: int = 4) -> Path:
    """A packed_data.npy as TCP's packer writes it: dict of lists, x/y swapped."""
    keys = (
        "front_img input_x input_y input_theta speed x_target y_target target_command action "
        "action_mu action_sigma feature value only_ap_brake future_x future_y future_theta "
        "future_action future_action_mu future_action_sigma future_feature "
        "future_only_ap_brake"
    ).split()
    data = {k: [] for k in keys}
    for route in routes:
        n = len(os.listdir(route / "measurements"))
        meas = [json.loads((route / "measurements" / f"{k:04d}.json").read_text()) for k in range(n)]
        sup = [tcp_supervision(k) for k in range(n)]
        for i in range(n - n_future):
            m, s = meas[i], sup[i]
            data["front_img"].append([str((route / "rgb" / f"{i:04d}.png").relative_to(relative_to))])
            data["input_x"].append(m["y"])
            data["input_y"].append(m["x"])
            data["input_theta"].append(m["theta"])
            data["speed"].append(m["speed"])
            data["x_target"].append(m["y_target"])
            data["y_target"].append(m["x_target"])
            data["target_command"].append(m["target_command"])
            data["action"].append(s["action"])
            data["action_mu"].append(s["action_mu"])
            data["action_sigma"].append(s["action_sigma"])
            data["feature"].append(s["features"])
            data["value"].append(s["value"])
            data["only_ap_brake"].append(s["only_ap_brake"])
            fut = range(i + 1, i + 1 + n_future)
            data["future_x"].append([meas[j]["y"] for j in fut])
            data["future_y"].append([meas[j]["x"] for j in fut])
            data["future_theta"].append([meas[j]["theta"] for j in fut])
            for key, skey in (
                ("future_action", "action"),
                ("future_action_mu", "action_mu"),
                ("future_action_sigma", "action_sigma"),
                ("future_feature", "features"),
                ("future_only_ap_brake", "only_ap_brake"),
            ):
                data[key].append([sup[j][skey] for j in fut])
    path = town / "packed_data.npy"
    np.save(path, data, allow_pickle=True)
    return path


# ----------------------------------------------------------------------------------------------
# raw TCP folders


def test_tcp_folders_give_hand_computed_ego_targets(tmp_path):
    a, b = make_tcp_town(tmp_path)
    ds = DrivingDataset(tmp_path, CFG, train=False)
    assert len(ds) == 4  # 6 frames, 4 futures needed -> 2 per route
    assert [ds.describe(i) for i in range(4)] == [
        f"{a} frame 0000",
        f"{a} frame 0001",
        f"{b} frame 0000",
        f"{b} frame 0001",
    ]
    s = ds[0]  # north-bound: 2 m north, 1 m east per frame
    assert set(s) == set(SAMPLE_KEYS)
    np.testing.assert_allclose(s["waypoints"].numpy(), [[2, -1], [4, -2], [6, -3], [8, -4]], atol=1e-5)
    np.testing.assert_allclose(s["target_point"].numpy(), [10, 5], atol=1e-5)  # 10 N, 5 W
    assert s["command"].tolist() == [0, 0, 0, 1, 0, 0]  # VOID -> LANEFOLLOW
    np.testing.assert_allclose(ds[1]["target_point"].numpy(), [8, 6], atol=1e-5)
    s = ds[2]  # east-bound: 1 m north, 2 m east per frame
    np.testing.assert_allclose(s["waypoints"].numpy(), [[2, 1], [4, 2], [6, 3], [8, 4]], atol=1e-5)
    np.testing.assert_allclose(s["target_point"].numpy(), [10, -3], atol=1e-5)  # 10 E, 3 S
    assert s["command"].tolist() == [1, 0, 0, 0, 0, 0]  # LEFT


def test_tcp_folders_give_images_and_supervision_exactly(tmp_path):
    make_tcp_town(tmp_path)
    s = DrivingDataset(tmp_path, CFG, train=False)[0]
    np.testing.assert_array_equal(s["main"].numpy(), image_for(0)[:, 48:112].transpose(2, 0, 1) / np.float32(255))
    assert s["speed"].tolist() == [pytest.approx(3.0 / 12.0)]
    assert s["speed_target"].tolist() == s["speed"].tolist()
    np.testing.assert_allclose(s["action"].numpy(), [0.0, -0.2, 0.0])
    # frame 0 has only_ap_brake: the acc Beta target becomes Beta(0.8, 5.5); steer kept
    assert s["only_ap_brake"].item() == 1.0 and s["has_dist"].item() == 1.0
    np.testing.assert_allclose(s["action_alpha"].numpy(), [0.8, 3.0])
    np.testing.assert_allclose(s["action_beta"].numpy(), [5.5, 4.0])
    np.testing.assert_allclose(s["feature"].numpy(), np.arange(256) / 256.0, rtol=1e-6)
    assert s["has_feature"].item() == 1.0 and s["value"].item() == 0.0
    # futures: frames 1..4
    np.testing.assert_allclose(s["future_action"][:, 0].numpy(), [0.1, 0.2, 0.3, 0.4], rtol=1e-6)
    np.testing.assert_allclose(s["future_alpha"][:, 0].numpy(), [3, 4, 5, 6])
    np.testing.assert_allclose(s["future_beta"][:, 1].numpy(), [5, 6, 7, 8])
    np.testing.assert_allclose(s["future_feature"][2].numpy(), np.arange(256) * 4 / 256.0, rtol=1e-6)
    assert s["future_only_ap_brake"].tolist() == [0, 0, 0, 0]
    assert s["future_action"].shape == (4, 3) and s["future_feature"].shape == (4, 256)


def test_nan_compass_is_taken_as_north(tmp_path):
    frames = tcp_frames(0.0, 0.0, 2.0, 1.0, float("nan"), (5.0, 0.0), 4)
    write_tcp_route(tmp_path / "r", frames)
    s = DrivingDataset(tmp_path, CFG, train=False)[0]
    np.testing.assert_allclose(s["waypoints"][0].numpy(), [2, -1], atol=1e-6)


@pytest.mark.parametrize("relative_to", ["town", "root"])
def test_packed_index_gives_the_same_samples_as_the_folders(tmp_path, relative_to):
    a, b = make_tcp_town(tmp_path)
    town = tmp_path / "town01"
    packed = pack_tcp_town(town, [a, b], town if relative_to == "town" else tmp_path)
    from_folders = DrivingDataset(town, CFG, train=False)
    from_packed = DrivingDataset(packed, CFG, train=False)
    assert len(from_packed) == len(from_folders) == 4
    for i in range(4):
        f, p = from_folders[i], from_packed[i]
        for key in SAMPLE_KEYS:
            np.testing.assert_allclose(p[key].numpy(), f[key].numpy(), atol=1e-5, err_msg=key)
        for source in (from_packed.source, from_folders.source):  # what stationary_subsample reads
            speed, action = source.state(i)
            assert speed == pytest.approx(from_folders.raw(i).ego.speed)
            np.testing.assert_allclose(action, from_folders.raw(i).supervision.action, atol=1e-6)
    np.testing.assert_allclose(from_packed[2]["waypoints"].numpy(), [[2, 1], [4, 2], [6, 3], [8, 4]], atol=1e-5)


def test_waypoint_stride_takes_every_kth_future_frame_in_folders_and_packed(tmp_path):
    route = tmp_path / "town01" / "r"
    write_tcp_route(route, tcp_frames(100.0, 50.0, 2.0, 1.0, 0.0, (110.0, 45.0), -1, n=10))
    cfg = copy.deepcopy(CFG)
    cfg.data.waypoint_stride = 2
    folders = DrivingDataset(tmp_path, cfg, train=False)
    assert len(folders) == 10 - 8  # 4 waypoints x stride 2 future frames
    s = folders[1]  # frame 1: waypoints at frames 3, 5, 7, 9
    np.testing.assert_allclose(s["waypoints"].numpy(), [[4, -2], [8, -4], [12, -6], [16, -8]], atol=1e-5)
    np.testing.assert_allclose(s["future_action"][:, 0].numpy(), [0.3, 0.5, 0.7, 0.9], rtol=1e-6)
    packed = DrivingDataset(
        pack_tcp_town(tmp_path / "town01", [route], tmp_path / "town01", n_future=8), cfg, train=False
    )
    assert len(packed) == 2
    for key in SAMPLE_KEYS:
        np.testing.assert_allclose(packed[1][key].numpy(), s[key].numpy(), atol=1e-5, err_msg=key)
    short = DrivingDataset(
        pack_tcp_town(tmp_path / "town01", [route], tmp_path / "town01", n_future=4), cfg, train=False
    )
    with pytest.raises(DataError, match=r"future_x\[0\]: has 4 steps, need 8 \(data.waypoint_stride 2\)"):
        short[0]


def test_folder_frames_are_parsed_once_and_read_back_unchanged(tmp_path, monkeypatch):
    import efficientfuser.data.sources as sources

    route = tmp_path / "town01" / "r"
    write_tcp_route(route, tcp_frames(100.0, 50.0, 2.0, 1.0, 0.0, (110.0, 45.0), -1, n=10))
    fresh = [DrivingDataset(tmp_path, CFG, train=False)[i] for i in range(6)]
    parsed = {"measurement": 0, "supervision": 0}

    def counting(name, read):
        def wrapper(*args):
            parsed[name] += 1
            return read(*args)

        return wrapper

    monkeypatch.setattr(sources, "read_measurement", counting("measurement", sources.read_measurement))
    monkeypatch.setattr(sources, "read_supervision", counting("supervision", sources.read_supervision))
    ds = DrivingDataset(tmp_path, CFG, train=False)
    assert len(ds) == 6  # 10 frames, 4 waypoints
    for _ in range(2):  # two epochs
        for i in range(len(ds)):
            for key in SAMPLE_KEYS:
                np.testing.assert_array_equal(ds[i][key].numpy(), fresh[i][key].numpy(), err_msg=key)
    assert parsed == {"measurement": 10, "supervision": 10}  # each frame once, not 2 x 6 x 5


def test_standing_frames_are_thinned_for_training_only(tmp_path):
    frames = tcp_frames(0.0, 0.0, 0.0, 0.0, 0.0, (10.0, 0.0), 4, n=14)
    for k, f in enumerate(frames):
        f["speed"] = 0.0 if k < 8 else 3.0
    route = tmp_path / "r"
    write_tcp_route(route, frames)
    for k in range(8):  # standing, braking; frame 5 moves off
        sup = tcp_supervision(k) | {
            "action": np.array([0.5 if k == 5 else 0.0, 0.0, 0.0 if k == 5 else 1.0], np.float32)
        }
        np.save(route / "supervision" / f"{k:04d}.npy", sup, allow_pickle=True)
    cfg = copy.deepcopy(CFG)
    cfg.data.stationary_keep = 0.25
    train, full = DrivingDataset(tmp_path, cfg, train=True), DrivingDataset(tmp_path, cfg, train=False)
    assert len(full) == 10  # 14 frames, 4 futures
    # standing + braking: frames 0 1 2 3 4 6 7 -> every 4th kept (0 and 4); 5, 8, 9 always
    assert [train.describe(i)[-4:] for i in range(len(train))] == ["0000", "0004", "0005", "0008", "0009"]
    assert train.raw(2).supervision.action[0] == pytest.approx(0.5)
    with pytest.raises(Exception, match="stationary_keep"):
        config_from_dict({"data": {"stationary_keep": 0.0}})


def test_route_weights_follow_the_first_matching_glob_in_folders_and_packed(tmp_path, caplog):
    a, b = make_tcp_town(tmp_path)  # town01/routes_a, town01/sub/routes_b
    town = tmp_path / "town01"
    cfg = copy.deepcopy(CFG)
    cfg.data.weights = {"sub/*": 3.0, "routes_*": 0.5, "nothing*": 2.0}
    with caplog.at_level("WARNING"):
        folders = DrivingDataset(town, cfg, train=True)
    assert folders.weights.tolist() == [0.5, 0.5, 3.0, 3.0]  # `*` crosses `/`: first match wins
    assert "'nothing*' matches no route folder" in caplog.text
    packed = DrivingDataset(pack_tcp_town(town, [a, b], town), cfg, train=True)
    assert [packed.source.route_name(i) for i in range(4)] == ["routes_a", "routes_a", "sub/routes_b", "sub/routes_b"]
    assert packed.weights.tolist() == folders.weights.tolist()
    assert DrivingDataset(town, cfg, train=False).weights is None  # evaluation: every sample once
    cfg.data.weights = {"nothing*": 2.0}
    assert DrivingDataset(town, cfg, train=True).weights is None  # all 1: the plain sampler
    cfg.data.weights = {"*": 0.0}
    with pytest.raises(DataError, match="data.weights: every sample has weight 0"):
        DrivingDataset(town, cfg, train=True)
    with pytest.raises(Exception, match=r"data.weights\['sub/\*'\]: must be a number >= 0, got -1"):
        config_from_dict({"data": {"weights": {"sub/*": -1}}})
    with pytest.raises(Exception, match=r"data.weights: must be a mapping of glob -> weight"):
        config_from_dict({"data": {"weights": ["sub/*"]}})


def test_packed_index_reports_a_missing_key(tmp_path):
    a, b = make_tcp_town(tmp_path)
    packed = pack_tcp_town(tmp_path / "town01", [a], tmp_path / "town01")
    data = load_npy(packed)
    del data["input_theta"]
    np.save(packed, data, allow_pickle=True)
    with pytest.raises(DataError, match="packed_data.npy: input_theta: missing key"):
        DrivingDataset(packed, CFG, train=False)


# ----------------------------------------------------------------------------------------------
# pickles


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_with_the_file_named(tmp_path):
    make_tcp_town(tmp_path)
    marker = tmp_path / "pwned"
    bad = tmp_path / "town01" / "routes_a" / "supervision" / "0000.npy"
    np.save(bad, {"action": _Evil(marker)}, allow_pickle=True)
    with pytest.raises(DataError) as err:
        DrivingDataset(tmp_path, CFG, train=False)[0]
    assert str(bad) in str(err.value) and "system" in str(err.value)
    assert err.value.kind == "unsafe_pickle"
    assert not marker.exists()
    packed = tmp_path / "packed_data.npy"
    np.save(packed, {"front_img": [_Evil(marker)]}, allow_pickle=True)
    with pytest.raises(DataError, match=str(packed)):
        DrivingDataset(packed, CFG, train=False)
    assert not marker.exists()


def test_plain_numpy_pickles_are_read(tmp_path):
    value = {
        "a": np.arange(3, dtype=np.int16),
        "b": np.float64(2.5),
        "c": [1, 2.0, None, "x"],
        "d": (True, False),
        "e": np.array(["s"]),
        "f": {"g": np.zeros((2, 2), np.float32)},
    }
    np.save(tmp_path / "v.npy", value, allow_pickle=True)
    back = load_npy(tmp_path / "v.npy")
    assert back["a"].tolist() == [0, 1, 2] and back["a"].dtype == np.int16
    assert back["b"] == 2.5 and back["c"] == [1, 2.0, None, "x"] and back["d"] == (True, False)
    assert back["f"]["g"].shape == (2, 2)
    np.save(tmp_path / "plain.npy", np.ones((2, 3)))
    assert load_npy(tmp_path / "plain.npy").shape == (2, 3)


# ----------------------------------------------------------------------------------------------
# writer


def test_writer_round_trip_is_exact(tmp_path):
    meas = [
        {
            "x": 1.0 + k,
            "y": -2.0,
            "theta": 0.25,
            "speed": 4.0,
            "x_target": 30.0,
            "y_target": 1.0,
            "target_command": 3,
            "command": 3,
            "should_brake": 0,
        }
        for k in range(6)
    ]
    sups = [
        {
            "action": np.array([0.3, 0.1 * k, 0.0]),
            "action_mu": np.array([1.5, 2.0]),
            "action_sigma": np.array([2.5, 3.0]),
            "features": np.full(256, k, np.float32),
            "only_ap_brake": False,
            "value": 0.75,
        }
        for k in range(6)
    ]
    with EpisodeWriter(tmp_path, "ep0") as w:
        for k in range(6):
            assert w.add(image_for(k), meas[k], sups[k]) == k
        assert find_routes(tmp_path) == []  # not visible before close
    route = tmp_path / "ep0"
    assert find_routes(tmp_path) == [route]
    for k in range(6):
        np.testing.assert_array_equal(read_rgb(route / "rgb" / f"{k:04d}.png", HW), image_for(k))
        assert json.loads((route / "measurements" / f"{k:04d}.json").read_text()) == meas[k]
        m = read_measurement(route / "measurements" / f"{k:04d}.json")
        assert (m.north, m.east, m.theta, m.command) == (1.0 + k, -2.0, 0.25, 3)
        sup = read_supervision(route / "supervision" / f"{k:04d}.npz", 256)
        np.testing.assert_allclose(sup.action, [0.3, 0.1 * k, 0.0], rtol=1e-6)
        assert sup.alpha.tolist() == [1.5, 2.0] and sup.beta.tolist() == [2.5, 3.0]
        assert sup.feature.tolist() == [float(k)] * 256 and sup.value == 0.75
    s = DrivingDataset(tmp_path, CFG, train=False)[1]
    np.testing.assert_allclose(s["waypoints"][:, 0].numpy(), np.cos(0.25) * np.arange(1, 5), rtol=1e-5)


def test_writer_focus_camera_is_used(tmp_path):
    meas = {"x": 0.0, "y": 0.0, "theta": 0.0, "speed": 0.0, "x_target": 1.0, "y_target": 0.0, "target_command": 4}
    focus = np.zeros((32, 32, 3), np.uint8)
    focus[..., 0] = 250
    with EpisodeWriter(tmp_path, "ep") as w:
        for k in range(5):
            w.add(image_for(k), meas, {"action": [0, 0, 1]}, focus_rgb=focus)
    with_camera = copy.deepcopy(CFG)
    with_camera.agent.focus_camera = True
    s = DrivingDataset(tmp_path, with_camera, train=False)[0]
    np.testing.assert_allclose(s["focus"][0].numpy(), 250 / 255.0, atol=1e-6)
    cut = DrivingDataset(tmp_path, CFG, train=False)[0]  # no focus camera: cut from the front
    assert not np.allclose(cut["focus"][0].numpy(), 250 / 255.0)
    assert s["has_dist"].item() == 0.0 and s["has_feature"].item() == 0.0
    assert s["feature"].abs().sum().item() == 0.0 and s["action_alpha"].tolist() == [1.0, 1.0]


def test_crash_inside_the_writer_leaves_no_route(tmp_path):
    make_synthetic_dataset(tmp_path, 1, 6, CFG)
    with pytest.raises(RuntimeError, match="simulator died"):
        with EpisodeWriter(tmp_path, "crashed") as w:
            for k in range(3):
                w.add(
                    image_for(k),
                    {"x": 0, "y": 0, "theta": 0, "speed": 0, "x_target": 0, "y_target": 0, "target_command": 4},
                    {"action": [0, 0, 0]},
                )
            raise RuntimeError("simulator died")
    assert [p.name for p in find_routes(tmp_path)] == ["route_000"]
    assert not (tmp_path / "crashed").exists()
    # a hard crash leaves a hidden partial folder: the reader does not take it
    EpisodeWriter(tmp_path, "killed").add(
        image_for(0),
        {"x": 0, "y": 0, "theta": 0, "speed": 0, "x_target": 0, "y_target": 0, "target_command": 4},
        {"action": [0, 0, 0]},
    )
    assert (tmp_path / ".partial-killed" / "measurements" / "0000.json").exists()
    assert [p.name for p in find_routes(tmp_path)] == ["route_000"]
    assert len(DrivingDataset(tmp_path, CFG, train=False)) == 2


# ----------------------------------------------------------------------------------------------
# augmentation


def test_augmentation_is_deterministic_and_train_only(tmp_path):
    make_synthetic_dataset(tmp_path, 1, 8, CFG)
    val = DrivingDataset(tmp_path, CFG, train=False)
    train = DrivingDataset(tmp_path, CFG, train=True)
    again = DrivingDataset(tmp_path, CFG, train=True)
    plain = val[2]["main"]
    np.testing.assert_array_equal(plain.numpy(), val[2]["main"].numpy())  # val: no jitter
    raw = val.raw(2)
    np.testing.assert_array_equal(plain.numpy(), read_rgb(raw.image)[:, 48:112].transpose(2, 0, 1) / np.float32(255))
    t = train[2]["main"]
    assert (t - plain).abs().max().item() > 0.01  # train differs
    np.testing.assert_array_equal(t.numpy(), again[2]["main"].numpy())  # same seed/epoch/index
    train.set_epoch(1)
    assert (train[2]["main"] - t).abs().max().item() > 0.001  # another epoch
    again.set_epoch(1)
    np.testing.assert_array_equal(train[2]["main"].numpy(), again[2]["main"].numpy())
    assert (train[2]["main"] - train[3]["main"]).abs().max().item() > 0  # another index
    for key in SAMPLE_KEYS:  # labels untouched
        if key not in ("main", "focus"):
            np.testing.assert_array_equal(train[2][key].numpy(), val[2][key].numpy(), err_msg=key)
    off = config_from_dict({**CFG.to_dict(), "data": {**CFG.to_dict()["data"], "augment": False}})
    np.testing.assert_array_equal(DrivingDataset(tmp_path, off, train=True)[2]["main"].numpy(), plain.numpy())


# ----------------------------------------------------------------------------------------------
# commands


def test_inspect_json_reports_ego_values(tmp_path, capsys, monkeypatch):
    make_tcp_town(tmp_path)
    monkeypatch.setattr("efficientfuser.data.commands.command_config", lambda c, s: CFG)
    assert inspect_command(tmp_path, index=2, json=True) == 0
    info = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(info["waypoints"], [[2, 1], [4, 2], [6, 3], [8, 4]], atol=1e-5)
    np.testing.assert_allclose(info["target_point"], [10, -3], atol=1e-5)
    assert info["command"] == 0 and info["speed"] == 3.0
    assert info["main_shape"] == [3, 64, 64] and info["focus_shape"] == [3, 64, 64]


def test_check_clean_dataset_and_cli(tmp_path, capsys):
    make_synthetic_dataset(tmp_path, 2, 6, CFG)
    from efficientfuser.cli import main

    sets = ["--set", "model.main_size=[64,64]", "model.focus_size=[64,64]", "data.camera_size=[64,160]"]
    assert main(["data", "check", str(tmp_path), "--json"] + sets) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and report["routes"] == 2 and report["frames"] == 12 and report["samples"] == 4
    assert main(["data", "check", str(tmp_path)]) == 1  # default camera 256x900: wrong size
    assert "image_size: 12" in capsys.readouterr().out


def test_throughput_measures_samples(tmp_path):
    make_synthetic_dataset(tmp_path, 2, 9, CFG)
    result = measure_throughput(tmp_path, CFG, workers=0, batch_size=4, batches=3)
    assert result["samples"] == 12 and result["dataset_size"] == 10 and result["samples_per_s"] > 0
