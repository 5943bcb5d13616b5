"""Embedded simulator: views, coordinates, control mapping, infractions, determinism, expert."""

from __future__ import annotations

import json

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from efficientfuser.config import Config, ConfigError, SimConfig, config_from_dict
from efficientfuser.eval.records import (
    COLLISIONS_LAYOUT,
    COLLISIONS_VEHICLE,
    OUTSIDE_ROUTE_LANES,
    ROUTE_DEV,
    ROUTE_TIMEOUT,
    VEHICLE_BLOCKED,
)
from efficientfuser.road_option import LANEFOLLOW, LEFT, RIGHT, STRAIGHT
from efficientfuser.sim import topdown
from efficientfuser.sim.collect import collect
from efficientfuser.sim.drivers import BaselineDriver, Expert
from efficientfuser.sim.suites import Route, Traffic, get_suite, route_pool, training_routes
from efficientfuser.sim.world import SimWorld, run_episode
from tests.sim_drivers import ScriptedDriver

SHORT = get_suite("sim-short")


def _empty(route: Route) -> Route:
    return route.with_(density="none")


@pytest.fixture(scope="module")
def world():
    w = SimWorld(SimConfig(views="topdown"))
    yield w
    w.close()


def test_suites_are_fixed_and_complete():
    long = get_suite("sim-long")
    assert len(SHORT) == 32 and len(long) == 10
    assert len({r.route_id for r in SHORT + long}) == 42
    assert {r.scenario.split("-")[0] for r in SHORT} == {"intersection", "signal", "roundabout", "merge"}
    assert get_suite("sim-short") == SHORT  # rebuilt identically
    for r in long:
        assert 250 < r.path().length < 800


def test_training_routes_take_the_training_towns_in_turn():
    pool = route_pool("train")
    train = training_routes(3 * len(pool))
    assert [r.town.name for r in train[:5]] == ["classic", "meadow", "hillside", "riverside", "orchard"]
    assert [(r.map_name, r.nodes) for r in train[: len(pool)]] == [(r.map_name, r.nodes) for r in pool]
    assert not {r.seed for r in train} & {r.seed for r in SHORT}
    densities = {}  # each lap moves every route to the next density: three laps drive each in all three
    for i, r in enumerate(train):
        densities.setdefault(i % len(pool), set()).add(r.density)
    assert all(d == {"low", "medium", "high"} for d in densities.values())
    n = len(pool)
    assert all(a.density != b.density for a, b in zip(train[:n], train[n : 2 * n]))  # the second lap moves each on
    assert {r.density for r in training_routes(8, waiting=True)} == {"high"}


def test_plan_commands_follow_the_turn():
    by = {r.scenario: r for r in SHORT}
    for scenario, cmd in (
        ("intersection-left", LEFT),
        ("intersection-right", RIGHT),
        ("intersection-straight", STRAIGHT),
        ("roundabout-exit1", RIGHT),
        ("roundabout-exit3", LEFT),
    ):
        plan = by[scenario].path().global_plan(50.0)
        cmds = [c for _, c in plan]
        assert cmds[0] == LANEFOLLOW and cmds[-1] == LANEFOLLOW
        assert cmd in cmds and set(cmds) == {LANEFOLLOW, cmd}


