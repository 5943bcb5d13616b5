"""Scoring of leaderboard 1.0 results: hand-computed numbers for a hand-made two-route file."""

from __future__ import annotations

import json
import math

import pytest

from efficientfuser.eval import records as R
from efficientfuser.eval.results import merge_results, read_results, summarize_files, write_results
from efficientfuser.eval.scoring import driven_km, leaderboard_global_record, route_km, route_multipliers, summarize

# Route 0: 400 m, completed, one vehicle collision and one red light:
#   penalty 0.60 * 0.70 = 0.42, composed 100 * 0.42 = 42, driven 0.4 km.
# Route 1: 500 m, 40 % done, one pedestrian collision, 10 % outside lanes, then deviated:
#   penalty 0.50 * (1 - 0.10) = 0.45, composed 40 * 0.45 = 18, driven 0.2 km.
HAND_FILE = {
    "_checkpoint": {
        "global_record": {},
        "progress": [2, 2],
        "records": [
            {
                "route_id": "RouteScenario_0",
                "index": 0,
                "status": "Completed",
                "infractions": {
                    "collisions_layout": [],
                    "collisions_pedestrian": [],
                    "collisions_vehicle": [
                        "Agent collided against object with type=vehicle.tesla.model3 and id=201 at (x=1, y=2, z=0)"
                    ],
                    "outside_route_lanes": [],
                    "red_light": ["Agent ran a red light 3 at (x=4, y=5, z=0)"],
                    "route_dev": [],
                    "route_timeout": [],
                    "stop_infraction": [],
                    "vehicle_blocked": [],
                },
                "scores": {"score_route": 100.0, "score_penalty": 0.42, "score_composed": 42.0},
                "meta": {"route_length": 400.0, "duration_game": 60.0, "duration_system": 90.0},
            },
            {
                "route_id": "RouteScenario_1",
                "index": 1,
                "status": "Failed - Agent deviated from the route",
                "infractions": {
                    "collisions_layout": [],
                    "collisions_pedestrian": [
                        "Agent collided against object with type=walker.pedestrian.0001 and id=7 at (x=0, y=0, z=0)"
                    ],
                    "collisions_vehicle": [],
                    "outside_route_lanes": [
                        "Agent went outside its route lanes for about 20.0 meters (10.0% of the completed route)"
                    ],
                    "red_light": [],
                    "route_dev": ["Agent deviated from the route at (x=9, y=9, z=0)"],
                    "route_timeout": [],
                    "stop_infraction": [],
                    "vehicle_blocked": [],
                },
                "scores": {"score_route": 40.0, "score_penalty": 0.45, "score_composed": 18.0},
                "meta": {"route_length": 500.0, "duration_game": 30.0, "duration_system": 50.0},
            },
        ],
    },
    "entry_status": "Finished with agent errors",
    "eligible": True,
    "sensors": [],
    "values": [],
}


def _write(path, data):
    path.write_text(json.dumps(data))
    return path


@pytest.fixture
def hand_file(tmp_path):
    return _write(tmp_path / "results.json", HAND_FILE)


def test_summary_of_hand_made_file(hand_file):
    s = summarize(read_results(hand_file))
    assert s["routes"] == 2 and s["completed"] == 1
    assert s["driving_score"] == pytest.approx(30.0)  # (42 + 18) / 2
    assert s["route_completion"] == pytest.approx(70.0)  # (100 + 40) / 2
    assert s["infraction_penalty"] == pytest.approx(0.435)  # (0.42 + 0.45) / 2
    assert s["km_driven"] == pytest.approx(0.6)  # 0.4 + 0.2
    per_km = s["infractions_per_km"]  # sum over routes of count / km
    assert per_km["collisions_vehicle"] == pytest.approx(2.5)  # 1 / 0.4
    assert per_km["red_light"] == pytest.approx(2.5)
    assert per_km["collisions_pedestrian"] == pytest.approx(5.0)  # 1 / 0.2
    assert per_km["outside_route_lanes"] == pytest.approx(5.0)
    assert per_km["route_dev"] == pytest.approx(5.0)
    assert per_km["collisions_layout"] == 0 and per_km["vehicle_blocked"] == 0
    assert set(per_km) == set(R.INFRACTION_KEYS)
    pooled = s["infractions_per_km_pooled"]  # total count / total km
    assert pooled["collisions_vehicle"] == pytest.approx(1 / 0.6)
    assert pooled["route_dev"] == pytest.approx(1 / 0.6)
    pen = s["penalties"]  # mean over routes of 1 - factor
    assert pen["collisions_vehicle"] == pytest.approx(0.20)  # (0.4 + 0) / 2
    assert pen["red_light"] == pytest.approx(0.15)  # (0.3 + 0) / 2
    assert pen["collisions_pedestrian"] == pytest.approx(0.25)
    assert pen["outside_route_lanes"] == pytest.approx(0.05)  # (0 + 0.1) / 2
    assert pen["collisions_layout"] == 0 and pen["stop_infraction"] == 0
    assert s["std_dev"]["score_composed"] == pytest.approx(math.sqrt(288.0))  # (12^2 + 12^2) / 1
    assert s["driving_score_stderr"] == pytest.approx(math.sqrt(288.0) / math.sqrt(2))
    assert s["statuses"] == {"Completed": 1, "Failed - Agent deviated from the route": 1}


