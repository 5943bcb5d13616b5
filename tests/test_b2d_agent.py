"""The Bench2Drive agent against a fake leaderboard 2.0: built as the evaluator builds it (the
plan before setup, ``config+save_name``), positions from GNSS through the town's solved
geo-reference, JPEG-degraded images, sensors within 2.0's limits, faults braking with their
reason, and metric_info.json written each step."""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest

from efficientfuser.agents import bench2drive as b2d
from tests.fakes import FakeVehicle, GameTime, Location, RoadOption, Transform, downsample_route, install

TOWN12_REF = (35.25, -101.87)  # a geo-reference away from 0, 0 (as Towns 12 and 13 have)
FULL_BRAKE = (0.0, 0.0, 1.0)


class AutonomousAgent2:
    """leaderboard 2.0's base class as Bench2Drive has it, as far as agents see it."""

    def __init__(self, carla_host, carla_port, debug=False):
        self.track = "SENSORS"
        self._global_plan = self._global_plan_world_coord = None
        self.ticks = 0

    def set_global_plan(self, global_plan_gps, global_plan_world_coord):
        ids = downsample_route(global_plan_world_coord, 50)
        self._global_plan_world_coord = [global_plan_world_coord[i] for i in ids]
        self._global_plan = [global_plan_gps[i] for i in ids]

    def get_metric_info(self):
        self.ticks += 1
        return {"acceleration": [0.1 * self.ticks, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0]}


@pytest.fixture
def leaderboard2(monkeypatch):
    GameTime.set(0.0, 0)
    fakes = install(monkeypatch)
    monkeypatch.setattr(sys.modules["leaderboard.autoagents.autonomous_agent"], "AutonomousAgent", AutonomousAgent2)
    return fakes


def _checkpoint(directory, jpeg_quality=20):
    from efficientfuser.checkpoint import save_checkpoint
    from efficientfuser.config import load_config
    from efficientfuser.model import build_model

    cfg = load_config("cpu_tiny")
    cfg.agent.camera_x, cfg.agent.camera_z, cfg.agent.camera_fov = 0.80, 1.60, 70.0  # Bench2Drive's CAM_FRONT
    cfg.agent.jpeg_quality = jpeg_quality
    return save_checkpoint(directory, build_model(cfg.model, load_pretrained=False), cfg)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return _checkpoint(tmp_path_factory.mktemp("b2d_ckpt"))


def town_plan(points_ne, ref=TOWN12_REF):
    """(global_plan_gps, global_plan_world_coord) of a route in a town with geo-reference ``ref``."""
    gps, world = [], []
    for north, east in points_ne:
        lat, lon = b2d.world_to_gps(east, -north, ref)
        gps.append(({"lat": lat, "lon": lon, "z": 0.0}, RoadOption.LANEFOLLOW))
        world.append((Transform(Location(east, -north, 0.0)), RoadOption.LANEFOLLOW))
    return gps, world


class TownVehicle(FakeVehicle):
    """A FakeVehicle whose GNSS projects through the town's geo-reference."""

    ref = TOWN12_REF

    def data(self, sensor):
        if sensor["type"] == "sensor.other.gnss":
            lat, lon = b2d.world_to_gps(self.east, -self.north, self.ref)
            return np.array([lat, lon, 0.0])
        return super().data(sensor)


def built(checkpoint, tmp_path, plan):
    """The agent as Bench2Drive's evaluator builds it: constructed, the plan set, then setup."""
    run_file = tmp_path / "run.yaml"
    run_file.write_text(f"checkpoint: {checkpoint}\nbackend: torch\nmetric_dir: {tmp_path / 'metrics'}\n")
    agent = getattr(b2d, b2d.get_entry_point())("localhost", 2000, False)
    agent.set_global_plan(*plan)
    agent.setup(f"{run_file}+RouteScenario_7_rep0_Town12_old+RouteScenario_8_rep0_Town12_Accident_1_3")
    return agent


def test_the_projection_is_inverted_and_the_reference_solved_exactly():
    for x, y in [(0.0, 0.0), (-497.6, 3672.9), (4210.0, -2875.5)]:
        lat, lon = b2d.world_to_gps(x, y, TOWN12_REF)
        assert b2d.gps_to_world(lat, lon, TOWN12_REF) == pytest.approx((x, y), abs=1e-6)
        assert b2d.solve_geo_reference(lat, lon, x, y) == pytest.approx(TOWN12_REF, abs=1e-9)
    # a town at 0, 0 is solved too (CARLA's default), and the plan's frame is (north, east)
    lat, lon = b2d.world_to_gps(120.0, -40.0, (0.0, 0.0))
    assert b2d.solve_geo_reference(lat, lon, 120.0, -40.0) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert b2d.north_east(120.0, -40.0) == (40.0, 120.0)


def test_conf_strings_are_split_as_bench2drive_builds_them():
    assert b2d.split_conf("/ck/run.yaml+RouteScenario_1_rep0") == ("/ck/run.yaml", "RouteScenario_1_rep0")
    assert b2d.split_conf("run.yaml+first+second") == ("run.yaml", "second")  # appended per route
    assert b2d.split_conf("/ck") == ("/ck", None)


