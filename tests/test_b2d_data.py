"""Bench2Drive route folders: read into the same samples as TCP's layout, checked and inspected."""

from __future__ import annotations

import gzip
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from efficientfuser.cli import main
from efficientfuser.config import config_from_dict, load_config
from efficientfuser.data.bench2drive import ACTIONS, action_of, read_split, split_file
from efficientfuser.data.dataset import DrivingDataset
from efficientfuser.data.errors import DataError
from efficientfuser.data.sources import Bench2DriveSource, open_source
from tests.test_data import write_tcp_route

FEATURE_DIM = 1536
B2D = {"model.feature_dim": FEATURE_DIM, "data.waypoint_stride": 5, "data.camera_size": [900, 1600]}
CFG = config_from_dict(
    {
        "model": {"main_size": [64, 64], "focus_size": [64, 64], "feature_dim": FEATURE_DIM},
        "data": {"camera_size": [900, 1600], "waypoint_stride": 5},
    }
)
SETS = ["--set"] + [f"{k}={json.dumps(v)}" for k, v in B2D.items()] + ["model.main_size=[64,64]"]
N = 32  # anno frames: 31 read (the last dropped), 31 - 20 = 11 samples at stride 5
X0, Y0 = 100.0, 200.0  # CARLA world metres (x east, y south)


