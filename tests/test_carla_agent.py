"""The CARLA leaderboard agent against fake carla/leaderboard modules: sensors from the saved
config, loading as the leaderboard loads it, a short route driven tick by tick, BGRA -> RGB,
and a full brake for missing, stale and malformed sensors."""

from __future__ import annotations

import importlib
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from efficientfuser.agents import carla_leaderboard as cl
from tests.fakes import FakeVehicle, RoadOption, dense_route, fake_leaderboard  # noqa: F401

FULL_BRAKE = (0.0, 0.0, 1.0)


def _save(directory, focus_camera: bool = False):
    from efficientfuser.checkpoint import save_checkpoint
    from efficientfuser.config import load_config
    from efficientfuser.model import build_model

    cfg = load_config("cpu_tiny")
    cfg.data.augment = False
    cfg.agent.focus_camera = focus_camera
    cfg.agent.camera_x, cfg.agent.camera_z = -1.25, 1.75  # not the defaults: read from file
    cfg.agent.camera_fov = 90.0
    save_checkpoint(directory, build_model(cfg.model, load_pretrained=False), cfg)
    return directory


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return _save(tmp_path_factory.mktemp("ckpt"))


@pytest.fixture(scope="module")
def focus_checkpoint(tmp_path_factory):
    return _save(tmp_path_factory.mktemp("ckpt_focus"), focus_camera=True)


def make_agent(checkpoint, conf=None):
    cls = getattr(cl, cl.get_entry_point())
    return cls(str(conf or checkpoint))


def controls_of(control):
    return (control.throttle, control.steer, control.brake)


# ----------------------------------------------------------------------------------------------
# importing and sensors


def test_module_imports_and_runs_without_carla_or_leaderboard(checkpoint, monkeypatch):
    for name in ("carla", "leaderboard", "leaderboard.autoagents", "leaderboard.autoagents.autonomous_agent"):
        monkeypatch.setitem(sys.modules, name, None)  # import of these now fails
    module = importlib.reload(cl)
    assert module.get_entry_point() == "EfficientFuserAgent"
    agent = make_agent(checkpoint, checkpoint / "model.safetensors")  # the weights file works too
    assert isinstance(agent, module.StandaloneAgent) and agent.track == "SENSORS"
    control = agent.run_step({}, 0.0)  # nothing at all: full brake, no crash
    assert isinstance(control, module.PlainControl) and controls_of(control) == FULL_BRAKE


def test_sensors_from_the_saved_config(fake_leaderboard, checkpoint):
    agent = make_agent(checkpoint)
    assert isinstance(agent, fake_leaderboard.AutonomousAgent)
    assert agent.track is fake_leaderboard.Track.SENSORS
    sensors = {s["id"]: s for s in agent.sensors()}
    assert list(sensors) == ["rgb", "imu", "gps", "speed"]
    rgb = sensors["rgb"]
    assert rgb["type"] == "sensor.camera.rgb"
    assert (rgb["x"], rgb["y"], rgb["z"], rgb["fov"]) == (-1.25, 0.0, 1.75, 90.0)
    assert (rgb["height"], rgb["width"]) == agent.cfg.data.camera_size == (128, 288)
    assert (rgb["roll"], rgb["pitch"], rgb["yaw"]) == (0.0, 0.0, 0.0)
    assert sensors["imu"]["type"] == "sensor.other.imu" and sensors["imu"]["sensor_tick"] == 0.05
    assert sensors["gps"]["type"] == "sensor.other.gnss"
    assert sensors["speed"] == {"type": "sensor.speedometer", "reading_frequency": 20, "id": "speed"}
    fake_leaderboard.AgentWrapper.validate_sensor_configuration(agent.sensors(), agent.track, "SENSORS")


def test_focus_camera_only_when_configured(fake_leaderboard, focus_checkpoint):
    agent = make_agent(focus_checkpoint)
    sensors = {s["id"]: s for s in agent.sensors()}
    focus = sensors["rgb_focus"]
    assert focus["fov"] == agent.cfg.agent.focus_fov == 50.0
    assert (focus["x"], focus["z"]) == (sensors["rgb"]["x"], sensors["rgb"]["z"])
    assert (focus["height"], focus["width"]) == agent.cfg.model.focus_size
    fake_leaderboard.AgentWrapper.validate_sensor_configuration(agent.sensors(), agent.track, "SENSORS")
    # the focus camera is then required: without it the policy brakes
    vehicle = FakeVehicle(agent.sensors(), speed=2.0)
    agent.set_global_plan(*dense_route([(0.0, 0.0), (100.0, 0.0)], [RoadOption.LANEFOLLOW] * 2))
    control = agent.run_step(vehicle.input_data(drop=("rgb_focus",)), vehicle.time)
    assert controls_of(control) == FULL_BRAKE
    assert "focus_rgb" in agent.last_diagnostics["reason"]
    control = agent.run_step(vehicle.input_data(), vehicle.time)
    assert agent.last_diagnostics["reason"] is None


