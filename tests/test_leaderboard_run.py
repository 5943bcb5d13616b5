"""carla-eval with faked processes: route sharding, ports and commands, dry run, a server crash
with resume, giving up, a stalled evaluator, and the whole command over a faked Popen."""

from __future__ import annotations

import functools
import json
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Optional

import pytest

from efficientfuser.agents import carla_runner
from efficientfuser.agents import leaderboard_run as lr
from efficientfuser.eval.records import make_record
from efficientfuser.eval.results import read_checkpoint, read_results, write_results

N_ROUTES = 5


def write_routes(path: Path, n: int = N_ROUTES) -> Path:
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', "<routes>"]
    for i in range(n):
        rid = 16 + i
        lines += [
            f'   <route id="{rid}" town="Town05">',
            '      <weather cloudiness="0" sun_altitude_angle="70"/>',
            f'      <waypoint pitch="0.0" roll="0.0" x="{i}.5" y="-1.0" yaw="90.0" z="0.0" />',
            f'      <waypoint pitch="0.0" roll="0.0" x="{i}.5" y="-200.0" yaw="90.0" z="0.0" />',
            "   </route>",
        ]
    lines.append("</routes>")
    path.write_text("\n".join(lines))
    return path


@pytest.fixture
def tree(tmp_path):
    """A checkpoint folder, CARLA, leaderboard and scenario_runner installations (empty files
    where the real ones would be), and the routes and scenarios files."""
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "model.safetensors").write_bytes(b"")
    (ckpt / "config.yaml").write_text("name: test\n")
    carla = tmp_path / "CARLA_0.9.10.1"
    (carla / "PythonAPI" / "carla" / "dist").mkdir(parents=True)
    (carla / "CarlaUE4.sh").write_text("#!/bin/sh\n")
    egg = carla / "PythonAPI" / "carla" / "dist" / "carla-0.9.10-py3.7-linux-x86_64.egg"
    egg.write_bytes(b"")
    board = tmp_path / "leaderboard"
    (board / "leaderboard").mkdir(parents=True)
    (board / "leaderboard" / "leaderboard_evaluator.py").write_text("")
    (tmp_path / "scenario_runner" / "srunner").mkdir(parents=True)
    scenarios = tmp_path / "town05_all_scenarios.json"
    scenarios.write_text("{}")
    routes = write_routes(tmp_path / "routes_town05_long.xml")
    return dict(
        checkpoint=ckpt,
        carla_root=carla,
        leaderboard_root=board,
        routes=routes,
        scenarios=scenarios,
        out=tmp_path / "out",
        egg=egg,
    )


def plan_of(tree, **options):
    args = {k: v for k, v in tree.items() if k != "egg"}
    return lr.make_plan(**args, options=lr.CarlaEvalOptions(**options))


# ----------------------------------------------------------------------------------------------
# the plan


def test_split_routes_round_robin_keeps_route_contents(tree, tmp_path):
    shards = lr.split_routes(tree["routes"], 2, tmp_path / "shards")
    assert [ids for ids, _ in shards] == [["16", "18", "20"], ["17", "19"]]
    root = ET.parse(shards[1][1]).getroot()
    assert root.tag == "routes"
    first = root.findall("route")[0]
    assert first.get("id") == "17" and first.get("town") == "Town05"
    assert first.find("weather").get("sun_altitude_angle") == "70"
    assert [w.get("x") for w in first.findall("waypoint")] == ["1.5", "1.5"]
    # never more shards than routes
    assert len(lr.split_routes(tree["routes"], 9, tmp_path / "more")) == N_ROUTES