def test_per_km_floor_for_a_route_barely_started():
    rec = R.make_record(
        "r",
        0,
        {"collisions_layout": ["hit a pole"]},
        route_completion=0.0,
        route_length=300.0,
        duration_game=1.0,
        duration_system=1.0,
    )
    # 0 km driven is floored at 0.001 km: one collision counts 1000 per km
    assert summarize([rec])["infractions_per_km"]["collisions_layout"] == pytest.approx(1000.0)


def test_make_record_reproduces_the_hand_scores():
    r0 = R.make_record(
        "RouteScenario_0",
        0,
        {"collisions_vehicle": ["c"], "red_light": ["r"]},
        route_completion=100.0,
        route_length=400.0,
        duration_game=60.0,
        duration_system=90.0,
    )
    r1 = R.make_record(
        "RouteScenario_1",
        1,
        {"collisions_pedestrian": ["p"], "route_dev": ["d"]},
        route_completion=40.0,
        route_length=500.0,
        duration_game=30.0,
        duration_system=50.0,
        outside_lanes_percent=10.0,
    )
    assert r0["status"] == "Completed"
    assert r0["scores"] == pytest.approx({"score_route": 100.0, "score_penalty": 0.42, "score_composed": 42.0})
    assert r1["status"] == "Failed - Agent deviated from the route"
    assert r1["scores"] == pytest.approx({"score_route": 40.0, "score_penalty": 0.45, "score_composed": 18.0})
    # the outside-lanes message is written as the leaderboard writes it: 10 % of 200 m driven
    assert r1["infractions"]["outside_route_lanes"] == [
        "Agent went outside its route lanes for about 20.0 meters (10.0% of the completed route)"
    ]
    assert r1["meta"] == {"route_length": 500.0, "duration_game": 30.0, "duration_system": 50.0}
    assert set(r0["infractions"]) == set(R.INFRACTION_KEYS)
    # and summarising the built records gives the same numbers as the hand-made file
    assert summarize([r0, r1])["driving_score"] == pytest.approx(30.0)


@pytest.mark.parametrize(
    "infractions, status",
    [
        ({}, "Failed"),
        ({"vehicle_blocked": ["b"]}, "Failed - Agent got blocked"),
        ({"route_timeout": ["Route timeout."]}, "Failed - Agent timed out"),
        ({"route_timeout": ["t"], "route_dev": ["d"]}, "Failed - Agent deviated from the route"),
    ],
)
def test_failure_statuses(infractions, status):
    rec = R.make_record("r", 0, infractions, 55.0, 100.0, 1.0, 1.0)
    assert rec["status"] == status
    assert rec["scores"]["score_route"] == 55.0 and rec["scores"]["score_penalty"] == 1.0


def test_repeated_infractions_multiply_and_status_override():
    rec = R.make_record(
        "r",
        3,
        {"collisions_layout": ["a", "b"], "stop_infraction": ["s"]},
        100.0,
        100.0,
        1.0,
        1.0,
        status=R.STATUS_SIMULATION_CRASHED,
    )
    assert rec["scores"]["score_penalty"] == pytest.approx(0.65 * 0.65 * 0.80)
    assert rec["status"] == "Failed - Simulation crashed"


@pytest.mark.parametrize("message", [None, "Agent went outside its route lanes"])
def test_the_multipliers_scoring_reads_back_are_the_ones_the_record_applied(message):
    rec = R.make_record(
        "r",
        0,
        {"collisions_layout": ["a", "b"], "red_light": ["r"], "route_dev": ["d"]},
        62.5,
        640.0,
        1.0,
        1.0,
        outside_lanes_percent=7.5,
    )
    if message is not None:  # no percentage in the message: read from score_penalty
        rec["infractions"]["outside_route_lanes"] = [message]
    multipliers = route_multipliers(rec)
    assert multipliers == pytest.approx(
        {
            "collisions_pedestrian": 1.0,
            "collisions_vehicle": 1.0,
            "collisions_layout": 0.65**2,
            "red_light": 0.70,
            "stop_infraction": 1.0,
            "outside_route_lanes": 0.925,
        }
    )
    assert math.prod(multipliers.values()) == pytest.approx(rec["scores"]["score_penalty"], rel=1e-12)
    assert route_km(rec) == 0.4 and driven_km(rec) == 0.4