def test_loaded_from_its_file_as_the_leaderboard_does(fake_leaderboard, checkpoint, monkeypatch):
    path = cl.__file__
    monkeypatch.syspath_prepend(str(Path(path).parent))
    sys.modules.pop("carla_leaderboard", None)
    try:
        module = importlib.import_module("carla_leaderboard")
        agent = getattr(module, module.get_entry_point())(str(checkpoint))
        assert isinstance(agent, fake_leaderboard.AutonomousAgent)
        assert agent.sensors()[0]["id"] == "rgb"
    finally:
        sys.modules.pop("carla_leaderboard", None)


def test_bgra_to_rgb_pixel():
    bgra = np.zeros((2, 3, 4), dtype=np.uint8)
    bgra[1, 2] = (10, 20, 30, 255)  # B, G, R, A
    rgb = cl.bgra_to_rgb(bgra)
    assert rgb.shape == (2, 3, 3) and rgb.dtype == np.uint8 and rgb.flags["C_CONTIGUOUS"]
    assert rgb[1, 2].tolist() == [30, 20, 10]
    with pytest.raises(ValueError):
        cl.bgra_to_rgb(np.zeros((2, 3), dtype=np.uint8))


# ----------------------------------------------------------------------------------------------
# driving a short route


def _route_200m():
    """150 m north, a right turn, 50 m east (1 m spacing, as the leaderboard's dense plan)."""
    points, options = [], []
    for i in range(151):
        points.append((float(i), 0.0))
        options.append(RoadOption.LANEFOLLOW if i < 140 else RoadOption.RIGHT)
    for j in range(1, 51):
        points.append((150.0, float(j)))
        options.append(RoadOption.RIGHT if j < 10 else RoadOption.LANEFOLLOW)
    return points, options


def test_drives_a_short_route_with_the_fake_leaderboard(fake_leaderboard, checkpoint):
    agent = make_agent(checkpoint)
    points, options = _route_200m()
    agent.set_global_plan(*dense_route(points, options))
    plan = agent._global_plan
    assert 4 <= len(plan) <= 8  # downsampled to a few GPS points
    route_ne = [(p["lat"] * 111324.60662786, p["lon"] * 111319.490945) for p, _ in plan]
    assert len(agent.policy.planner) == len(plan)

    # the spy sees what the policy gets
    seen = []
    step = agent.policy.step

    def spy(readings):
        seen.append(readings)
        return step(readings)

    agent.policy.step = spy
    vehicle = FakeVehicle(agent.sensors(), speed=4.0, colour=(200, 100, 50))
    targets = []
    path = points[::4] + [points[-1]]  # move 4 m per tick along the route
    for north, east in path:
        vehicle.north, vehicle.east = north, east
        vehicle.compass = 0.0 if north < 150.0 else math.pi / 2
        vehicle.tick()
        fake_leaderboard.GameTime.set(vehicle.time, vehicle.frame)
        agent.sensor_interface.data = vehicle.input_data()
        control = agent()  # the leaderboard calls the agent
        assert isinstance(control, fake_leaderboard.VehicleControl)
        assert control.manual_gear_shift is False
        assert 0.0 <= control.throttle <= agent.cfg.control.max_throttle
        assert -1.0 <= control.steer <= 1.0 and 0.0 <= control.brake <= 1.0
        diag = agent.last_diagnostics
        assert diag["reason"] is None and diag["sensor_problems"] == []
        targets.append(diag["target_global"])

    # BGRA -> RGB reached the policy; GPS, compass and speed too
    first = seen[0]
    assert first.front_rgb.shape == (128, 288, 3) and first.front_rgb[5, 7].tolist() == [200, 100, 50]
    assert first.speed == 4.0 and first.compass == 0.0
    assert first.gps == pytest.approx((points[0][0] / 111324.60662786, 0.0))
    assert set(first.stamps) == {"front_rgb", "compass", "gps", "speed"}
    assert all(s == pytest.approx(first.timestamp) for s in first.stamps.values())

    # the targets walk along the downsampled route as the car moves, ending at its end
    def index(t):
        return min(range(len(route_ne)), key=lambda i: math.dist(route_ne[i], t))

    order = [index(t) for t in targets]
    assert order == sorted(order) and len(set(order)) >= 3
    assert math.dist(targets[-1], route_ne[-1]) < 1e-6


# ----------------------------------------------------------------------------------------------
# safety


@pytest.fixture
def running(fake_leaderboard, checkpoint):
    agent = make_agent(checkpoint)
    agent.set_global_plan(*dense_route([(float(i), 0.0) for i in range(120)], [RoadOption.LANEFOLLOW] * 120))
    vehicle = FakeVehicle(agent.sensors(), speed=3.0)
    agent.run_step(vehicle.input_data(), vehicle.time)
    assert agent.last_diagnostics["reason"] is None, agent.last_diagnostics
    return agent, vehicle