def test_bad_routes_files(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<routes><route town='Town05'/></routes>")
    with pytest.raises(lr.CarlaEvalError, match="id attribute"):
        lr.split_routes(bad, 2, tmp_path / "s")
    bad.write_text("<scenarios/>")
    with pytest.raises(lr.CarlaEvalError, match="expected <routes>"):
        lr.split_routes(bad, 2, tmp_path / "s")
    bad.write_text("<routes><route")
    with pytest.raises(lr.CarlaEvalError, match="cannot read"):
        lr.split_routes(bad, 2, tmp_path / "s")


def test_ports_commands_and_environment(tree):
    plan = plan_of(tree, servers=3, repetitions=3, gpus=[0, 1])
    assert [(s.port, s.tm_port) for s in plan.shards] == [(2000, 8000), (2010, 8010), (2020, 8020)]
    assert [s.gpu for s in plan.shards] == [0, 1, 0]
    assert plan.carla_egg == tree["egg"]
    shard = plan.shards[1]
    assert shard.results_file == tree["out"].resolve() / "shard_1.json"

    server = plan.server_command(shard)
    assert server == [str(tree["carla_root"] / "CarlaUE4.sh"), "-carla-rpc-port=2010", "-opengl"]
    env = plan.server_env(shard, base={"DISPLAY": ":0"})
    assert "DISPLAY" not in env and env["SDL_VIDEODRIVER"] == "offscreen"
    assert env["SDL_HINT_CUDA_DEVICE"] == "1"

    argv = plan.evaluator_command(shard, resume=False)
    assert argv[1] == str(tree["leaderboard_root"] / "leaderboard" / "leaderboard_evaluator.py")
    flags = dict(a[2:].split("=", 1) for a in argv[2:])
    assert flags == {
        "routes": str(shard.routes_file),
        "scenarios": str(tree["scenarios"]),
        "agent": str(lr.AGENT_FILE),
        "agent-config": str(tree["checkpoint"]),
        "checkpoint": str(shard.results_file),
        "port": "2010",
        "trafficManagerPort": "8010",
        "repetitions": "3",
        "track": "SENSORS",
        "timeout": "200.0",
    }
    assert lr.AGENT_FILE.name == "carla_leaderboard.py" and lr.AGENT_FILE.is_file()
    assert plan.evaluator_command(shard, resume=True)[-1] == "--resume=1"

    env = plan.evaluator_env(shard, base={"PYTHONPATH": "/mine"})
    paths = env["PYTHONPATH"].split(":")
    assert paths[-1] == "/mine" and str(tree["egg"]) in paths
    assert str(tree["carla_root"] / "PythonAPI" / "carla") in paths
    assert str(tree["leaderboard_root"]) in paths and str(lr.REPO_ROOT) in paths
    assert str(tree["leaderboard_root"].parent / "scenario_runner") in paths
    assert env["CUDA_VISIBLE_DEVICES"] == "1" and env["LEADERBOARD_ROOT"] == str(tree["leaderboard_root"])

    newer = plan_of(tree, offscreen="render-offscreen", base_port=3000, port_step=5)
    assert newer.server_command(newer.shards[0])[1:] == ["-carla-rpc-port=3000", "-RenderOffScreen"]


def test_input_checks(tree):
    with pytest.raises(lr.CarlaEvalError, match="not a checkpoint"):
        plan_of(dict(tree, checkpoint=tree["out"]))
    with pytest.raises(lr.CarlaEvalError, match="--servers"):
        plan_of(tree, servers=0)
    with pytest.raises(lr.CarlaEvalError, match="--offscreen"):
        plan_of(tree, offscreen="vulkan")


def test_dry_run_prints_commands_and_writes_nothing(tree, capsys, tmp_path):
    args = {k: v for k, v in tree.items() if k != "egg"}
    args["carla_root"] = tmp_path / "nowhere"  # a dry run works without CARLA
    assert lr.carla_eval_command(**args, options=lr.CarlaEvalOptions(servers=2, dry_run=True)) == 0
    text = capsys.readouterr().out
    assert text.count("CarlaUE4.sh -carla-rpc-port=") == 2 and "-carla-rpc-port=2010" in text
    assert text.count("leaderboard_evaluator.py") == 2 and "--trafficManagerPort=8010" in text
    assert "--resume" not in text and "warning:" in text and "no CARLA server" in text
    assert not tree["out"].exists()


def test_cli_parses_the_command(tree, monkeypatch):
    from efficientfuser import cli

    seen = {}
    real = lr.carla_eval_command

    @functools.wraps(real)  # the parser is built from the real signature
    def spy(**kwargs):
        seen.update(kwargs)
        return 0

    monkeypatch.setattr(lr, "carla_eval_command", spy)
    monkeypatch.setitem(cli.COMMANDS, "carla-eval", "efficientfuser.agents.leaderboard_run:carla_eval_command")
    argv = [
        "carla-eval",
        str(tree["checkpoint"]),
        str(tree["carla_root"]),
        str(tree["leaderboard_root"]),
        str(tree["routes"]),
        str(tree["scenarios"]),
        str(tree["out"]),
        "--servers",
        "4",
        "--no-resume",
        "--gpus",
        "0",
        "1",
        "--dry-run",
    ]
    assert cli.main(argv) == 0
    options = seen["options"]
    assert options.servers == 4 and options.resume is False and options.gpus == [0, 1]
    assert options.dry_run is True and options.offscreen == "opengl" and seen["checkpoint"] == tree["checkpoint"]


# ----------------------------------------------------------------------------------------------
# faked processes


def _flags(argv):
    return dict(a[2:].split("=", 1) for a in argv[2:] if a.startswith("--") and "=" in a)


class FakeServer:
    def __init__(self, world, port):
        self.world, self.port, self.code = world, port, None
        self.pid = 10_000 + len(world.launched)

    def poll(self) -> Optional[int]:
        return self.code

    def stop(self, timeout: float = 10.0) -> None:
        if self.code is None:
            self.code = -15


class FakeEvaluator:
    """Runs one route per poll, writing the results file as the leaderboard does; resumes from
    the file with --resume."""

    def __init__(self, world, argv):
        self.world, self.code = world, None
        self.pid = 10_000 + len(world.launched)
        flags = _flags(argv)
        self.resumed = "resume" in flags
        self.results = Path(flags["checkpoint"])
        self.port = int(flags["port"])
        ids = [r.get("id") for r in ET.parse(flags["routes"]).getroot().findall("route")]
        reps = int(flags["repetitions"])
        self.todo = [(rid, rep) for rid in ids for rep in range(reps)]
        self.records = []
        if self.resumed and self.results.exists():
            done = read_checkpoint(self.results)["_checkpoint"]["progress"][0]
            self.records = read_results(self.results)[:done]

    def poll(self) -> Optional[int]:
        if self.code is not None:
            return self.code
        server = self.world.servers[self.port]
        if server.code is not None:
            return None  # a client whose server died just hangs
        if self.world.evaluator_exit is not None:
            self.code = self.world.evaluator_exit
            return self.code
        if self.world.hang:
            return None
        n = len(self.records)
        if n == len(self.todo):
            self.code = 0
            return 0
        rid, _ = self.todo[n]
        self.records.append(make_record(f"RouteScenario_{rid}", n, {}, 100.0, 1000.0, 100.0, 50.0))
        write_results(self.results, self.records, total_routes=len(self.todo))
        self.world.routes_run.append(rid)
        crash = self.world.crash_server.get(self.port)
        if crash is not None and crash == len(self.records):
            del self.world.crash_server[self.port]
            server.code = 139  # CARLA segfaults mid-run
        return None

    def stop(self, timeout: float = 10.0) -> None:
        if self.code is None:
            self.code = -15


class World:
    def __init__(self, crash_server=None, evaluator_exit=None, hang=False):
        self.launched: list[tuple[str, list[str], dict]] = []
        self.servers: dict[int, FakeServer] = {}
        self.evaluators: list[FakeEvaluator] = []
        self.crash_server = dict(crash_server or {})  # port -> crash after this many routes
        self.evaluator_exit = evaluator_exit
        self.hang = hang
        self.routes_run: list[str] = []
        self.time = 0.0

    def launcher(self, argv, env, log, cwd):
        kind = "server" if argv[0].endswith("CarlaUE4.sh") else "evaluator"
        self.launched.append((kind, argv, env))
        if kind == "server":
            port = int(argv[1].split("=")[1])
            self.servers[port] = FakeServer(self, port)
            return self.servers[port]
        evaluator = FakeEvaluator(self, argv)
        self.evaluators.append(evaluator)
        return evaluator

    def ready(self, port):
        return self.servers[port].code is None

    def sleep(self, seconds):
        self.time += seconds

    def clock(self):
        return self.time

    def runner(self, plan, **kw):
        kw.setdefault("log", lambda message: None)
        return lr.Runner(plan, launcher=self.launcher, ready=self.ready, sleep=self.sleep, clock=self.clock, **kw)


def test_runner_restarts_a_crashed_server_and_resumes(tree):
    plan = plan_of(tree, servers=2)
    world = World(crash_server={2010: 1})  # shard 1's server dies after its 1st route
    states = world.runner(plan).run(resume=True)
    assert [st.status for st in states] == ["done", "done"]
    assert [st.server_starts for st in states] == [1, 2]
    shard1 = [e for e in world.evaluators if e.port == 2010]
    assert len(shard1) == 2 and not shard1[0].resumed and shard1[1].resumed
    assert "server crashed" in states[1].messages[0]
    assert sorted(world.routes_run) == ["16", "17", "18", "19", "20"]  # each route once
    assert all(p.poll() is not None for p in world.servers.values())  # everything stopped

    summary = lr.score_shards(plan, states)
    assert summary["routes"] == summary["expected_routes"] == N_ROUTES and summary["complete"]
    assert summary["driving_score"] == pytest.approx(100.0)
    assert json.loads((plan.out / "summary.json").read_text())["routes"] == N_ROUTES
    merged = read_results(plan.out / "merged_results.json")
    assert sorted(r["route_id"] for r in merged) == [f"RouteScenario_{i}" for i in range(16, 21)]


def test_runner_skips_finished_shards_on_resume(tree):
    plan = plan_of(tree, servers=2)
    World().runner(plan).run(resume=True)
    again = World()
    states = again.runner(plan).run(resume=True)
    assert [st.status for st in states] == ["done", "done"] and again.launched == []


def test_a_route_that_fails_every_try_is_recorded_as_failed_and_the_shard_goes_on(tree):
    plan = plan_of(tree, servers=1)
    world = World(evaluator_exit=255)
    states = world.runner(plan, max_restarts=2).run(resume=True)
    # each of the five routes tried three times (the first try and two restarts), then recorded
    assert states[0].status == "done" and states[0].server_starts == 3 * N_ROUTES
    assert all("exited with 255" in m for m in states[0].messages)
    records = read_results(plan.shards[0].results_file)
    assert [r["route_id"] for r in records] == [f"RouteScenario_{i}" for i in range(16, 21)]
    assert {r["status"] for r in records} == {"Failed - Simulation crashed"}
    assert all(r["meta"]["tries"] == 3 and "exited with 255" in r["meta"]["failure"] for r in records)
    summary = lr.score_shards(plan, states)
    assert summary["driving_score"] == 0.0 and summary["complete"]


def test_runner_restarts_a_stalled_evaluator(tree):
    plan = plan_of(tree, servers=1)
    world = World(hang=True)
    runner = world.runner(plan, stall_timeout=60.0, poll_interval=10.0, max_restarts=1)
    states = runner.run(resume=True)
    assert states[0].evaluator_starts == 2 * N_ROUTES and "nothing written" in states[0].messages[0]
    first = read_results(plan.shards[0].results_file)[0]
    assert first["meta"]["tries"] == 2 and "nothing written" in first["meta"]["failure"]


def test_a_crash_after_progress_is_retried_not_recorded(tree):
    plan = plan_of(tree, servers=1)
    world = World(crash_server={2000: 2})  # the server dies once, after two routes
    states = world.runner(plan, max_restarts=1).run(resume=True)
    records = read_results(plan.shards[0].results_file)
    assert states[0].status == "done" and {r["status"] for r in records} == {"Completed"}
    assert sorted(world.routes_run) == ["16", "17", "18", "19", "20"]


def test_runner_server_that_never_opens_its_port(tree):
    plan = plan_of(tree, servers=1)
    world = World()
    states = lr.Runner(
        plan,
        launcher=world.launcher,
        ready=lambda port: False,
        sleep=world.sleep,
        clock=world.clock,
        server_wait=30.0,
        poll_interval=10.0,
        max_restarts=0,
        log=lambda message: None,
    ).run(resume=True)
    assert states[0].status == "failed" and "not open" in states[0].messages[0]
    assert world.evaluators == []


# ----------------------------------------------------------------------------------------------
# the whole command over a faked subprocess.Popen


class FakePopen:
    """subprocess.Popen for CarlaUE4.sh (runs until stopped; the first one started on port
    2010 dies after shard 1 ran a route) and leaderboard_evaluator.py (one route per poll)."""

    world: World

    def __init__(self, argv, env=None, cwd=None, stdout=None, stderr=None, stdin=None, start_new_session=False):
        assert start_new_session
        self.inner = self.world.launcher(list(argv), env, None, cwd)
        self.pid = self.inner.pid
        self.returncode = None

    def poll(self):
        self.returncode = self.inner.poll()
        return self.returncode

    def wait(self, timeout=None):
        self.inner.stop()
        return self.poll()


def test_carla_eval_command_end_to_end_with_crash_and_resume(tree, monkeypatch, capsys):
    world = World(crash_server={2010: 1})
    FakePopen.world = world
    signals = []
    monkeypatch.setattr(carla_runner.subprocess, "Popen", FakePopen)
    monkeypatch.setattr(carla_runner.PopenProcess, "_signal", lambda self, sig: signals.append((self.pid, sig)))
    monkeypatch.setattr(carla_runner, "port_open", world.ready)
    monkeypatch.setattr(carla_runner, "_sleep", world.sleep)
    args = {k: v for k, v in tree.items() if k != "egg"}
    assert lr.carla_eval_command(**args, options=lr.CarlaEvalOptions(servers=2, server_wait=30.0)) == 0
    out = capsys.readouterr().out
    assert "server crashed" in out and "driving score 100.00" in out
    kinds = [k for k, _, _ in world.launched]
    assert kinds.count("server") == 3 and kinds.count("evaluator") == 3
    evaluator_env = [env for k, _, env in world.launched if k == "evaluator"][0]
    assert str(lr.REPO_ROOT) in evaluator_env["PYTHONPATH"]
    assert signals, "servers are stopped through their process group"
    summary = json.loads((tree["out"] / "summary.json").read_text())
    assert summary["complete"] and summary["routes"] == N_ROUTES
    assert json.loads((tree["out"] / "plan.json").read_text())["shards"] == [["16", "18", "20"], ["17", "19"]]
    assert (tree["out"] / "logs" / "server_1.log").exists()

    # a different split cannot resume into the same folder
    with pytest.raises(lr.CarlaEvalError, match="another shard split"):
        lr.carla_eval_command(**args, options=lr.CarlaEvalOptions(servers=3))


def test_carla_eval_command_needs_the_installations(tree):
    args = {k: v for k, v in tree.items() if k != "egg"}
    args["leaderboard_root"] = tree["out"]
    with pytest.raises(lr.CarlaEvalError, match="no leaderboard"):
        lr.carla_eval_command(**args)