def test_make_record_rejects_bad_input():
    with pytest.raises(ValueError, match="unknown infraction key 'collisions_bike'"):
        R.make_record("r", 0, {"collisions_bike": []}, 50.0, 100.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="route_completion"):
        R.make_record("r", 0, {}, 150.0, 100.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="route_length"):
        R.make_record("r", 0, {}, 50.0, float("nan"), 1.0, 1.0)


def test_write_then_read_round_trip(tmp_path):
    recs = read_results(_write(tmp_path / "hand.json", HAND_FILE))
    out = write_results(tmp_path / "out" / "written.json", recs, total_routes=3)
    data = json.loads(out.read_text())
    ckpt = data["_checkpoint"]
    assert ckpt["progress"] == [2, 3]
    assert data["entry_status"] == "Finished with missing data" and data["eligible"] is False
    g = ckpt["global_record"]
    assert g["route_id"] == -1 and g["status"] == "Failed"
    assert g["scores"]["score_composed"] == pytest.approx(20.0)  # (42 + 18) / 3 total routes
    assert g["infractions"]["collisions_vehicle"] == pytest.approx(2.5)
    assert g["meta"]["exceptions"] == [["RouteScenario_1", 1, "Failed - Agent deviated from the route"]]
    assert data["values"][0] == "20.000" and len(data["values"]) == len(data["labels"]) == 12
    assert read_results(out) == recs
    full = json.loads(write_results(tmp_path / "full.json", recs).read_text())
    assert full["entry_status"] == "Finished with agent errors"  # "Agent" in a status
    assert full["_checkpoint"]["progress"] == [2, 2]


def test_global_record_single_route_std_is_nan_string():
    rec = R.make_record("r", 0, {}, 100.0, 100.0, 1.0, 1.0)
    g = leaderboard_global_record([rec], 1)
    assert g["scores_std_dev"]["score_route"] == "NaN" and g["status"] == "Completed"


def test_merging_shards_and_repetitions(tmp_path, hand_file):
    a, b = json.loads(json.dumps(HAND_FILE)), json.loads(json.dumps(HAND_FILE))
    a["_checkpoint"]["records"] = a["_checkpoint"]["records"][:1]
    b["_checkpoint"]["records"] = b["_checkpoint"]["records"][1:]
    shard_a, shard_b = _write(tmp_path / "a.json", a), _write(tmp_path / "b.json", b)
    merged = summarize_files([shard_a, shard_b])
    single = summarize_files([hand_file])
    for key in ("driving_score", "route_completion", "infraction_penalty", "routes"):
        assert merged[key] == pytest.approx(single[key])
    assert merged["infractions_per_km"] == pytest.approx(single["infractions_per_km"])
    # a repetition of route 0 (same route_id) is kept: mean over 3 records
    rep = json.loads(json.dumps(a))
    rep["_checkpoint"]["records"][0]["scores"] = {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0}
    rep["_checkpoint"]["records"][0]["infractions"] = {}
    rep_file = _write(tmp_path / "rep.json", rep)
    recs = merge_results([hand_file, rep_file])
    assert [r["route_id"] for r in recs] == ["RouteScenario_0", "RouteScenario_1", "RouteScenario_0"]
    assert summarize(recs)["driving_score"] == pytest.approx((42 + 18 + 100) / 3)
    with pytest.raises(R.ResultsError, match="given twice"):
        merge_results([hand_file, hand_file])


def _broken(mutate):
    data = json.loads(json.dumps(HAND_FILE))
    mutate(data["_checkpoint"]["records"])
    return data


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda recs: recs[1]["scores"].pop("score_penalty"), r"record 1 .*scores\.score_penalty: missing"),
        (
            lambda recs: recs[0]["scores"].update(score_route="100"),
            r"record 0 .*scores\.score_route: must be a finite number",
        ),
        (
            lambda recs: recs[0]["scores"].update(score_composed=float("nan")),
            r"record 0 .*score_composed: must be a finite number, got nan",
        ),
        (lambda recs: recs[1]["meta"].pop("route_length"), r"record 1 .*meta\.route_length: missing"),
        (
            lambda recs: recs[1]["infractions"].update(red_light="oops"),
            r"record 1 .*infractions\.red_light: must be a list",
        ),
        (lambda recs: recs[0].pop("status"), r"record 0 .*status: missing"),
        (lambda recs: recs[1].update(status="Started"), r"record 1 .*never finished"),
    ],
)
def test_malformed_records_name_file_and_record(tmp_path, mutate, match):
    path = _write(tmp_path / "bad.json", _broken(mutate))
    with pytest.raises(R.ResultsError, match=match) as info:
        read_results(path)
    assert str(path) in str(info.value)


