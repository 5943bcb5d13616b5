"""The towns and their splits: the generator's variety, the suites of each split, and the
protocol (nothing trains or chooses in a test town)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from efficientfuser import cli
from efficientfuser.config import Config, ConfigError, load_config
from efficientfuser.data.writer import EPISODE_META, episodes_of_split
from efficientfuser.demo import check_suites
from efficientfuser.eval.calibrate import refuse_test_data
from efficientfuser.sim.curve_lane import CurveLane
from efficientfuser.sim.driver_factory import DriverSpec
from efficientfuser.sim.evaluation import evaluate_routes
from efficientfuser.sim.routes import wrap
from efficientfuser.sim.suites import SUITES, data_routes, describe_suites, get_suite, repeated, route_pool
from efficientfuser.sim.town_builder import TownPlan, build_town
from efficientfuser.sim.towns import TOWNS, describe_town, get_map, get_town


def test_the_splits_and_the_test_town_mirrors_town05():
    splits = [t.split for t in TOWNS]
    assert splits.count("train") >= 4 and splits.count("val") == 1 and splits.count("test") >= 1
    test = describe_town(next(t for t in TOWNS if t.split == "test"))
    kinds = test["junction_kinds"]
    assert kinds.get("signal", 0) + kinds.get("signal3", 0) >= 2  # signalised junctions
    assert kinds.get("intersection", 0) + kinds.get("intersection3", 0) >= 1  # unsignalised ones
    assert kinds["roundabout"] >= 1 and kinds["merge"] == 1
    assert test["lights"] == len(get_map("harbour").stop_lines) > 0


def test_the_generator_is_seeded_and_the_seed_matters():
    plan = TownPlan((("signal", "roundabout"),), seed=5, ramp=True)
    a, b = build_town("t", plan), build_town("t", plan)
    c = build_town("t", TownPlan((("signal", "roundabout"),), seed=6, ramp=True))
    lanes = lambda m: np.array([lane.position(lane.length / 2, 0.0) for lane in m.network.lanes_list()])  # noqa: E731
    np.testing.assert_array_equal(lanes(a), lanes(b))
    assert a.look == b.look and a.scenery == b.scenery
    assert lanes(a).shape == lanes(c).shape and not np.allclose(lanes(a), lanes(c))
    assert a.look != c.look


def test_the_towns_vary_angles_radii_curves_arms_and_looks():
    generated = [get_map(t.name) for t in TOWNS if t.plan is not None]
    off_right = [
        abs(math.degrees(float(wrap(a - k * math.pi / 2))))
        for m in generated
        for j, arms in m.arm_angles.items()
        if m.junction_kind[j] != "roundabout"
        for k, a in arms.items()
    ]
    assert max(off_right) > 5  # junction arms at other angles than 90 degrees
    radii = {round(r_out - 2.0, 1) for m in generated for _, _, r_out in m.junction_discs}
    assert len(radii) >= 2  # roundabouts of several radii
    roads = [
        lane
        for m in generated
        for a, to in m.network.graph.items()
        for b, lanes in to.items()
        if (a, b) not in m.junction_of
        for lane in lanes
    ]
    bends = [abs(math.degrees(float(wrap(r.heading_at(r.length) - r.heading_at(0))))) for r in roads]
    assert max(bends) > 10  # curved roads
    three_arm = [j for m in generated for j, arms in m.arm_angles.items() if len(arms) == 3]
    assert three_arm
    looks = {m.look for m in generated}
    assert len(looks) == len(generated)
    assert all(len(m.scenery) > 20 for m in generated)
    assert len({m.green_scale for m in generated}) == len(generated)  # light timings differ


def test_curve_lane_coordinates_round_trip():
    lane = CurveLane((0.0, 0.0), 0.0, (20.0, 20.0), math.pi / 2)
    assert lane.heading_at(0.0) == pytest.approx(0.0, abs=0.02)
    assert lane.heading_at(lane.length) == pytest.approx(math.pi / 2, abs=0.02)
    for s, lat in ((3.0, 0.5), (lane.length / 2, -1.2), (lane.length - 1.0, 1.0)):
        got = lane.local_coordinates(lane.position(s, lat))
        assert got == pytest.approx((s, lat), abs=0.05)
    straight = CurveLane((0.0, 0.0), 0.0, (30.0, 0.0), 0.0)
    assert straight.length == pytest.approx(30.0, abs=1e-6)
    assert straight.local_coordinates((-5.0, 1.0)) == pytest.approx((-5.0, 1.0))  # before the start
    assert straight.local_coordinates((34.0, -2.0)) == pytest.approx((34.0, -2.0))  # past the end


def test_suites_per_split():
    listed = describe_suites()
    assert {n: (s["split"], s["towns"]) for n, s in listed.items()} == {
        "sim-short": ("train", ["classic"]),
        "sim-long": ("train", ["classic"]),
        "val-short": ("val", ["lakeside"]),
        "test-short": ("test", ["harbour"]),
        "test-long": ("test", ["harbour"]),
    }
    short = get_suite("test-short")
    assert len(short) == 32 and {r.map_name for r in short} == {"harbour"}
    scenarios = [r.scenario for r in short]
    assert sum(s.startswith("signal-") for s in scenarios) == 9
    assert sum(s.startswith(("signal-", "intersection-")) for s in scenarios) == 21
    assert sum(s.startswith("roundabout") for s in scenarios) == 6
    assert sum(s.startswith("merge") for s in scenarios) == 5
    road = get_map("harbour")
    for r in get_suite("test-long"):
        crossed = {road.junction_of[li[:2]] for li in r.lanes() if li[:2] in road.junction_of}
        assert 3 <= len(crossed) <= 5
    for name in SUITES:
        for r in get_suite(name):
            assert r.path().length > 50  # every route expands to a drivable path


def test_data_routes_stay_out_of_the_test_towns():
    train = {r.town.split for r in route_pool("train")}
    assert train == {"train"} and len({r.map_name for r in route_pool("train")}) > 6
    assert {r.town.name for r in data_routes("heldout", 10, 4)} == {"lakeside"}
    assert {r.town.split for r in data_routes("expert", 60, 20)} == {"train"}
    assert {r.town.name for r in data_routes("expert", 5, 0, town="meadow")} == {"meadow"}
    with pytest.raises(ConfigError, match="--town: harbour is a test town"):
        data_routes("interventions", 5, 0, town="harbour")
    with pytest.raises(ConfigError, match="--town: unknown town"):
        get_town("atlantis")


def test_collect_in_a_test_town_is_one_line_exit_2(tmp_path, capsys):
    assert cli.main(["collect", "--town", "harbour", "--out", str(tmp_path / "d"), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "harbour is a test town" in err[0]
    assert not (tmp_path / "d").exists()


def test_calibration_refuses_test_town_drives(tmp_path):
    (tmp_path / "r0").mkdir()
    (tmp_path / "r0" / EPISODE_META).write_text(json.dumps({"town": "harbour", "split": "test"}))
    assert episodes_of_split([tmp_path], "test") == [(tmp_path / "r0", "harbour")]
    with pytest.raises(ConfigError, match="test town harbour"):
        refuse_test_data([str(tmp_path)], "--data", "calibrates")
    refuse_test_data([str(tmp_path / "nothing")], "--data", "calibrates")  # no episode: fine


def test_the_demo_chooses_on_validation_and_reports_on_test():
    cfg = load_config("sim_demo")
    assert (cfg.demo.suite, cfg.demo.val_suite) == ("test-short", "val-short")
    check_suites(cfg)
    bad = load_config("sim_demo", ["demo.val_suite=test-long"])
    with pytest.raises(ConfigError, match="demo.val_suite: test-long is a test suite"):
        check_suites(bad)


def test_records_name_town_repetition_and_seed():
    routes = repeated(get_suite("test-short")[28:29], 2)  # a merge: a short drive
    records = evaluate_routes(DriverSpec("expert", Config(), None), routes, workers=1, progress=False)
    metas = [r["meta"] for r in records]
    assert [(m["town"], m["repetition"]) for m in metas] == [("harbour", 0), ("harbour", 1)]
    assert [m["traffic_seed"] for m in metas] == [r.seed for r in routes]
    assert all(r["scores"]["score_composed"] == 100.0 for r in records)


def test_towns_and_suites_commands(capsys):
    assert cli.main(["sim", "towns", "--json"]) == 0
    towns = json.loads(capsys.readouterr().out)
    assert [t["name"] for t in towns] == [t.name for t in TOWNS]
    assert all({"name", "split", "junctions", "lights"} <= set(t) for t in towns)
    assert cli.main(["sim", "suites", "--json"]) == 0
    suites = json.loads(capsys.readouterr().out)
    assert suites["test-short"]["split"] == "test" and suites["val-short"]["towns"] == ["lakeside"]


def test_render_a_town_writes_its_picture_and_frames(tmp_path, capsys):
    out = tmp_path / "r"
    assert cli.main(["sim", "render", "--town", "meadow", "--route", "0", "--every", "40", "--out", str(out)]) == 0
    assert (out / "town.png").stat().st_size > 5000
    assert sorted(p.name for p in (out / "front").iterdir())[0] == "0000.png"
    assert "meadow_000" in capsys.readouterr().out


def test_a_demo_folder_goes_on_only_with_its_own_recipe(tmp_path, capsys):
    from efficientfuser.demo import DEMO_RECIPE, claim_demo_folder

    out = tmp_path / "demo"
    out.mkdir()
    claim_demo_folder(load_config("sim_demo"), out)
    assert (out / DEMO_RECIPE).exists()
    claim_demo_folder(load_config("sim_demo"), out)  # the same recipe: goes on
    with pytest.raises(ConfigError, match=r"demo.repetitions \(there: 3, given: 2\)"):
        claim_demo_folder(load_config("sim_demo", ["demo.repetitions=2"]), out)
    old = tmp_path / "old"
    (old / "data").mkdir(parents=True)  # an earlier version's demo: no recipe file
    assert cli.main(["demo", "--out", str(old)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"holds files but no {DEMO_RECIPE}" in err[0]