def test_plan_has_a_point_at_every_arm_of_a_roundabout_ring():
    """CARLA's roundabouts have a junction at each arm, so the leaderboard's plan has a point
    there; the sim's ring is one junction, and ``junction_lanes`` adds those points (an
    intersection turn, one lane, is unchanged)."""
    by = {r.scenario: r.path() for r in SHORT}

    def gaps(plan):
        return [float(np.hypot(*np.subtract(a[0], b[0]))) for a, b in zip(plan, plan[1:])]

    for scenario in ("intersection-left", "intersection-straight", "intersection-right"):
        assert by[scenario].global_plan(50.0, True) == by[scenario].global_plan(50.0)
    for scenario, n_old, n_new in (("roundabout-exit2", 5, 8), ("roundabout-exit3", 5, 10)):
        old, new = by[scenario].global_plan(50.0), by[scenario].global_plan(50.0, True)
        assert (len(old), len(new)) == (n_old, n_new)
        assert old[:2] == new[:2] and old[-2:] == new[-2:]  # the same up to the ring and after it
        assert {c for _, c in new} == {c for _, c in old}
        assert max(gaps(old)[1:-2]) > 35 and max(gaps(new)[1:-2]) < 16  # inside the ring
    assert len(by["roundabout-exit1"].global_plan(50.0, True)) == len(by["roundabout-exit1"].global_plan(50.0)) + 2
    assert SimConfig().plan_ring_points


def test_sim_config_validates_with_dotted_names():
    with pytest.raises(ConfigError, match=r"sim\.main_size"):
        SimConfig(main_size=(8, 8))
    with pytest.raises(ConfigError, match=r"sim\.simulation_frequency"):
        SimConfig(policy_frequency=4, simulation_frequency=15)
    with pytest.raises(ConfigError, match=r"sim\.nope: unknown field"):
        config_from_dict({"sim": {"nope": 1}})
    with pytest.raises(ConfigError, match=r"sim\.trail_s: must be a number"):
        config_from_dict({"sim": {"trail_s": "long"}})
    assert config_from_dict(Config().to_dict()).sim == SimConfig()


def test_a_config_written_with_extra_sim_reads_it_as_the_sim_section():
    old = {
        "extra": {"sim": {"trail_s": 0.6, "planner_min_distance": 4.0, "planner_max_distance": 50.0}, "note": "kept"}
    }
    cfg = config_from_dict(old)
    assert cfg.sim.trail_s == 0.6 and cfg.extra == {"note": "kept"}
    assert config_from_dict(cfg.to_dict()) == cfg  # saved as the section
    with pytest.raises(ConfigError, match="extra.sim.planner_min_distance: 6.0 differs from agent"):
        config_from_dict({"extra": {"sim": {"planner_min_distance": 6.0}}})
    assert (
        config_from_dict(
            {"agent": {"planner_min_distance": 6.0}, "extra": {"sim": {"planner_min_distance": 6.0}}}
        ).agent.planner_min_distance
        == 6.0
    )
    with pytest.raises(ConfigError, match="extra.sim: the simulator's settings are the sim section now"):
        config_from_dict({"sim": {}, "extra": {"sim": {}}})