def test_truncated_and_foreign_files(tmp_path):
    text = json.dumps(HAND_FILE)
    cut = tmp_path / "cut.json"
    cut.write_text(text[: len(text) // 2])
    with pytest.raises(R.ResultsError, match="cut.json: not valid JSON"):
        read_results(cut)
    other = _write(tmp_path / "other.json", {"records": []})
    with pytest.raises(R.ResultsError, match="other.json: _checkpoint: missing"):
        read_results(other)
    with pytest.raises(R.ResultsError, match="nope.json: no such results file"):
        read_results(tmp_path / "nope.json")


def test_plot_is_written(tmp_path, hand_file):
    from efficientfuser.eval.plots import plot_infraction_penalties

    out = plot_infraction_penalties(summarize_files([hand_file]), tmp_path / "fig" / "penalties.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_score_command_json_and_table(tmp_path, hand_file, capsys):
    from efficientfuser.cli import main

    png = tmp_path / "p.png"
    assert main(["score", str(hand_file), "--json", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["driving_score"] == pytest.approx(30.0) and out["routes"] == 2
    assert out["infractions_per_km"]["collisions_pedestrian"] == pytest.approx(5.0)
    assert png.exists()
    assert main(["score", str(hand_file)]) == 0
    table = capsys.readouterr().out
    assert "driving score        30.000" in table and "Collisions with vehicles" in table


def test_score_command_reports_bad_file(tmp_path, capsys):
    from efficientfuser.cli import main

    bad = _write(tmp_path / "bad.json", _broken(lambda recs: recs[0]["scores"].pop("score_route")))
    assert main(["score", str(bad)]) == 2
    assert "record 0" in capsys.readouterr().err


def test_make_record_reads_outside_lanes_percent_from_the_message():
    msg = R.outside_lanes_message(25.0, 10.0)
    rec = R.make_record("r", 0, {"outside_route_lanes": [msg]}, 100.0, 40.0, 1.0, 1.0)
    assert rec["scores"]["score_penalty"] == pytest.approx(0.75)
    with pytest.raises(ValueError, match="pass outside_lanes_percent"):
        R.make_record("r", 0, {"outside_route_lanes": ["went off"]}, 100.0, 40.0, 1.0, 1.0)


def test_a_record_repeated_in_one_file_is_refused_naming_the_file_and_route(tmp_path, capsys):
    from efficientfuser.cli import main

    twice = _write(tmp_path / "twice.json", _broken(lambda recs: recs.append(json.loads(json.dumps(recs[0])))))
    with pytest.raises(R.ResultsError, match=r"twice.json: record 2 \(route_id='RouteScenario_0', index 0\) repeats"):
        read_results(twice)
    assert main(["score", str(twice)]) == 2
    assert "twice.json: record 2 (route_id='RouteScenario_0', index 0) repeats record 0" in capsys.readouterr().err
    # a repetition is another drive of the route: same route_id, its own index
    again = _write(tmp_path / "reps.json", _broken(lambda recs: recs.append({**recs[0], "index": 2})))
    assert len(read_results(again)) == 3


@pytest.mark.parametrize(
    "text, match",
    [
        ("[" * 100_000 + "]" * 100_000, "nested deeper than 64 levels"),
        ('{"_checkpoint": {"records": [], "progress": [' + "9" * 5000 + ", 1]}}", "an integer of 5000 digits"),
        ('{"_checkpoint": {"records": []}, "_checkpoint": {"records": []}}', "'_checkpoint' is given twice"),
    ],
    ids=["deep", "huge_integer", "duplicate_key"],
)
def test_hostile_json_is_one_line_naming_the_file(tmp_path, capsys, text, match):
    from efficientfuser.cli import main

    path = tmp_path / "hostile.json"
    path.write_text(text)
    with pytest.raises(R.ResultsError, match=match) as info:
        read_results(path)
    assert str(info.value).startswith(f"{path}: ")
    assert main(["score", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {path}: ") and "\n" not in err