def _front_jpeg() -> bytes:
    """One 1600x900 JPEG (Bench2Drive's camera size), quality 20 as Bench2Drive writes them."""
    yy, xx = np.mgrid[0:900, 0:1600]
    rgb = np.stack([xx * 255 // 1599, yy * 255 // 899, np.full_like(xx, 90)], axis=-1).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=20)
    return buf.getvalue()


JPEG = _front_jpeg()


def north_then_east(f: int) -> tuple[float, float, float]:
    """CARLA (x, y, compass) of frame f: 1 m a frame north (-y) up to frame 10, then east (+x)."""
    if f <= 10:
        return X0, Y0 - f, 0.0 if f < 10 else math.pi / 2
    return X0 + (f - 10), Y0 - 10, math.pi / 2


def anno_of(f: int, motion=north_then_east, command: int = -1) -> dict:
    x, y, theta = motion(f)
    return {
        "x": x,
        "y": y,
        "theta": theta,
        "speed": 10.0 + f,
        "x_target": X0 + 30.0,
        "y_target": Y0 - 40.0,
        "next_command": command,
        "only_ap_brake": f == 2,
        "throttle": 0.5,
        "steer": 0.0,
        "brake": 0.0,
        "bounding_boxes": [{"class": "ego_vehicle", "extent": [2.4, 1.0, 0.8]}],
    }


def write_anno(route: Path, f: int, anno: dict) -> Path:
    path = route / "anno" / f"{f:05d}.json.gz"
    with gzip.open(path, "wt", encoding="utf-8") as g:
        json.dump(anno, g, indent=4)
    return path


def write_b2d_route(route: Path, n: int = N, motion=north_then_east, command: int = -1) -> Path:
    """A route folder as Bench2Drive's collector writes it: the expert file of frame f is
    written with anno frame f + 1, named f (frame 0's, named -0001, holds what frame 0 saw)."""
    for sub in ("anno", "camera/rgb_front", "camera/rgb_front_left", "expert_assessment"):
        (route / sub).mkdir(parents=True, exist_ok=True)
    for f in range(n):
        write_anno(route, f, anno_of(f, motion, command))
        (route / "camera" / "rgb_front" / f"{f:05d}.jpg").write_bytes(JPEG)
        (route / "camera" / "rgb_front_left" / f"{f:05d}.jpg").write_bytes(JPEG)
        seen = f  # what the expert saw while anno frame f was saved: value f, action index f % 39
        arr = np.concatenate([np.full(FEATURE_DIM, f / 100.0), [float(seen), float(f % len(ACTIONS))]])
        np.savez(route / "expert_assessment" / f"{f - 1:05d}.npz", arr.astype(np.float32))
    return route


# ----------------------------------------------------------------------------------------------
# samples


def test_frames_pair_with_the_expert_file_of_their_number_and_the_last_is_dropped(tmp_path):
    route = write_b2d_route(tmp_path / "Accident_Town12_Route1_Weather3")
    assert (route / "expert_assessment" / "-0001.npz").is_file()
    ds = DrivingDataset(tmp_path, CFG, train=False)
    assert isinstance(ds.source, Bench2DriveSource)
    assert len(ds) == 11  # frames 0..30 read, each needs 20 later ones
    assert ds.describe(0) == f"{route} frame 00000" and ds.describe(10) == f"{route} frame 00010"
    assert ds.route_name(0) == "Accident_Town12_Route1_Weather3"
    s = ds[0]
    # anno frame 0 takes expert_assessment/00000.npz, written with anno frame 1
    assert s["value"].item() == 1.0 and s["has_value"].item() == 1.0
    np.testing.assert_allclose(s["feature"].numpy(), np.full(FEATURE_DIM, 0.01), rtol=1e-6)
    np.testing.assert_allclose(s["action"].numpy(), ACTIONS[1])
    np.testing.assert_allclose(s["future_action"].numpy(), [ACTIONS[6], ACTIONS[11], ACTIONS[16], ACTIONS[21]])
    np.testing.assert_allclose(s["future_feature"][:, 0].numpy(), [0.06, 0.11, 0.16, 0.21], rtol=1e-6)
    assert s["has_dist"].item() == 0.0 and s["future_has_dist"].tolist() == [0, 0, 0, 0]
    assert ds[2]["only_ap_brake"].item() == 1.0 and s["only_ap_brake"].item() == 0.0
    assert s["speed"].tolist() == [pytest.approx(10.0 / 12.0)]
    raw = ds.raw(0)
    assert raw.image == route / "camera" / "rgb_front" / "00000.jpg" and raw.focus_image is None


def test_north_then_east_gives_the_ego_frame_of_tcp_layout(tmp_path):
    write_b2d_route(tmp_path / "b2d" / "Accident_Town12_Route1_Weather3")
    b2d = DrivingDataset(tmp_path / "b2d", CFG, train=False)
    s = b2d[0]  # heading north at frame 0; frames 5, 10 north, 15, 20 after the turn east
    np.testing.assert_allclose(s["waypoints"].numpy(), [[5, 0], [10, 0], [10, -5], [10, -10]], atol=1e-5)
    np.testing.assert_allclose(s["target_point"].numpy(), [40, -30], atol=1e-5)  # 40 m N, 30 m E
    s = b2d[10]  # heading east at frame 10
    np.testing.assert_allclose(s["waypoints"].numpy(), [[5, 0], [10, 0], [15, 0], [20, 0]], atol=1e-5)
    np.testing.assert_allclose(s["target_point"].numpy(), [30, 30], atol=1e-5)  # 30 m E, 30 m N
    # the same motion in TCP's layout (x north, y east) gives the same targets
    frames = []
    for f in range(N - 1):
        x, y, theta = north_then_east(f)
        target = {"x_target": -(Y0 - 40.0), "y_target": X0 + 30.0, "target_command": -1}
        frames.append({"x": -y, "y": x, "theta": theta, "speed": 10.0 + f, **target})
    write_tcp_route(tmp_path / "tcp" / "route", frames)
    tcp_cfg = config_from_dict(
        {
            "model": {"main_size": [64, 64], "focus_size": [64, 64]},
            "data": {"camera_size": [64, 160], "waypoint_stride": 5},
        }
    )
    tcp = DrivingDataset(tmp_path / "tcp", tcp_cfg, train=False)
    assert len(tcp) == len(b2d)
    for i in range(len(tcp)):
        for key in ("waypoints", "target_point", "command", "speed"):
            np.testing.assert_allclose(b2d[i][key].numpy(), tcp[i][key].numpy(), atol=1e-5, err_msg=key)


def test_ego_frame_agrees_with_bench2drive_tcps_own_transform(tmp_path):
    """TCP's Bench2Drive loader: yaw = compass - pi/2, R = [[cos, sin], [-sin, cos]],
    local = R (p - ego) in CARLA x, y is (forward, right); the ego frame is (forward, left)."""

    def oblique(f: int) -> tuple[float, float, float]:
        return X0 + 0.7 * f + 0.01 * f * f, Y0 - 0.4 * f, 0.3 + 0.02 * f

    write_b2d_route(tmp_path / "r", motion=oblique)
    ds = DrivingDataset(tmp_path, CFG, train=False)
    for i in (0, 7):
        x0, y0, compass = oblique(i)
        yaw = compass - math.pi / 2
        rot = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]])
        future = np.array([oblique(i + 5 * k)[:2] for k in range(1, 5)])
        local = (rot @ (future - [x0, y0]).T).T
        np.testing.assert_allclose(ds[i]["waypoints"].numpy(), local * [1, -1], atol=1e-4)
        target = rot @ np.array([X0 + 30.0 - x0, Y0 - 40.0 - y0])
        np.testing.assert_allclose(ds[i]["target_point"].numpy(), target * [1, -1], atol=1e-4)