def test_the_sensors_are_within_leaderboard_2_limits(checkpoint):
    from efficientfuser.config import load_config

    specs = b2d.sensor_specs(load_config(checkpoint / "config.yaml"))
    b2d.check_sensors(specs)  # the rig passes
    camera = next(s for s in specs if s["type"] == "sensor.camera.rgb")
    assert (camera["x"], camera["z"], camera["fov"]) == (0.80, 1.60, 70.0)
    many = [dict(camera, id=f"cam{i}") for i in range(9)]
    for bad, message in [
        (many, "more than 8 sensors of type sensor.camera.rgb"),
        ([dict(camera, z=3.2)], "mounted 3.30 m"),
        ([camera, dict(camera)], "used twice"),
        ([{"type": "sensor.opendrive_map", "id": "map", "reading_frequency": 1}], "not allowed"),
        ([{"type": "sensor.camera.depth", "id": "d", "x": 0, "y": 0, "z": 1}], "not allowed"),
    ]:
        with pytest.raises(ValueError, match=message):
            b2d.check_sensors(bad)


def test_drives_a_route_in_a_town_away_from_the_origin(leaderboard2, checkpoint, tmp_path):
    points = [(float(i), 0.0) for i in range(0, 200)]
    agent = built(checkpoint, tmp_path, town_plan(points))
    assert agent.save_name == "RouteScenario_8_rep0_Town12_Accident_1_3"
    assert agent.geo_reference == pytest.approx(TOWN12_REF, abs=1e-9) and agent.route_error is None
    seen = []
    step = agent.policy.step
    agent.policy.step = lambda readings: (seen.append(readings), step(readings))[1]
    vehicle = TownVehicle(agent.sensors(), north=3.0, east=0.2, speed=3.0, colour=(200, 100, 50))
    for _ in range(3):
        vehicle.tick()
        control = agent.run_step(vehicle.input_data(), vehicle.time)
        assert agent.last_diagnostics["reason"] is None, agent.last_diagnostics
        assert 0.0 <= control.brake <= 1.0
    first = seen[0]
    assert first.gps is None and first.position == pytest.approx((3.0, 0.2), abs=1e-3)
    assert set(first.stamps) == {"front_rgb", "compass", "position", "speed"}
    # the camera image went through JPEG at quality 20: near, not equal, to what CARLA gave
    pixel = first.front_rgb[20, 30].astype(int)
    assert np.abs(pixel - [200, 100, 50]).max() <= 12
    metrics = json.loads((tmp_path / "metrics" / agent.save_name / "metric_info.json").read_text())
    assert list(metrics) == ["1", "2", "3"] and metrics["3"]["acceleration"][0] == pytest.approx(0.3)


@pytest.mark.parametrize(
    "fault, reason",
    [("nan_compass", "compass"), ("no_speed", "speed"), ("no_gnss", "position")],
)
def test_a_nan_compass_or_a_missing_reading_brakes_with_its_reason(leaderboard2, checkpoint, tmp_path, fault, reason):
    agent = built(checkpoint, tmp_path, town_plan([(float(i), 0.0) for i in range(120)]))
    vehicle = TownVehicle(agent.sensors(), speed=3.0)
    agent.run_step(vehicle.input_data(), vehicle.time)
    vehicle.tick()
    if fault == "nan_compass":
        vehicle.compass = math.nan
    data = vehicle.input_data(drop={"no_speed": ("speed",), "no_gnss": ("gps",)}.get(fault, ()))
    control = agent.run_step(data, vehicle.time)
    assert (control.throttle, control.steer, control.brake) == FULL_BRAKE
    assert reason in agent.last_diagnostics["reason"]
    if fault == "nan_compass":
        assert "malformed compass: NaN" in agent.last_diagnostics["sensor_problems"]


def test_a_plan_no_geo_reference_fits_brakes_the_whole_route(leaderboard2, checkpoint, tmp_path):
    gps, world = town_plan([(float(i), 0.0) for i in range(120)])
    gps[-1] = ({"lat": gps[-1][0]["lat"] + 0.01, "lon": gps[-1][0]["lon"], "z": 0.0}, gps[-1][1])
    agent = built(checkpoint, tmp_path, (gps, world))
    assert "no geo-reference fits the plan" in agent.route_error
    vehicle = TownVehicle(agent.sensors(), speed=3.0)
    control = agent.run_step(vehicle.input_data(), vehicle.time)
    assert (control.throttle, control.steer, control.brake) == FULL_BRAKE
    assert "no route" in agent.last_diagnostics["reason"]


def test_loaded_from_its_file_and_run_without_the_leaderboard(checkpoint, tmp_path, monkeypatch):
    import importlib

    for name in ("carla", "leaderboard", "leaderboard.autoagents", "leaderboard.autoagents.autonomous_agent"):
        monkeypatch.setitem(sys.modules, name, None)  # import of these now fails
    # as Bench2Drive's evaluator loads an agent: its folder on sys.path, the module by file name
    monkeypatch.syspath_prepend(str(b2d.__file__).rsplit("/", 1)[0])
    module = importlib.import_module("bench2drive")
    cls = getattr(module, module.get_entry_point())
    assert cls.__name__ == "EfficientFuserBench2DriveAgent" and issubclass(cls, module.StandaloneAgent2)
    agent = built(checkpoint, tmp_path, town_plan([(float(i), 0.0) for i in range(120)]))
    vehicle = TownVehicle(agent.sensors(), speed=3.0)
    control = agent.run_step(vehicle.input_data(), vehicle.time)
    assert agent.last_diagnostics["reason"] is None and type(control).__name__ == "PlainControl"
    assert not (tmp_path / "metrics").exists()  # no get_metric_info without Bench2Drive's base class
