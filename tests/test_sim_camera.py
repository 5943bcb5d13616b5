"""The simulator's cameras (pinhole geometry, occlusion, the narrow camera, one rig for CARLA and
the sim) and its traffic lights (phases, traffic stopping, the expert, red-light infractions)."""

from __future__ import annotations

import numpy as np
import pytest

from efficientfuser.agents.carla_leaderboard import sensor_specs
from efficientfuser.config import CameraParams, LightParams, SimConfig, config_from_dict, load_config
from efficientfuser.eval.records import RED_LIGHT
from efficientfuser.rig import CameraSpec, camera_rig
from efficientfuser.sim.camera import Box, CameraView, light_boxes
from efficientfuser.sim.drivers import Expert
from efficientfuser.sim.lights import GREEN, RED, YELLOW, SignalTiming
from efficientfuser.sim.suites import get_suite
from efficientfuser.sim.town_look import TownLook
from efficientfuser.sim.towns import get_map
from efficientfuser.sim.traffic import TrafficVehicle
from efficientfuser.sim.world import SimWorld, run_episode
from tests.sim_drivers import ScriptedDriver

PARAMS = CameraParams(fog_m=1e9)  # no fog: a face's colour does not depend on distance
SIGNAL_ROUTES = [r for r in get_suite("sim-short") if r.map_name == "signal"]


class FlatGround:
    """A one-colour ground pyramid (what CameraView.render reads of sim.camera.GroundPyramid)."""

    x0 = y0 = -1000.0
    ppm = 0.01
    look = TownLook()

    def __init__(self, levels: int = PARAMS.ground_levels) -> None:
        self.levels = [np.full((32, 32, 3), 90, np.uint8)] * levels


def view(width=128, height=128, fov=90.0, z=2.0) -> CameraView:
    return CameraView(CameraSpec("rgb", width, height, fov, 0.0, 0.0, z), PARAMS)


def box_at(ahead, right, length=2.0, width=2.0, top=1.0, color=(200, 30, 30)) -> Box:
    """A box on the ground, its centre ``ahead`` m in front of the camera at the origin heading
    +x (highway-env's y is to the right of that heading)."""
    return Box(np.array([ahead, right], float), 0.0, length, width, 0.0, top, np.array(color, float))


def silhouette(v: CameraView, boxes) -> np.ndarray:
    """(rows, cols) of the pixels the boxes change."""
    ground = FlatGround()
    empty = v.render(ground, (0.0, 0.0), 0.0, [])
    drawn = v.render(ground, (0.0, 0.0), 0.0, boxes)
    return np.nonzero(np.any(drawn != empty, axis=-1))


# -- geometry --------------------------------------------------------------------------------------
def test_a_box_lands_where_the_pinhole_model_puts_it():
    v = view()  # f = 64 px, principal point (64, 64), camera 2 m up
    rows, cols = silhouette(v, [box_at(20.0, 3.0)])
    f, z = 64.0, 2.0
    # front face 19 m ahead, from 2 to 4 m right, 0 to 1 m up; the top face and the left face
    # (towards the camera) reach back to 21 m
    assert rows.min() == pytest.approx(64 + f * (z - 1.0) / 21, abs=1.0)
    assert rows.max() == pytest.approx(64 + f * z / 19, abs=1.0)
    assert cols.min() == pytest.approx(64 + f * 2.0 / 21, abs=1.0)
    assert cols.max() == pytest.approx(64 + f * 4.0 / 19, abs=1.0)