def test_a_nan_or_null_compass_is_taken_as_north(tmp_path):
    def east_unknown(f: int) -> tuple[float, float, float]:
        return X0 + f, Y0, math.nan  # driving east, no compass

    route = write_b2d_route(tmp_path / "r", motion=east_unknown)
    anno = anno_of(0, east_unknown) | {"theta": None}
    write_anno(route, 0, anno)
    ds = DrivingDataset(tmp_path, CFG, train=False)
    assert ds.raw(0).ego.theta == 0.0 and ds.raw(1).ego.theta == 0.0
    np.testing.assert_allclose(ds[0]["waypoints"].numpy(), [[0, -5], [0, -10], [0, -15], [0, -20]], atol=1e-5)


@pytest.mark.parametrize("command, index", [(-1, 3), (1, 0), (2, 1), (3, 2), (4, 3), (5, 4), (6, 5)])
def test_next_command_is_mapped_as_tcp_maps_it(tmp_path, command, index):
    write_b2d_route(tmp_path / "r", command=command)
    s = DrivingDataset(tmp_path, CFG, train=False)[0]
    assert s["command"].tolist() == [1.0 if k == index else 0.0 for k in range(6)]


def test_an_unknown_command_or_a_null_speed_is_one_line_naming_the_file(tmp_path):
    route = write_b2d_route(tmp_path / "r")
    path = write_anno(route, 0, anno_of(0) | {"next_command": 7})
    ds = DrivingDataset(tmp_path, CFG, train=False)
    with pytest.raises(DataError, match=rf"^{path}: next_command: must be a RoadOption value in "):
        ds[0]
    write_anno(route, 0, anno_of(0) | {"speed": None})
    with pytest.raises(DataError, match=rf"^{path}: speed: null \(no speedometer reading in this frame\)$"):
        DrivingDataset(tmp_path, CFG, train=False)[0]


def test_the_action_table_is_bench2drive_tcps():
    assert len(ACTIONS) == 39
    assert action_of(0, "f").tolist() == [0.0, 0.0, 1.0]  # brake
    assert action_of(1, "f").tolist() == pytest.approx([0.7, -0.5, 0.0])
    assert action_of(20.0, "f").tolist() == pytest.approx([0.3, 0.7, 0.0])
    assert action_of(25, "f").tolist() == [1.0, 0.0, 0.0]
    assert action_of(29, "f").tolist() == [0.0, 1.0, 0.0]
    assert action_of(38, "f").tolist() == pytest.approx([0.5, 0.5, 0.0])  # a reverse action there
    for bad in (39, -1, 2.5, float("nan")):
        with pytest.raises(DataError, match=r"^f: action index: must be an integer in \[0, 38\]"):
            action_of(bad, "f")


