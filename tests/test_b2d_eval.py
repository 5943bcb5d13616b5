"""b2d-eval against a fake Bench2Drive checkout: its evaluator starts its own (fake) CARLA server
in a session of its own, as Bench2Drive's does; a route whose evaluator dies every time is
recorded as failed in leaderboard 2.0's format with a status Bench2Drive's resume does not rerun,
the server each dead evaluator left is stopped, and the run is merged and scored."""

from __future__ import annotations

import json

import pytest

from efficientfuser.agents import b2d_eval
from efficientfuser.config import load_config

FAKE_SERVER = """
import socket, sys, time
port = int(next(a for a in sys.argv if a.startswith("-carla-rpc-port=")).split("=")[1])
server = socket.socket()
server.bind(("127.0.0.1", port))  # no SO_REUSEADDR: a server left running blocks its port
server.listen()
while True:
    time.sleep(1)
"""

FAKE_EVALUATOR = """
import json, os, subprocess, sys, time, xml.etree.ElementTree as ET
from pathlib import Path
flags = dict(a[2:].split("=", 1) for a in sys.argv[1:] if a.startswith("--") and "=" in a)
if not Path("leaderboard/data/weather.xml").is_file() or "SAVE_PATH" not in os.environ:
    sys.exit(6)  # Bench2Drive's evaluator runs from the checkout's root, with SAVE_PATH set
server = subprocess.Popen(
    [sys.executable, os.path.join(os.environ["CARLA_ROOT"], "CarlaUE4.sh"), f"-carla-rpc-port={flags['port']}"],
    start_new_session=True,
)
time.sleep(0.3)
if server.poll() is not None:
    sys.exit(7)  # the port was taken: a server an earlier evaluator left
results, reps = Path(flags["checkpoint"]), int(flags["repetitions"])
ids = [r.get("id") for r in ET.parse(flags["routes"]).getroot().findall("route")]
todo = [(rid, rep) for rid in ids for rep in range(reps)]
records = []
if "resume" in flags and results.exists():
    data = json.loads(results.read_text())
    done = data["_checkpoint"]["progress"][0]
    records = data["_checkpoint"]["records"][:done]
    rerun = [i for i, r in enumerate(records) if r["status"] in ("Failed", "Failed - Simulation crashed")]
    records = records[: rerun[0]] if rerun else records  # Bench2Drive's resume reruns these
for rid, rep in todo[len(records):]:
    if rid == "99":
        os._exit(3)  # this route brings its evaluator down every time; its server is left running
    save = f"RouteScenario_{rid}_rep{rep}_Town12_x"
    records.append({
        "index": len(records), "route_id": f"RouteScenario_{rid}_rep{rep}", "status": "Completed",
        "save_name": save, "num_infractions": 1,
        "infractions": {"min_speed_infractions": ["Average speed is 80.0% of the surrounding traffic's one"]},
        "scores": {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0},
        "meta": {"route_length": 500.0, "duration_game": 60.0, "duration_system": 90.0},
    })
    metric = Path(os.environ["SAVE_PATH"]) / save / "metric_info.json"
    metric.parent.mkdir(parents=True, exist_ok=True)
    still = {"acceleration": [0.0, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0], "forward_vector": [1.0, 0.0, 0.0],
             "right_vector": [0.0, 1.0, 0.0], "location": [0.0, 0.0, 0.0], "rotation": [0.0, 0.0, 0.0]}
    metric.write_text(json.dumps({str(i): still for i in range(40)}))
    checkpoint = {"progress": [len(records), len(todo)], "records": records, "global_record": {}}
    results.write_text(json.dumps({"_checkpoint": checkpoint, "entry_status": "Started"}))
server.kill()
"""


@pytest.fixture
def checkout(tmp_path):
    return fake_checkout(tmp_path)


