"""Bench2Drive scores of leaderboard-2.0 result shards: hand-made records and metric files with
hand-computed driving score, success rate, efficiency, comfort and abilities."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from efficientfuser.cli import main
from efficientfuser.eval import b2d_results as R
from efficientfuser.eval import bench2drive_scores as B
from efficientfuser.eval import smoothness as S
from efficientfuser.eval.records import ResultsError


def record(route: int, status: str = "Completed", composed: float = 100.0, score_route: float = 100.0, **infractions):
    """A leaderboard-2.0 record of RouteScenario_<route>_rep0 (every infraction list empty
    unless given)."""
    lists = {key: [] for key in R.INFRACTION_KEYS}
    lists.update(infractions)
    return {
        "index": route,
        "route_id": f"RouteScenario_{route}_rep0",
        "scenario_name": "Any_1",
        "save_name": f"RouteScenario_{route}_rep0_Town12_Any_1_0_01_01_00_00_00",
        "status": status,
        "num_infractions": sum(len(v) for v in lists.values()),
        "infractions": lists,
        "scores": {"score_route": score_route, "score_penalty": composed / score_route, "score_composed": composed},
        "meta": {"route_length": 100.0, "duration_game": 10.0, "duration_system": 20.0},
    }


def speed(*percent: float) -> list[str]:
    return [f"Average speed is {p}% of the surrounding traffic's one" for p in percent]


def write_shard(path, records):
    path.write_text(json.dumps({"_checkpoint": {"records": records, "progress": [len(records), 220]}}))
    return path


# ----------------------------------------------------------------------------------------------
# merging, driving score, success rate


def test_two_shards_merge_sorted_with_a_duplicate_kept_and_warned(tmp_path):
    write_shard(tmp_path / "eval_0.json", [record(10, composed=50.0, score_route=100.0), record(2)])
    write_shard(tmp_path / "eval_1.json", [record(3, "Failed - Agent got blocked", 20.0, 40.0), record(2)])
    (tmp_path / "merged.json").write_text("not read")
    results = R.read_folder(tmp_path)
    assert [p.name for p in results.files] == ["eval_0.json", "eval_1.json"]
    # sorted by the route_id string, descending, as Bench2Drive's merged.json lists them
    assert [r["route_id"] for r in results.records] == [
        "RouteScenario_3_rep0",
        "RouteScenario_2_rep0",
        "RouteScenario_2_rep0",
        "RouteScenario_10_rep0",
    ]
    assert results.duplicated() == {"RouteScenario_2_rep0": ["eval_0.json: record 1", "eval_1.json: record 1"]}
    summary = B.bench2drive_summary(results)
    # both records of route 2 count: (50 + 100 + 20 + 100) / 220, successes 10, 2, 2
    assert summary["driving_score"] == pytest.approx(270.0 / 220)
    assert summary["success_rate"] == pytest.approx(300.0 / 220)
    assert summary["missing_routes"] == 217 and summary["duplicated_routes"] == ["RouteScenario_2_rep0"]
    assert any(
        w.startswith("RouteScenario_2_rep0: 2 records (eval_0.json: record 1; eval_1.json") for w in summary["warnings"]
    )
    assert "217 of the 220 routes are missing" in " ".join(summary["warnings"])
    merged = json.loads(B.write_merged(results).read_text())
    assert merged["eval num"] == 4 and merged["success rate"] == pytest.approx(3 / 220)
    assert merged["driving score"] == pytest.approx(270.0 / 220)
    assert all("index" not in r for r in merged["_checkpoint"]["records"])
    assert len(R.read_folder(tmp_path).records) == 4  # the merged file is never read as a shard


def test_success_needs_completed_and_no_infraction_but_min_speed():
    assert B.route_succeeded(record(1, "Perfect"))
    assert B.route_succeeded(record(1, min_speed_infractions=speed(50.0)))
    assert not B.route_succeeded(record(1, route_timeout=["timed out"]))
    assert not B.route_succeeded(record(1, scenario_timeouts=["scenario timed out"]))
    assert not B.route_succeeded(record(1, "Failed - TickRuntime", 30.0, 30.0))
    records = [record(1), record(2, collisions_vehicle=["hit"], composed=60.0), record(3, "Failed", 10.0, 10.0)]
    assert B.driving_score(records) == pytest.approx(170.0 / 220)
    assert B.success_rate(records) == pytest.approx(100.0 / 220)


# ----------------------------------------------------------------------------------------------
# efficiency


def test_efficiency_is_the_mean_of_route_means_of_the_min_speed_percentages():
    records = [
        record(1, min_speed_infractions=speed(62.41, 100, 1500.0)),  # 1500 > 1000: left out -> 81.205
        record(2, min_speed_infractions=speed(40.0)),
        record(3),  # no message: not counted
        record(4, min_speed_infractions=speed(2000.0)),  # every value over the cap: left out
    ]
    assert B.min_speed_percentages(records[0]) == [62.41, 100.0]
    value, capped = B.efficiency(records)
    assert value == pytest.approx((81.205 + 40.0) / 2)
    assert capped == ["RouteScenario_4_rep0"]
    assert B.efficiency([record(1)]) == (None, [])


# ----------------------------------------------------------------------------------------------
# Savitzky-Golay and comfort


def test_savgol_filter_equals_scipy():
    x = [0.0, 1.0, 4.0, 2.0, 3.0, 7.0, 5.0, 6.0, 8.0, 9.0]
    # scipy.signal.savgol_filter(x, 7, 2) gave these (scipy 1.17.1)
    smooth = [0.11904761904761602, 1.2857142857142847, 2.357142857142858, 3.333333333333336, 4.190476190476194]
    smooth += [4.619047619047624, 5.90476190476191, 6.92857142857143, 7.85714285714286, 8.690476190476197]
    # scipy.signal.savgol_filter(x, 7, 2, deriv=1, delta=0.1) gave these
    slope = [12.142857142857165, 11.19047619047621, 10.238095238095251, 9.28571428571429, 7.857142857142861]
    slope += [7.857142857142859, 10.714285714285717, 9.761904761904779, 8.80952380952383, 7.8571428571428825]
    # scipy.signal.savgol_filter(x[:6], 6, 2) gave these (an even window)
    even = [0.46428571428571386, 1.0785714285714283, 1.9428571428571426, 3.0571428571428574]
    even += [4.421428571428573, 6.035714285714287]
    np.testing.assert_allclose(S.savgol_filter(x, 7, 2), smooth, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(S.savgol_filter(x, 7, 2, deriv=1, delta=0.1), slope, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(S.savgol_filter(x[:6], 6, 2), even, rtol=1e-12, atol=1e-12)


def metric_info(lon_acc) -> dict:
    """A metric_info.json of a car heading along +x with this longitudinal acceleration."""
    return {
        str(step): {
            "acceleration": [float(a), 0.0, 0.0],
            "angular_velocity": [0.0, 0.0, 0.0],
            "forward_vector": [1.0, 0.0, 0.0],
            "right_vector": [0.0, 1.0, 0.0],
            "location": [0.0, 0.0, 0.0],
            "rotation": [0.0, 0.0, 0.0],
        }
        for step, a in enumerate(lon_acc, 1)
    }


SMOOTH = [0.5] * 60  # three stretches of 20, all steady
# the second stretch oscillates (longitudinal jerk far over 4.13 m/s^3); the last 5 samples, a
# partial stretch, are dropped however wild
JERKY = [0.5] * 20 + [0.5 + np.sin(2 * np.pi * k / 8) for k in range(20)] + [0.5] * 20 + [9.0, -9.0] * 2 + [9.0]


def test_a_smooth_drive_passes_and_a_jerky_stretch_fails():
    smooth = S.metric_arrays(metric_info(SMOOTH), "smooth")
    jerky = S.metric_arrays(metric_info(JERKY), "jerky")
    assert S.route_smoothness(smooth) == 1.0
    assert S.route_smoothness(jerky) == pytest.approx(2 / 3)
    middle = S.smoothed_quantities(*(jerky[f][20:40] for f in S.METRIC_FIELDS))
    assert np.abs(middle["lon_jerk"]).max() > 4.13 and np.abs(middle["lon_acc"]).max() < 2.40
    assert B.comfort([smooth, jerky]) == pytest.approx(100 * (1 + 2 / 3) / 2)
    # a drive of at most 20 samples is one stretch: all or nothing
    assert S.route_smoothness(S.metric_arrays(metric_info([0.5] * 5), "short")) == 1.0
    assert S.route_smoothness(S.metric_arrays(metric_info([0.5, 3.0, 0.5, 3.0, 0.5]), "short")) == 0.0
    with pytest.raises(ValueError, match="bad: step 1: angular_velocity"):
        S.metric_arrays({**metric_info([0.5] * 3), "1": {**metric_info([0.5])["1"], "angular_velocity": [0.0]}}, "bad")


# ----------------------------------------------------------------------------------------------
# abilities

ROUTES_XML = """<routes>
{}
</routes>"""
ROUTE = """<route id="{id}" town="{town}"><waypoints><position x="0" y="0" z="0"/><position x="10" y="0" z="0"/>
</waypoints><scenarios><scenario name="{type}_1" type="{type}"><trigger_point x="0" y="0" z="0" yaw="0"/>
</scenario></scenarios></route>"""
# id: scenario type (abilities)
TYPES = {
    1: "Accident",  # Overtaking: succeeds
    2: "ParkingExit",  # Merging: fails
    3: "ControlLoss",  # Emergency_Brake: succeeds
    4: "InvadingTurn",  # Give_Way: succeeds
    5: "BlockedIntersection",  # Emergency_Brake and Traffic_Signs: fails at 80 % done, no light or stop run
    6: "T_Junction",  # Traffic_Signs: succeeds
    7: "VanillaNonSignalizedTurn",  # Traffic_Signs: no record, skipped
    8: "SignalizedJunctionLeftTurn",  # Merging and Traffic_Signs: fails, ran a red light
}


def routes_file(tmp_path):
    path = tmp_path / "routes.xml"
    towns = {i: "Town12" if i % 2 else "Town05" for i in TYPES}
    path.write_text(ROUTES_XML.format("\n".join(ROUTE.format(id=i, town=towns[i], type=t) for i, t in TYPES.items())))
    return path


ABILITY_RECORDS = [
    record(1),
    record(2, "Failed - Agent got blocked", 30.0, 30.0),
    record(3),
    record(4, min_speed_infractions=speed(70.0)),
    record(5, "Failed - Agent got blocked", 80.0, 80.0),
    record(6),
    record(8, "Completed", 70.0, red_light=["ran a red light"]),
]


def test_abilities_skip_missing_routes_and_credit_a_junction_passed(tmp_path):
    routes = R.read_routes(routes_file(tmp_path))
    assert [r.scenario_type for r in routes] == list(TYPES.values())
    plain = B.ability_scores(routes, ABILITY_RECORDS)
    expected = {"Overtaking": 100.0, "Merging": 0.0, "Emergency_Brake": 50.0, "Give_Way": 100.0}
    assert {k: plain[k] for k in expected} == expected
    assert plain["Traffic_Signs"] == pytest.approx(100 / 3)  # route 6 of 5, 6, 8
    assert plain["mean"] == pytest.approx((100 + 0 + 50 + 100 + 100 / 3) / 5)
    assert plain["skipped"] == 1 and plain["skipped_routes"] == ["7"]
    assert plain["counts"]["Traffic_Signs"] == {"successes": 1, "routes": 3}
    assert plain["traffic_signs_junction_credit"] is False
    # the first junction is reached at half the route: route 5 (80 % done, no light or stop
    # run) earns the credit, route 8 (a red light) does not; the total does not grow
    asked = []
    credited = B.ability_scores(routes, ABILITY_RECORDS, junction=lambda route: asked.append(route.route_id) or 0.5)
    assert sorted(asked) == ["5", "8"]
    assert credited["Traffic_Signs"] == pytest.approx(200 / 3)
    assert credited["counts"]["Traffic_Signs"] == {"successes": 2, "routes": 3}
    assert credited["traffic_signs_junction_credit"] is True and credited["junction_credits"] == 1
    assert credited["Emergency_Brake"] == 50.0


class FakeWaypoint:
    def __init__(self, is_junction: bool) -> None:
        self.is_junction = is_junction


def test_junction_completion_with_a_fake_route_planner():
    legs = {("a", "b"): [False] * 10, ("b", "c"): [False] * 3 + [True] + [False] * 26}

    def trace(start, end):
        return [(FakeWaypoint(j), "LANEFOLLOW") for j in legs[(start, end)]]

    # the first junction waypoint is the 14th of 40: (14 + 8) / 40
    assert B.junction_completion(["a", "b", "c"], trace) == pytest.approx(22 / 40)
    with pytest.raises(ValueError, match="no junction"):
        B.junction_completion(["a", "b"], trace)


def test_without_carla_there_is_no_junction_credit(monkeypatch):
    monkeypatch.setitem(sys.modules, "carla", None)  # import carla raises ImportError
    assert B.carla_junction_completion() is None


# ----------------------------------------------------------------------------------------------
# the command


def scored_folder(tmp_path):
    shards = tmp_path / "results"
    shards.mkdir()
    write_shard(shards / "eval_0.json", ABILITY_RECORDS[:4])
    write_shard(shards / "eval_1.json", ABILITY_RECORDS[4:])
    metrics = tmp_path / "metrics"
    for i, r in enumerate(ABILITY_RECORDS):
        (metrics / r["save_name"]).mkdir(parents=True)
        (metrics / r["save_name"] / "metric_info.json").write_text(json.dumps(metric_info(JERKY if i == 0 else SMOOTH)))
    return shards, metrics


def test_score_bench2drive_json(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "carla", None)
    shards, metrics = scored_folder(tmp_path)
    argv = ["score", "--bench2drive", str(shards), "--metric-dir", str(metrics), "--routes", str(routes_file(tmp_path))]
    assert main([*argv, "--json"]) == 0
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert {"driving_score", "success_rate", "efficiency", "comfort", "ability"} <= set(out)
    assert out["driving_score"] == pytest.approx((100 + 30 + 100 + 100 + 80 + 100 + 70) / 220)
    assert out["success_rate"] == pytest.approx(400 / 220)
    assert out["efficiency"] == pytest.approx(70.0) and out["efficiency_routes"] == 1
    assert out["comfort"] == pytest.approx(100 * (2 / 3 + 6) / 7)
    assert out["ability"]["traffic_signs_junction_credit"] is False
    assert out["ability"]["Traffic_Signs"] == pytest.approx(100 / 3)
    assert out["merged_file"] == str(shards / "merged.json") and (shards / "merged.json").is_file()
    assert "without Bench2Drive 0.0.4's junction credit" in captured.err
    assert "213 of the 220 routes are missing" in captured.err
    assert main(argv) == 0  # the table; merged.json is not read back as a shard
    table = capsys.readouterr().out
    assert "driving score" in table and "7 routes, 213 of 220 missing" in table and "Traffic_Signs" in table
    assert main(["score", "--bench2drive", str(shards), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["comfort"] is None and out["ability"] is None


def refused(capsys, argv, fragment):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and fragment in err, err
    return err


def test_bad_inputs_are_one_line_and_exit_2(tmp_path, capsys):
    folder = tmp_path / "shards"
    folder.mkdir()
    refused(capsys, ["score", "--bench2drive", str(folder)], f"{folder}: no *.json result shards")
    (folder / "eval_0.json").write_text("{not json")
    refused(capsys, ["score", "--bench2drive", str(folder)], f"{folder / 'eval_0.json'}: not valid JSON")
    bad = record(1)
    del bad["scores"]
    write_shard(folder / "eval_0.json", [bad])
    refused(
        capsys,
        ["score", "--bench2drive", str(folder)],
        "eval_0.json: record 0 (route_id='RouteScenario_1_rep0'): scores: missing",
    )
    write_shard(folder / "eval_0.json", [record(1, min_speed_infractions=["Average speed is low"])])
    refused(capsys, ["score", "--bench2drive", str(folder)], "infractions.min_speed_infractions: no percentage")
    write_shard(folder / "eval_0.json", [record(1)])
    metrics = tmp_path / "metrics"
    missing = metrics / record(1)["save_name"] / "metric_info.json"
    refused(capsys, ["score", "--bench2drive", str(folder), "--metric-dir", str(metrics)], f"{missing}: no such file")
    refused(capsys, ["score", "--bench2drive", str(folder / "eval_0.json")], "not a folder")
    refused(capsys, ["score", "--bench2drive", str(folder), str(folder)], "--bench2drive: give one folder")
    refused(capsys, ["score", str(folder / "eval_0.json"), "--routes", "r.xml"], "--routes: only with --bench2drive")
    with pytest.raises(ResultsError, match="route_id: must read RouteScenario_<id>_rep<n>"):
        R.check_record({**record(1), "route_id": "Route1"}, "x.json: record 0")