@pytest.mark.parametrize(
    "sensor, reason", [("rgb", "front_rgb"), ("gps", "position"), ("imu", "compass"), ("speed", "speed")]
)
def test_missing_sensor_full_brake(running, sensor, reason):
    agent, vehicle = running
    vehicle.tick()
    control = agent.run_step(vehicle.input_data(drop=(sensor,)), vehicle.time)
    assert controls_of(control) == FULL_BRAKE
    diag = agent.last_diagnostics
    assert diag["branch"] == "safety" and "missing" in diag["reason"] and reason in diag["reason"]
    assert any(sensor in p for p in diag["sensor_problems"])
    vehicle.tick()  # and it recovers when the sensor is back
    agent.run_step(vehicle.input_data(), vehicle.time)
    assert agent.last_diagnostics["reason"] is None


def test_stale_sensor_full_brake(running):
    agent, vehicle = running
    vehicle.tick(20)  # 1 s later, the camera still 20 frames old
    control = agent.run_step(vehicle.input_data(frame_of={"rgb": vehicle.frame - 20}), vehicle.time)
    assert controls_of(control) == FULL_BRAKE
    assert "stale front_rgb" in agent.last_diagnostics["reason"]


def test_all_sensors_frozen_full_brake(running):
    agent, vehicle = running
    frozen = vehicle.input_data()  # the same frames again, 1 s later
    control = agent.run_step(frozen, vehicle.time + 1.0)
    assert controls_of(control) == FULL_BRAKE
    assert "stale" in agent.last_diagnostics["reason"]


@pytest.mark.parametrize(
    "bad",
    [
        {"rgb": (1, np.zeros((128, 288), np.uint8))},  # not an image
        {"imu": (1, np.zeros(3))},  # too few values
        {"speed": (1, 3.0)},  # not a dict
        {"gps": (1, np.array([np.nan, 0.0, 0.0]))},  # not finite
        {"gps": "garbage"},  # not (frame, data)
    ],
)
def test_malformed_sensor_full_brake(running, bad):
    agent, vehicle = running
    vehicle.tick()
    data = vehicle.input_data()
    for key, value in bad.items():
        data[key] = value if not isinstance(value, tuple) else (vehicle.frame, value[1])
    control = agent.run_step(data, vehicle.time)
    assert controls_of(control) == FULL_BRAKE


def test_garbage_input_and_destroy_never_raise(running):
    agent, vehicle = running
    assert controls_of(agent.run_step(None, None)) == FULL_BRAKE
    agent.destroy()
    assert agent.policy is None
    vehicle.tick()
    assert controls_of(agent.run_step(vehicle.input_data(), vehicle.time)) == FULL_BRAKE
    assert "destroyed" in agent.last_diagnostics["reason"]


def test_bad_plan_brakes_instead_of_raising(fake_leaderboard, checkpoint):
    agent = make_agent(checkpoint)
    gps, world = dense_route([(0.0, 0.0), (60.0, 0.0)], [RoadOption.LANEFOLLOW] * 2)
    gps[0] = ({"lat": "north"}, RoadOption.LANEFOLLOW)
    agent.set_global_plan(gps, world)
    assert agent.route_error is not None
    vehicle = FakeVehicle(agent.sensors())
    assert controls_of(agent.run_step(vehicle.input_data(), vehicle.time)) == FULL_BRAKE
    assert "no route" in agent.last_diagnostics["reason"]


def test_run_every_holds_controls(fake_leaderboard, checkpoint, tmp_path):
    run_file = tmp_path / "run.yaml"
    run_file.write_text(f"checkpoint: {checkpoint}\nrun_every: 2\n")
    agent = make_agent(run_file)
    agent.set_global_plan(*dense_route([(float(i), 0.0) for i in range(120)], [RoadOption.LANEFOLLOW] * 120))
    calls = []
    step = agent.policy.step
    agent.policy.step = lambda r: (calls.append(r), step(r))[1]
    vehicle = FakeVehicle(agent.sensors(), speed=3.0)
    held = []
    for _ in range(4):
        vehicle.tick()
        agent.run_step(vehicle.input_data(), vehicle.time)
        held.append(agent.last_diagnostics["held"])
    assert held == [False, True, False, True] and len(calls) == 2
    vehicle.tick()  # a missing sensor is never held over
    control = agent.run_step(vehicle.input_data(drop=("gps",)), vehicle.time)
    assert controls_of(control) == FULL_BRAKE and len(calls) == 3


def test_frame_clock():
    clock = cl.FrameClock(20.0)
    clock.observe([100, 98], 5.0)
    assert clock.stamp(100) == 5.0 and clock.stamp(98) == pytest.approx(4.9)
    clock.observe([140], 7.0)
    assert clock.stamp(140) == pytest.approx(7.0)
    clock.observe([200], 7.05)  # newer than possible: re-tied
    assert clock.stamp(200) == pytest.approx(7.05)
    clock.observe([5], 0.25)  # time went back: a new episode
    assert clock.stamp(5) == pytest.approx(0.25)