def fake_checkout(tmp_path):
    """A Bench2Drive checkout (leaderboard, scenario_runner, the route sets), CARLA 0.9.15 and a
    checkpoint, faked."""
    from efficientfuser.checkpoint import save_checkpoint
    from efficientfuser.model import build_model

    root, carla = tmp_path / "Bench2Drive", tmp_path / "carla"
    (root / "leaderboard" / "leaderboard").mkdir(parents=True)
    (root / "leaderboard" / "leaderboard" / "leaderboard_evaluator.py").write_text(FAKE_EVALUATOR)
    (root / "leaderboard" / "data").mkdir()
    (root / "leaderboard" / "data" / "weather.xml").write_text("<weathers/>")
    routes = "".join(
        f'<route id="{i}" town="Town12"><scenarios><scenario name="{t}_1" type="{t}"/></scenarios></route>'
        for i, t in (("1", "Accident"), ("2", "HighwayExit"), ("99", "ParkingCutIn"), ("3", "InvadingTurn"))
    )
    (root / "leaderboard" / "data" / "drivetransformer_bench2drive_dev10.xml").write_text(f"<routes>{routes}</routes>")
    (root / "scenario_runner" / "srunner").mkdir(parents=True)
    (carla / "PythonAPI" / "carla" / "dist").mkdir(parents=True)
    (carla / "PythonAPI" / "carla" / "dist" / "carla-0.9.15-py3.7-linux-x86_64.egg").write_bytes(b"")
    (carla / "CarlaUE4.sh").write_text(FAKE_SERVER)
    cfg = load_config("cpu_tiny")
    ckpt = save_checkpoint(tmp_path / "ckpt", build_model(cfg.model, load_pretrained=False), cfg)
    return dict(checkpoint=ckpt, bench2drive_root=root, carla_root=carla, out=tmp_path / "out")


OPTIONS = dict(servers=2, base_port=25000, base_tm_port=26000, poll_interval=0.05, max_restarts=1)


def test_a_dev10_run_restarts_stops_left_servers_records_the_failure_and_scores(checkout, capsys):
    options = b2d_eval.Bench2DriveEvalOptions(**OPTIONS)
    assert b2d_eval.b2d_eval_command(**checkout, routes="dev10", options=options) == 0
    out = checkout["out"]
    shards = {p.name: json.loads(p.read_text()) for p in (out / "results").glob("shard_*.json")}
    assert sorted(shards) == ["shard_0.json", "shard_1.json"]  # round robin: 1, 99 | 2, 3
    failed = shards["shard_0.json"]["_checkpoint"]["records"][1]
    assert failed["route_id"] == "RouteScenario_99_rep0" and failed["status"] == b2d_eval.STATUS_GIVEN_UP
    assert failed["meta"]["tries"] == 2 and "evaluator exited with 3" in failed["meta"]["failure"]
    log = capsys.readouterr().out
    assert "stopped the CARLA server its evaluator left" in log  # else the next one exits 7
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["expected_routes"] == 4
    assert summary["driving_score"] == pytest.approx(75.0) and summary["success_rate"] == pytest.approx(75.0)
    # three smooth drives and route 99, never driven, which counts 0
    assert summary["efficiency"] == pytest.approx(80.0) and summary["comfort"] == pytest.approx(75.0)
    assert any("1 records have no save_name" in w for w in summary["warnings"])
    assert summary["ability"] is not None


def test_dry_run_prints_the_commands_from_the_checkout(checkout, capsys):
    options = b2d_eval.Bench2DriveEvalOptions(**OPTIONS, dry_run=True, gpus=[3])
    assert b2d_eval.b2d_eval_command(**checkout, routes="dev10", options=options) == 0
    printed = capsys.readouterr().out
    assert "--gpu-rank=3" in printed and "--traffic-manager-port=26010" in printed
    assert "bench2drive.py" in printed and "--port=25010" in printed
    assert not any(line.startswith(str(checkout["carla_root"])) for line in printed.splitlines())  # its own server
    assert not (checkout["out"] / "results").exists()


def test_bad_inputs_are_one_line(checkout, tmp_path):
    with pytest.raises(b2d_eval.CarlaEvalError, match="neither bench2drive220, dev10, v004_val nor a routes file"):
        b2d_eval.b2d_eval_command(**checkout, routes="dev11")
    with pytest.raises(b2d_eval.CarlaEvalError, match="bench2drive220.xml is not there"):
        b2d_eval.b2d_eval_command(**checkout, routes="bench2drive220")
    checkout["carla_root"] = tmp_path / "nowhere"
    with pytest.raises(b2d_eval.CarlaEvalError, match="no CARLA 0.9.15 server"):
        b2d_eval.b2d_eval_command(**checkout, routes="dev10")