def test_the_horizon_is_the_middle_row_with_pitch_zero():
    v = view(height=96)
    cam = v.to_camera(np.array([[5000.0, 0.0, 2.0]]), (0.0, 0.0), 0.0)  # far, at camera height
    assert v.project(cam)[0] == pytest.approx([64.0, 48.0], abs=0.1)
    assert (v.pix // v.w).min() >= 48  # only rows below it see the ground
    sky = v.background(TownLook())[:48]
    assert np.all(sky[:, :, 2] > sky[:, :, 0])  # sky above it


def test_a_nearer_box_hides_a_farther_one_whatever_the_order():
    v = view()
    near = box_at(12.0, 0.0, color=(200, 30, 30))
    far = box_at(30.0, 0.0, width=6.0, top=3.0, color=(30, 30, 200))
    ground = FlatGround()
    alone = v.render(ground, (0.0, 0.0), 0.0, [near])
    for order in ([near, far], [far, near]):
        both = v.render(ground, (0.0, 0.0), 0.0, order)
        rows, cols = silhouette(v, [near])
        assert np.array_equal(both[rows, cols], alone[rows, cols])
    far_rows, far_cols = silhouette(v, [far])
    assert len(far_rows) > len(rows)  # the far box shows around it


def test_the_narrow_camera_magnifies_by_the_ratio_of_focal_lengths():
    wide, narrow = view(fov=100.0), view(fov=40.0)
    box = [box_at(40.0, 1.5, length=1.0, width=6.0, top=4.0)]
    ratio = narrow.f / wide.f  # ~3.3
    for axis in (0, 1):  # rows, columns: extent and place about the centre
        w_px, n_px = silhouette(wide, box)[axis], silhouette(narrow, box)[axis]
        # a wide pixel is `ratio` narrow ones: its rounding is worth that much
        assert n_px.max() - n_px.min() + 1 == pytest.approx((w_px.max() - w_px.min() + 1) * ratio, abs=1.5 * ratio)
        assert n_px.mean() + 0.5 - 64 == pytest.approx((w_px.mean() + 0.5 - 64) * ratio, abs=ratio)


def test_a_light_60_m_ahead_shows_its_colour_in_the_demo_focus_camera():
    cfg = load_config("sim_demo")
    focus = CameraView(camera_rig(cfg).focus, cfg.sim.camera)
    stop = get_map("signal").stop_lines[0]
    ahead = np.array([np.cos(stop.heading), np.sin(stop.heading)])
    right = np.array([-ahead[1], ahead[0]])
    # the camera 60 m before the head, on the lane's centre (2 m left of the pole's side offset)
    lane_point = stop.point + ahead * float((stop.pole - stop.point) @ ahead)
    ego = lane_point - ahead * (60.0 + cfg.agent.camera_x)
    for state, lamp in ((RED, (255, 40, 30)), (GREEN, (40, 235, 90))):
        img = focus.render(FlatGround(), ego, stop.heading, light_boxes(stop, state, cfg.sim.lights))
        lit = np.all(img == lamp, axis=-1)
        assert lit.sum() >= 4, state
    assert float((stop.pole - lane_point) @ right) > 0  # the pole stands right of the lane


# -- one rig -----------------------------------------------------------------------------------
def test_the_sim_renders_the_cameras_the_carla_agent_asks_for():
    cfg = load_config("sim_demo")
    cams = {s["id"]: s for s in sensor_specs(cfg) if s["type"] == "sensor.camera.rgb"}
    rig = camera_rig(cfg)
    assert set(cams) == {c.id for c in rig.cameras} == {"rgb", "rgb_focus"}
    for c in rig.cameras:
        s = cams[c.id]
        assert (s["width"], s["height"], s["fov"], s["x"], s["y"], s["z"]) == (c.width, c.height, c.fov, c.x, c.y, c.z)
    world = SimWorld(cfg.sim, cfg.agent, rig)
    obs = world.reset(SIGNAL_ROUTES[0])
    world.close()
    assert obs.front_rgb.shape == (*cfg.data.camera_size, 3)
    assert obs.focus_rgb.shape == (*cfg.model.focus_size, 3)
    off = load_config("sim_demo", ["agent.focus_camera=false"])
    assert camera_rig(off).focus is None
    world = SimWorld(off.sim, off.agent, camera_rig(off))
    assert world.reset(SIGNAL_ROUTES[0]).focus_rgb is None  # the policy crops the front
    world.close()


def test_configs_written_before_the_cameras_stay_top_down():
    old = config_from_dict({"sim": {"main_size": [128, 128], "main_range_m": 96.0}})
    assert old.sim.views == "topdown"
    assert config_from_dict({"sim": {"max_vehicles": 5}}).sim.views == "camera"
    assert config_from_dict({}).sim.views == "camera"
    assert load_config("sim_bev").sim.views == "topdown"


# -- lights ----------------------------------------------------------------------------------------
def test_a_light_cycles_green_yellow_red_and_the_groups_never_overlap():
    t = SignalTiming(green=(8.0, 6.0), yellow=3.0, all_red=1.5, offset=0.0)
    assert t.cycle == 8 + 6 + 2 * 4.5
    assert [t.state(0, x) for x in (0.0, 7.9, 8.0, 10.9, 11.0, 12.4, 20.0, 22.9, 23.0)] == [
        GREEN,
        GREEN,
        YELLOW,
        YELLOW,
        RED,
        RED,
        RED,
        RED,
        GREEN,
    ]
    assert [t.state(1, x) for x in (12.4, 12.5, 18.4, 18.5, 21.4, 21.5)] == [RED, GREEN, GREEN, YELLOW, YELLOW, RED]
    for x in np.arange(0.0, 3 * t.cycle, 0.05):
        assert RED in (t.state(0, x), t.state(1, x))
    shifted = SignalTiming((8.0, 6.0), 3.0, 1.5, offset=5.0)
    assert shifted.state(0, 3.0) == YELLOW


def force(world: SimWorld, group: int, state: str) -> None:
    """Every light of the route's junction held: ``group`` in ``state``, the other red."""
    long = 1e6
    if state == RED:
        timing = SignalTiming((1e-6, 1e-6), 0.0, long, 1.0)
    else:
        green = SignalTiming((long, long), 0.0, 0.0, 0.0)
        timing = green if group == 0 else SignalTiming((long, long), 0.0, 0.0, long)
    world.env.signals.timing = {j: timing for j in world.env.signals.timing}


def _quiet(route):
    return route.with_(density="none")


def _stops(world):
    return [stop for _s, stop in world.path.stop_lines]


@pytest.mark.parametrize("state", [RED, GREEN])
def test_traffic_stops_at_a_red_light_and_drives_through_a_green(state):
    world = SimWorld(SimConfig(views="topdown"))
    route = _quiet(SIGNAL_ROUTES[0])
    world.reset(route)
    mine = _stops(world)[0]
    other = next(s for s in world.env.road_map.stop_lines if s.arm == (mine.arm + 1) % 4)
    force(world, other.group, state)
    lane = world.env.road_map.lane(other.lane)
    car = TrafficVehicle(
        world.env.road,
        lane.position(lane.length - 45.0, 0.0),
        lane.heading_at(lane.length - 45.0),
        speed=8.0,
        target_speed=9.0,
    )
    car.route = [other.lane]
    car.target_lane_index = other.lane
    world.env.road.vehicles.append(car)
    for _ in range(75):  # 15 s, the ego standing
        world.step((0.0, 0.0, 1.0))
    world.close()
    gap = float((other.point - car.position) @ other.direction) - car.LENGTH / 2
    if state == RED:
        assert car.speed < 0.1 and 0.0 < gap < 3.0 and car.light_stop
    else:
        assert gap < -20.0  # long through the junction


@pytest.mark.parametrize("state, count", [(RED, 1), (GREEN, 0)])
def test_driving_through_a_red_light_is_one_infraction(state, count):
    world = SimWorld(SimConfig(views="topdown"))
    route = _quiet(next(r for r in SIGNAL_ROUTES if r.scenario == "signal-straight"))
    world.reset(route)
    force(world, _stops(world)[0].group, state)
    driver = ScriptedDriver([(0.6, 0.0, 0.0)])
    world.draw_views = False
    while not world.done:
        world.step(driver.step(None))
    world.close()
    assert len(world.monitor.infractions[RED_LIGHT]) == count
    if count:
        assert world.monitor.infractions[RED_LIGHT][0].startswith("Agent ran a red light J00:")
        assert world.result().to_record()["scores"]["score_penalty"] == pytest.approx(0.7)


def test_the_expert_waits_for_green_and_runs_no_red_light():
    world = SimWorld(SimConfig(views="topdown"))
    route = _quiet(SIGNAL_ROUTES[0])
    stop_s, stop = world.reset(route) and world.path.stop_lines[0]
    expert = Expert(world.cfg)
    waits = []

    def on_step(obs, control, w):
        if w.t < 20.0:
            force(w, stop.group, RED)
        elif w.t < 20.3:
            force(w, stop.group, GREEN)
        s = w.path.project(w.ego.position).s
        waits.append((w.t, s + w.ego.LENGTH / 2 - stop_s, w.ego.speed))

    result = run_episode(route, expert, world=world, on_step=on_step)
    world.close()
    assert result.completed and not result.infractions[RED_LIGHT]
    at_red = [(nose, v) for t, nose, v in waits if 15.0 < t < 20.0]
    assert all(v < 0.05 and -3.0 < nose < 0.0 for nose, v in at_red)  # stopped before the line


def test_sim_render_writes_the_frames_a_gif_and_the_rig(tmp_path):
    import json

    from PIL import Image

    from efficientfuser.sim.look import render_command

    assert (
        render_command(
            suite="sim-short",
            route=SIGNAL_ROUTES[0].index,
            out=tmp_path,
            every=10,
            set=["sim.timeout_base_s=4", "sim.timeout_per_m_s=0"],
        )
        == 0
    )
    fronts, focuses = sorted((tmp_path / "front").glob("*.png")), sorted((tmp_path / "focus").glob("*.png"))
    assert len(fronts) == len(focuses) == 2  # 4 s at 5 Hz, every 10th step
    assert Image.open(fronts[0]).size == (128, 128) and (tmp_path / "drive.gif").stat().st_size > 0
    rig = json.loads((tmp_path / "camera.json").read_text())["cameras"]
    assert [c["id"] for c in rig] == ["rgb", "rgb_focus"]
    focal = 64 / np.tan(np.radians(40.0) / 2)
    assert rig[1]["intrinsics"][0] == pytest.approx([focal, 0.0, 64.0])
    assert rig[1]["extrinsics"]["translation"] == [-1.5, 0.0, 2.0]


def test_the_expert_does_not_yield_to_a_car_waiting_at_its_red_light():
    world = SimWorld(SimConfig(views="topdown"))
    route = _quiet(next(r for r in SIGNAL_ROUTES if r.scenario == "signal-right"))
    world.reset(route)
    mine = _stops(world)[0]
    exit_arm = int(world.path.lanes[-1][1][-1])  # the right turn leaves by this arm ...
    waiting = next(s for s in world.env.road_map.stop_lines if s.arm == exit_arm)  # ... beside its approach
    assert waiting.group != mine.group
    cars, expert, yielded = [], Expert(world.cfg), []

    def hold(obs, control, w):
        yielded.append(bool(cars) and expert.conflict is cars[0])
        force(w, mine.group, GREEN)  # the ego's green, the car's red
        if not cars:  # the car stands at its line
            lane = w.env.road_map.lane(waiting.lane)
            s = lane.length - TrafficVehicle.LENGTH / 2 - LightParams().traffic_jam_m
            car = TrafficVehicle(w.env.road, lane.position(s, 0.0), lane.heading_at(s), speed=0.0, target_speed=9.0)
            car.route, car.target_lane_index = [waiting.lane], waiting.lane
            w.env.road.vehicles.append(car)
            cars.append(car)

    result = run_episode(route, expert, world=world, on_step=hold)
    world.close()
    assert cars[0].light_stop and cars[0].speed < 0.1 and cars[0] in world.env.road.vehicles  # waits on
    assert result.completed and not result.infractions[RED_LIGHT] and not any(yielded)


def test_the_recorded_sample_is_what_the_policy_is_handed(tmp_path):
    from efficientfuser.data.dataset import DrivingDataset
    from efficientfuser.data.features import model_inputs
    from efficientfuser.sim.collect import collect

    cfg = load_config("sim_demo", ["sim.timeout_base_s=3", "sim.timeout_per_m_s=0"])
    rig = camera_rig(cfg)
    route = SIGNAL_ROUTES[0]
    seen = []
    world = SimWorld(cfg.sim, cfg.agent, rig)
    run_episode(
        route,
        Expert(cfg.sim),
        world=world,
        views=True,
        on_step=lambda obs, control, w: seen.append((obs.front_rgb, obs.focus_rgb, obs.speed)),
    )
    world.close()
    collect([route], tmp_path, cfg.sim, noise_fraction=0.0, agent_cfg=cfg.agent, rig=rig)
    data = DrivingDataset(tmp_path, cfg, train=False)
    for i in (0, 3):
        raw = data.raw(i)
        front, focus, speed = seen[int(raw.image.stem)]
        sample = data[i]
        handed = model_inputs(front, speed, np.zeros(2), 4, cfg, focus_rgb=focus)
        assert np.array_equal(sample["main"].numpy(), handed["main"])
        assert np.array_equal(sample["focus"].numpy(), handed["focus"])