def test_a_feature_of_another_length_names_the_field(tmp_path):
    write_b2d_route(tmp_path / "r")
    cfg = config_from_dict({"data": {"camera_size": [900, 1600], "waypoint_stride": 5}})  # feature_dim 256
    with pytest.raises(DataError, match=r"00000.npz: arr_0: holds a feature of 1536 numbers, model.feature_dim is 256"):
        DrivingDataset(tmp_path, cfg, train=False)[0]


# ----------------------------------------------------------------------------------------------
# layouts and lists


def test_a_folder_of_both_layouts_is_refused_in_one_line(tmp_path, capsys):
    write_b2d_route(tmp_path / "Accident_Town12_Route1_Weather3", n=3)
    write_tcp_route(tmp_path / "town01" / "route", [{"x": 0, "y": 0, "theta": 0, "speed": 0}])
    with pytest.raises(DataError, match=r"holds both TCP route folders \(measurements/, e.g. .*town01/route\) and "):
        open_source(tmp_path, CFG)
    assert main(["data", "inspect", str(tmp_path)] + SETS) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {tmp_path}: holds both TCP route folders")
    # each as a root of its own is no mix
    assert isinstance(open_source(tmp_path / "Accident_Town12_Route1_Weather3", CFG), Bench2DriveSource)


def test_the_base_split_lists_are_route_folder_names_read_as_list_files(tmp_path, capsys):
    train, val = read_split("train"), read_split("val")
    assert len(train) == 950 and len(val) == 50 and not set(train) & set(val)
    assert "StaticCutIn_Town05_Route226_Weather18" in val and "AccidentTwoWays_Town12_Route1102_Weather10" in train
    assert split_file("val").read_text().startswith("# Bench2Drive Base set, validation split")
    names = val[:2]
    for name in names:
        write_b2d_route(tmp_path / name, n=23)  # 22 frames read: 2 samples each
    (tmp_path / "val.txt").write_text("# two of the validation routes\n" + "\n".join(names) + "\n")
    ds = DrivingDataset(tmp_path / "val.txt", CFG, train=False)
    assert len(ds) == 4 and [ds.route_name(i) for i in (0, 2)] == names
    assert main(["data", "check", str(tmp_path / "val.txt"), "--json", "--no-decode-images"] + SETS) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["routes"] == 2 and report["frames"] == 44 and report["samples"] == 4


# ----------------------------------------------------------------------------------------------
# commands


def test_data_check_reports_routes_towns_and_problems(tmp_path, capsys):
    a = write_b2d_route(tmp_path / "v1" / "Accident_Town12_Route1_Weather3")
    b = write_b2d_route(tmp_path / "v1" / "HardBreakRoute_Town10HD_Route7_Weather2", n=26)
    assert main(["data", "check", str(tmp_path), "--json"] + SETS) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["ok"] and report["source"] == "bench2drive" and report["warnings"] == []
    assert (report["routes"], report["frames"], report["samples"]) == (2, 31 + 25, 11 + 5)
    assert report["towns"] == {"Town10HD": 25, "Town12": 31}
    # a missing image, an anno that is not gzip'd JSON, a missing expert file, a NaN compass
    (a / "camera" / "rgb_front" / "00002.jpg").unlink()
    bad = a / "anno" / "00003.json.gz"
    bad.write_text(json.dumps(anno_of(3)))  # plain JSON under the .gz name
    (b / "expert_assessment" / "00004.npz").unlink()
    write_anno(b, 6, anno_of(6) | {"theta": float("nan")})
    assert main(["data", "check", str(tmp_path), "--json"] + SETS) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["counts"] == {"missing_file": 2, "unreadable_file": 1}
    paths = {p["path"]: p["kind"] for p in report["problems"]}
    assert paths == {
        str(a / "camera" / "rgb_front" / "00002.jpg"): "missing_file",
        str(bad): "unreadable_file",
        str(b / "expert_assessment" / "00004.npz"): "missing_file",
    }
    assert report["warnings"] == [
        f"{b / 'anno'}: theta is NaN or null in 1 of 25 frames (first 00006): taken as 0 (north), "
        "as Bench2Drive's TCP does"
    ]
    assert main(["data", "check", str(tmp_path)] + SETS) == 1
    out, err = capsys.readouterr()
    assert "bench2drive, 2 routes, 56 frames, 16 samples" in out and "Town10HD: 1 routes, 25 frames" in out
    assert err.startswith("warning: ") and "theta is NaN" in err