def test_views_have_configured_shapes_and_offroad_differs():
    cfg = SimConfig(views="topdown", main_size=(96, 160), focus_size=(64, 48))
    w = SimWorld(cfg)
    obs = w.reset(_empty(SHORT[0]))
    assert obs.front_rgb.shape == (96, 160, 3) and obs.front_rgb.dtype == np.uint8
    assert obs.focus_rgb.shape == (64, 48, 3) and obs.focus_rgb.dtype == np.uint8
    # ego on a straight spur, heading up: the road runs up the middle, grass at the sides
    img = obs.front_rgb
    road_px = img[10, 160 // 2 - 3]  # ahead, on the ego's own lane
    grass_px = img[10, 2]
    assert tuple(road_px) == topdown.ROAD
    assert tuple(grass_px) == topdown.OFFROAD
    # the ego itself is drawn below the centre (view centred ahead of it)
    ego_rows = np.nonzero(np.all(img == topdown.EGO, axis=-1))[0]
    assert len(ego_rows) and ego_rows.min() > 48
    w.close()


def test_coordinates_and_steering_sign(world):
    obs = world.reset(_empty(SHORT[0]))  # starts on the south arm, driving north
    assert abs(obs.compass) < 1e-6
    n0, e0 = obs.position
    for _ in range(5):
        obs = world.step((0.5, 0.0, 0.0))
    assert obs.position[0] > n0 + 2 and abs(obs.position[1] - e0) < 1e-6  # north = forward
    c0 = obs.compass
    for _ in range(3):
        obs = world.step((0.3, 0.5, 0.0))  # positive steer = right = clockwise compass
    assert obs.compass > c0 + 0.05 and obs.position[1] > e0
    for _ in range(20):
        obs = world.step((0.0, 0.0, 1.0))
    assert obs.speed == 0.0  # braking never reverses the car


def test_same_seed_and_actions_give_the_same_episode():
    controls = [(0.6, 0.02 * np.sin(i / 3), 0.0) for i in range(25)]
    runs = []
    for _ in range(2):
        res = run_episode(
            SHORT[9].with_(density="high"),
            ScriptedDriver(controls),
            SimConfig(views="topdown", timeout_base_s=5.0, timeout_per_m_s=0.0),
            record_frames=True,
        )
        runs.append(res)
    a, b = runs
    assert a.steps == b.steps and a.infractions == b.infractions
    assert a.route_completion == b.route_completion
    for (fa, ca), (fb, cb) in zip(a.frames, b.frames):
        assert np.array_equal(fa, fb) and np.array_equal(ca, cb)
    others = [np.any(np.all(f == topdown.OTHER, axis=-1)) for f, _ in a.frames]
    assert any(others)  # traffic was there and was identical


def test_collision_is_counted_and_ends_the_route(world):
    world.reset(_empty(SHORT[7]))
    ego = world.ego
    lane = world.env.road_map.lane(world.path.lanes[0])
    s = lane.local_coordinates(ego.position)[0] + 15.0
    parked = Vehicle(world.env.road, lane.position(s, 0.0), lane.heading_at(s), 0.0)
    world.env.road.vehicles.append(parked)
    while not world.done:
        world.step((1.0, 0.0, 0.0))
    res = world.result()
    assert len(res.infractions[COLLISIONS_VEHICLE]) == 1 and res.crashed
    assert res.route_completion < 50
    rec = res.to_record()
    assert rec["scores"]["score_penalty"] == pytest.approx(0.6)
    assert rec["infractions"][COLLISIONS_VEHICLE]


@pytest.mark.parametrize("speed", [0.0, 8.0])
def test_trail_shows_where_a_moving_car_was(speed):
    def trail_pixels(trail_s: float) -> int:
        w = SimWorld(SimConfig(views="topdown", trail_s=trail_s))
        w.reset(_empty(SHORT[7]))
        lane = w.env.road_map.lane(w.path.lanes[0])
        s = lane.local_coordinates(w.ego.position)[0] + 25.0
        w.env.road.vehicles.append(Vehicle(w.env.road, lane.position(s, 0.0), lane.heading_at(s), speed))
        for _ in range(4):
            obs = w.step((0.0, 0.0, 1.0))  # the ego stands; the other car drives on
        w.close()
        return int(np.all(obs.front_rgb == topdown.TRAIL, axis=-1).sum())

    assert SimConfig(trail_s=0.5).trail_steps == 2 and SimConfig().trail_steps == 0
    assert trail_pixels(0.0) == 0
    # 8 m/s at 5 Hz: 1.6 m a step, 0.6 s of trail = 4.8 m behind the car, ~10 x 4 px at the 64 m
    # view's 0.5 m/px (40 px measured); a car at rest hides its trail under its own box
    n = trail_pixels(0.6)
    assert (n > 20) if speed else (n == 0)
    with pytest.raises(ConfigError, match=r"sim\.trail_s"):
        SimConfig(trail_s=-1.0)


def test_offroad_gives_layout_outside_lanes_and_deviation(world):
    res = run_episode(_empty(SHORT[7]), ScriptedDriver([(0.5, 0.0, 0.0)] * 4 + [(0.5, -0.35, 0.0)]), world=world)
    assert res.infractions[COLLISIONS_LAYOUT]
    assert res.infractions[ROUTE_DEV] and not res.completed
    assert res.outside_lanes_percent > 0
    rec = res.to_record()
    assert rec["infractions"][OUTSIDE_ROUTE_LANES]
    assert rec["status"].startswith("Failed")


def test_timeout_and_blocked():
    cfg = SimConfig(timeout_base_s=3.0, timeout_per_m_s=0.0, blocked_s=100.0)
    res = run_episode(_empty(SHORT[0]), ScriptedDriver([(0.0, 0.0, 1.0)]), cfg)
    assert res.infractions[ROUTE_TIMEOUT] and res.duration_game == pytest.approx(3.0)
    cfg = SimConfig(blocked_s=2.0)
    res = run_episode(_empty(SHORT[0]), ScriptedDriver([(0.0, 0.0, 1.0)]), cfg)
    assert res.infractions[VEHICLE_BLOCKED] and not res.infractions[ROUTE_TIMEOUT]
    assert res.to_record()["status"] == "Failed - Agent got blocked"


def test_baseline_fails_turns_but_not_straights(world):
    by = {r.scenario: r for r in SHORT}
    turn = run_episode(_empty(by["intersection-left"]), BaselineDriver(), world=world)
    straight = run_episode(_empty(by["intersection-straight"]), BaselineDriver(), world=world)
    assert not turn.completed and turn.infractions[ROUTE_DEV]
    assert straight.completed


@pytest.mark.parametrize("i", [0, 16, 23, 27])
def test_expert_arrives(world, i):
    res = run_episode(SHORT[i], Expert(world.cfg), world=world)
    assert res.completed and not res.infractions[COLLISIONS_VEHICLE], res.infractions
    assert res.outside_lanes_percent < 5


def test_a_driver_that_does_not_look_drives_the_same_episode_without_images(world):
    """The expert reads no image, so its views are not drawn; drawing them changes nothing."""
    seen = {}

    def watch(obs, control, w):
        seen.setdefault(w.draw_views, []).append(obs.front_rgb is None and obs.focus_rgb is None)

    blind = run_episode(SHORT[9], Expert(world.cfg), world=world, on_step=watch)
    drawn = run_episode(SHORT[9], Expert(world.cfg), world=world, on_step=watch, views=True)
    assert all(seen[False]) and not any(seen[True])
    assert blind.controls == drawn.controls and blind.steps == drawn.steps > 10
    assert blind.infractions == drawn.infractions and blind.route_completion == drawn.route_completion
    assert world.draw_views  # the world is handed back drawing


def test_expert_waits_for_crossing_traffic(world):
    """A car timed to cross in front: the expert brakes (yields) at some point, no crash."""
    route = SHORT[7].with_(seed=2, traffic_override=Traffic(initial=0, rate=0.0, challenger=True))
    expert = Expert(world.cfg)
    waited, yielded_to = [], set()

    def watch(obs, control, w):
        waited.append(expert.waiting)
        assert (expert.conflict is not None) == expert.waiting  # it names the car it waits for
        if expert.conflict is not None:
            assert expert.conflict is not w.ego and expert.conflict in w.env.road.vehicles
            yielded_to.add(id(expert.conflict))

    res = run_episode(route, expert, world=world, on_step=watch)
    assert res.completed and not res.crashed
    assert sum(waited) >= 5 and len(yielded_to) >= 1


def test_run_on_makes_every_frame_up_to_the_routes_end_a_sample(tmp_path):
    from efficientfuser.config import load_config
    from efficientfuser.data.dataset import DrivingDataset
    from efficientfuser.data.sources import needed_future

    cfg = load_config("sim_demo")
    k = needed_future(cfg)  # 8: 4 waypoints x stride 2
    route = _empty(SHORT[0]).with_(route_id="t0")
    plain = collect([route], tmp_path / "plain", SimConfig(), noise_fraction=0.0)
    longer = collect([route], tmp_path / "run_on", SimConfig(), noise_fraction=0.0, run_on=k)
    assert longer.frames == plain.frames + k
    assert len(DrivingDataset(tmp_path / "plain", cfg, train=False)) == plain.frames - k
    assert len(DrivingDataset(tmp_path / "run_on", cfg, train=False)) == plain.frames
    ep = tmp_path / "run_on" / "t0"
    last = json.loads((ep / "measurements" / f"{longer.frames - 1:04d}.json").read_text())
    end = json.loads((tmp_path / "plain" / "t0" / "measurements" / f"{plain.frames - 1:04d}.json").read_text())
    # straight on north (CARLA's frame: y points south) past the end, at the arrival's speed
    assert last["y"] < end["y"] - 5 and last["x"] == pytest.approx(end["x"], abs=0.05)
    assert last["speed"] == pytest.approx(end["speed"], abs=0.1)
    assert np.load(ep / "supervision" / f"{longer.frames - 1:04d}.npz")["action"].tolist() == [0, 0, 0]


def test_collect_writes_tcp_episodes(tmp_path):
    pytest.importorskip("efficientfuser.data.writer")
    routes = [SHORT[16].with_(route_id="t0", density="low")]
    stats = collect(routes, tmp_path, noise_fraction=0.0, save_every=3)
    assert stats.kept == 1 and stats.frames > 5
    ep = tmp_path / "t0"
    meas = json.loads((ep / "measurements" / "0000.json").read_text())
    for key in ("x", "y", "theta", "speed", "x_target", "y_target", "target_command"):
        assert key in meas
    sup = np.load(ep / "supervision" / "0000.npz")
    assert sup["action"].shape == (3,)


def test_road_shortcuts_agree_with_highway_env():
    """TrafficRoad's neighbour search and collision pre-check skip only cars highway-env's own
    code would pass over: same neighbours, and every pair it finds touching is a close pair."""
    from highway_env.road.regulation import RegulatedRoad

    w = SimWorld(SimConfig(views="topdown"))
    try:
        obs = w.reset(SHORT[9].with_(density="high"))
        expert = Expert(w.cfg)
        expert.set_route(w.plan)
        road, checked, found, touching = w.env.road, 0, 0, 0
        dt = 1.0 / w.cfg.simulation_frequency
        for _ in range(60):
            for v in road.vehicles:
                pair = road.neighbour_vehicles(v)
                assert pair == RegulatedRoad.neighbour_vehicles(road, v)
                checked += 1
                found += pair != (None, None)
            pairs = set(road.close_pairs(dt))
            for i, a in enumerate(road.vehicles):
                for j in range(i + 1, len(road.vehicles)):
                    hit, will, _ = a._is_colliding(road.vehicles[j], dt)
                    if hit or will:
                        touching += 1
                        assert (i, j) in pairs
            if w.done:
                break
            obs = w.step(expert.step(obs))
        assert checked > 300 and found > 200 and touching > 0  # queued cars come within the pre-check
    finally:
        w.close()


def test_the_maps_say_where_traffic_appears_and_meets_the_ego():
    from efficientfuser.sim.towns import get_map

    merge = get_map("merge")
    assert merge.spawn_lanes() == [("M:a", "M:b", 0), ("M:r", "M:q", 0), ("M:q", "M:b", 0)]
    assert merge.challenger_lane == {"M:r": ("M:a", "M:b", 0)}
    cross = get_map("intersection")
    lanes = cross.spawn_lanes()
    assert len(lanes) == 4 and all(b in cross.entries_of["J00"] and a.startswith("J00:s") for a, b, _ in lanes)
    assert cross.is_u_turn("J00:s1", "J00:t1") and not cross.is_u_turn("J00:s1", "J00:t2")
    grid = get_map("grid")
    roads_between = [(a, b) for a, b, _ in grid.spawn_lanes() if a not in grid.entry_nodes]
    assert roads_between and all(b in set().union(*grid.entries_of.values()) for a, b in roads_between)