def test_data_inspect_and_a_bad_anno_in_one_line(tmp_path, capsys):
    route = write_b2d_route(tmp_path / "Accident_Town12_Route1_Weather3")
    assert main(["data", "inspect", str(tmp_path), "--index", "10", "--json"] + SETS) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["sample"] == f"{route} frame 00010" and info["image"].endswith("rgb_front/00010.jpg")
    np.testing.assert_allclose(info["waypoints"], [[5, 0], [10, 0], [15, 0], [20, 0]], atol=1e-5)
    assert info["road_option"] == -1 and info["command_name"] == "LANEFOLLOW"
    assert info["global"]["north"] == -(Y0 - 10) and info["global"]["east"] == X0
    assert info["main_shape"] == [3, 64, 64] and info["has_feature"] and not info["has_dist"]
    bad = route / "anno" / "00005.json.gz"
    bad.write_bytes(gzip.compress(b"{not json"))
    assert main(["data", "inspect", str(tmp_path), "--index", "0"] + SETS) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {bad}: not valid JSON")


def test_a_training_step_runs_on_a_bench2drive_folder(tmp_path):
    from efficientfuser.train.run import fit

    write_b2d_route(tmp_path / "data" / "Accident_Town12_Route1_Weather3", n=24)
    overrides = [f"{k}={json.dumps(v)}" for k, v in B2D.items()] + [
        "model.main_size=[64, 64]",
        "model.focus_size=[64, 64]",
        "model.decoder_depth=1",
        "data.augment=false",
        "train.num_workers=0",
        "train.batch_size=3",
        "train.max_steps=1",
    ]
    cfg = load_config("cpu_tiny", overrides)
    fit(cfg, str(tmp_path / "data"), None, tmp_path / "run", accelerator="cpu", progress=False)
    assert (tmp_path / "run" / "last").exists()


def test_the_b2d_recipe_resizes_the_recorded_frames_as_the_agent_does(tmp_path):
    from efficientfuser.data.features import views_from_images
    from efficientfuser.data.images import read_rgb

    route = tmp_path / "b2d" / "Accident_Town12_Route1_Weather3"
    write_b2d_route(route)
    cfg = load_config("b2d")
    assert cfg.data.recorded_hw == (900, 1600) and cfg.data.camera_size == (288, 512)
    sample = DrivingDataset(tmp_path / "b2d", cfg, train=False)[0]
    assert tuple(sample["main"].shape) == (3, 256, 256)
    # what the agent's camera gives (1600x900) goes through the same resize and crops
    main, focus = views_from_images(read_rgb(route / "camera" / "rgb_front" / "00000.jpg"), cfg)
    np.testing.assert_array_equal(sample["main"].numpy(), main)
    np.testing.assert_array_equal(sample["focus"].numpy(), focus)
    with pytest.raises(ValueError, match="must be 900x1600 \\(data.recorded_size"):
        views_from_images(np.zeros((288, 512, 3), np.uint8), cfg)
