"""Closed-loop work on a Ray cluster: two one-CPU nodes on this machine, every Ray process on the
loopback address. The records equal the local pool's (but for timings and the node), every
drive lands once when a node is lost mid-run, and a stopped run goes on from its records."""

from __future__ import annotations

import json
import os
import signal

import pytest

from efficientfuser import cluster

ray = pytest.importorskip("ray", reason="the cluster extra: pip install 'efficientfuser[cluster]'")
from ray.cluster_utils import Cluster  # noqa: E402

from efficientfuser.checkpoint import save_checkpoint  # noqa: E402
from efficientfuser.config import load_config  # noqa: E402
from efficientfuser.eval.records import without_fields  # noqa: E402
from efficientfuser.model import build_model  # noqa: E402
from efficientfuser.sim.driver_factory import DriverSpec  # noqa: E402
from efficientfuser.sim.evaluation import evaluate, evaluate_routes  # noqa: E402
from efficientfuser.sim.suites import get_suite, repeated  # noqa: E402

ROUTES = 6  # test-short's first routes: the baseline drives each in well under a second
TIMING = ("duration_system", "node")


@pytest.fixture(scope="module", autouse=True)
def signal_handlers():
    """Ray's driver installs its own SIGTERM and SIGINT handlers: the later tests get theirs back."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    yield
    for sig, handler in saved.items():
        signal.signal(sig, handler)


@pytest.fixture(scope="module")
def two_nodes():
    for key, value in cluster.LOOPBACK_ENV.items():
        os.environ.setdefault(key, value)
    # each node offers one CARLA server (the carla-eval test's fake one)
    head = {"num_cpus": 1, "resources": {"carla": 1}, "include_dashboard": False}
    nodes = Cluster(initialize_head=True, head_node_args=head)
    nodes.add_node(num_cpus=1, resources={"carla": 1})
    nodes.wait_for_nodes()
    yield nodes
    ray.shutdown()
    nodes.shutdown()


def _records(path):
    return json.loads(path.read_text())["_checkpoint"]["records"]


def _without_timing(records):
    return without_fields(records, TIMING)


@pytest.fixture(scope="module")
def local_baseline(tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "results.json"
    evaluate("baseline", "test-short", out, workers=1, progress=False, limit=ROUTES)
    return _records(out)


def test_an_evaluation_on_two_nodes_equals_the_local_one_and_names_both(two_nodes, local_baseline, tmp_path):
    out = tmp_path / "results.json"
    evaluate("baseline", "test-short", out, progress=False, limit=ROUTES, ray=two_nodes.address)
    records = _records(out)
    assert _without_timing(records) == _without_timing(local_baseline)
    assert len({r["meta"]["node"] for r in records}) == 2  # both nodes drove
    assert all(":" in r["meta"]["node"] for r in records) and all(":" not in r["meta"]["node"] for r in local_baseline)


def test_the_checkpoint_travels_with_the_tasks(two_nodes, tmp_path):
    cfg = load_config("sim_demo", ["model.decoder_depth=1", "sim.timeout_base_s=3", "sim.timeout_per_m_s=0.02"])
    ckpt = save_checkpoint(tmp_path / "ckpt", build_model(cfg.model), cfg)
    local, remote = tmp_path / "local.json", tmp_path / "ray.json"
    evaluate("model", "test-short", local, checkpoint=ckpt, backend="torch", progress=False, limit=2)
    evaluate(
        "model", "test-short", remote, checkpoint=ckpt, backend="torch", progress=False, limit=2, ray=two_nodes.address
    )
    assert _without_timing(_records(remote)) == _without_timing(_records(local))
    shipment = cluster.Shipment.of_folder(ckpt, lambda job, folder: folder)
    copy = shipment.unpack()
    assert (
        copy != str(ckpt)
        and (ckpt / "model.safetensors").read_bytes() == open(f"{copy}/model.safetensors", "rb").read()
    )


def test_a_stopped_evaluation_goes_on_from_its_records(two_nodes, local_baseline, tmp_path, monkeypatch):
    from efficientfuser.sim import drives

    out, kept = tmp_path / "results.json", []
    keep = drives.DriveLog.keep

    def stop_after_two(self, position, record):
        keep(self, position, record)
        kept.append(position)
        if len(kept) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(drives.DriveLog, "keep", stop_after_two)
    with pytest.raises(KeyboardInterrupt):
        evaluate("baseline", "test-short", out, progress=False, limit=ROUTES, ray=two_nodes.address)
    assert not out.exists() and len(list(drives.drives_folder(out).glob("0*.json"))) == 2
    evaluate("baseline", "test-short", out, progress=False, limit=ROUTES, ray=two_nodes.address)
    assert len(kept) == ROUTES  # the rerun drove only the four without a record
    assert _without_timing(_records(out)) == _without_timing(local_baseline)


def test_a_node_lost_mid_run_loses_no_drive_and_repeats_none(local_baseline, tmp_path):
    for key, value in cluster.LOOPBACK_ENV.items():
        os.environ.setdefault(key, value)
    ray.shutdown()
    # a head without CPUs and two workers: the driver attaches to one raylet, the other one goes
    nodes = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    workers = [nodes.add_node(num_cpus=1), nodes.add_node(num_cpus=1)]
    nodes.wait_for_nodes()
    try:
        seen = []

        def keep(position, record):  # the first finished drive: a node the driver is not on goes
            seen.append(position)
            if len(seen) == 1:
                mine = ray._private.worker.global_worker.node._raylet_socket_name
                doomed = next(n for n in workers if n._raylet_socket_name != mine)
                nodes.remove_node(doomed, allow_graceful=False)

        routes = repeated(get_suite("test-short")[:ROUTES], 1)
        spec = DriverSpec("baseline", load_config("sim_demo"), None)
        records = evaluate_routes(spec, routes, progress=False, keep=keep, ray=nodes.address)
        assert sorted(seen) == list(range(ROUTES))  # each drive kept once
        assert len(records) == ROUTES
    finally:
        ray.shutdown()
        nodes.shutdown()
    assert [r["route_id"] for r in records] == [r["route_id"] for r in local_baseline]
    assert [r["scores"] for r in records] == [r["scores"] for r in local_baseline]


def test_an_unreachable_cluster_is_one_line(monkeypatch):
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    with pytest.raises(cluster.ClusterError, match="--ray: no Ray cluster at '127.0.0.1:1'"):
        cluster.connect("127.0.0.1:1")


def test_collected_episodes_come_back_equal_to_the_local_ones(two_nodes, tmp_path):
    from efficientfuser.sim.collect_routes import collect_routes
    from efficientfuser.sim.suites import data_routes

    cfg = load_config("sim_demo", ["sim.timeout_base_s=6", "sim.timeout_per_m_s=0"])
    routes = data_routes("expert", 2, 0)
    local, remote = tmp_path / "local", tmp_path / "ray"
    collect_routes(routes, local, cfg, workers=1, progress=False)
    stats = collect_routes(routes, remote, cfg, progress=False, ray=two_nodes.address)
    files = lambda root: {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}  # noqa: E731
    assert stats.episodes == 2 and files(remote) == files(local) and len(files(local)) > 20
    again = collect_routes(routes, remote, cfg, progress=False, ray=two_nodes.address)
    assert again.episodes == 0  # the episodes there are not driven again


def test_takeovers_come_back_equal_to_the_local_ones(two_nodes, tmp_path):
    from efficientfuser.sim.collect_routes import intervention_routes
    from efficientfuser.sim.suites import TRAFFIC_SEED0, training_routes

    cfg = load_config("sim_demo", ["model.decoder_depth=1", "sim.timeout_base_s=10", "sim.timeout_per_m_s=0.02"])
    ckpt = save_checkpoint(tmp_path / "ckpt", build_model(cfg.model), cfg)
    routes = training_routes(2, seed0=TRAFFIC_SEED0["interventions"])
    local, remote = tmp_path / "local", tmp_path / "ray"
    one = intervention_routes(routes, local, ckpt, workers=1, progress=False)
    (remote / f"{routes[0].route_id}_take07").mkdir(parents=True)  # left by a stopped local run
    two = intervention_routes(routes, remote, ckpt, progress=False, ray=two_nodes.address)
    files = lambda root: {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}  # noqa: E731
    assert (one.routes, one.takeovers) == (two.routes, two.takeovers) and one.takeovers >= 1
    assert files(remote) == files(local) and sorted(p.name for p in remote.iterdir()) == sorted(
        p.name for p in local.iterdir()
    )  # the stale takeover cleared, every route's .done marker written
    again = intervention_routes(routes, remote, ckpt, progress=False, ray=two_nodes.address)
    assert again.routes == 0


TINY_SWEEP = [  # a sweep that trains for seconds: one expert drive, one epoch, one test route
    "demo.episodes=1",
    "demo.waiting_episodes=0",
    "demo.finetune_epochs=0",
    "demo.calibration_episodes=0",
    "demo.calibration_waiting=0",
    "demo.route_limit=1",
    "demo.repetitions=1",
    "demo.workers=1",
    "demo.backend=torch",
    "train.epochs=1",
    "model.decoder_depth=1",
]


def test_an_ablation_runs_each_variant_as_a_task_and_brings_its_run_back(two_nodes, tmp_path, capsys):
    from efficientfuser.ablate import ablate_command

    out, results = tmp_path / "out", tmp_path / "results"
    kw = dict(variants=["full", "no_focus"], seeds=1, out=out, results=results, mixing=False, set=TINY_SWEEP)
    assert ablate_command(**kw, ray=two_nodes.address) == 0
    for variant in ("full", "no_focus"):
        record = json.loads((results / "runs" / f"{variant}_seed0.json").read_text())
        checkpoint = out / "runs" / variant / "seed0" / "model" / "best"
        assert record["checkpoint"] == str(checkpoint) and record["routes"] == 1
        assert record["train_threads"] == 1  # the run's task asked for one CPU
        assert set(record["stage_s"]) == {"train", "export", "calibration", "test_drives"}
        assert [d["route_id"] for d in record["drives"]] == ["test-short_00"]
        assert load_config(checkpoint / "config.yaml").model.focus_view == (variant == "full")
        assert (checkpoint / "model.safetensors").stat().st_size > 1_000_000
        drives = _records(out / "runs" / variant / "seed0" / "model" / "results.json")
        assert len(drives) == 1 and all(":" in d["meta"]["node"] for d in drives)  # driven on the cluster
    assert "== ablate: 2 runs as tasks of the Ray cluster" in capsys.readouterr().out
    table = (results / "ablation.md").read_text()
    assert ablate_command(**kw, ray=two_nodes.address) == 0  # every run recorded: nothing is sent
    assert "runs as tasks" not in capsys.readouterr().out and (results / "ablation.md").read_text() == table


FAKE_SERVER = """
import socket, sys, time
port = int(next(a for a in sys.argv if a.startswith("-carla-rpc-port=")).split("=")[1])
server = socket.socket()
server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
server.bind(("127.0.0.1", port))
server.listen()
while True:
    time.sleep(1)
"""

FAKE_EVALUATOR = """
import os, sys, xml.etree.ElementTree as ET
from pathlib import Path
from efficientfuser.eval.records import make_record
from efficientfuser.eval.results import read_checkpoint, read_results, write_results
flags = dict(a[2:].split("=", 1) for a in sys.argv[1:] if a.startswith("--") and "=" in a)
if not (Path(flags["agent-config"]) / "model.safetensors").exists():
    sys.exit(5)  # the checkpoint did not travel
results, reps = Path(flags["checkpoint"]), int(flags["repetitions"])
ids = [r.get("id") for r in ET.parse(flags["routes"]).getroot().findall("route")]
todo = [(rid, rep) for rid in ids for rep in range(reps)]
records = []
if "resume" in flags and results.exists():
    records = read_results(results)[: read_checkpoint(results)["_checkpoint"]["progress"][0]]
crash_once = Path(__file__).with_name("crash_once")
for rid, rep in todo[len(records):]:
    if rid == "99":
        sys.exit(3)  # this route brings its evaluator down every time
    records.append(make_record(f"RouteScenario_{rid}", len(records), {}, 100.0, 1000.0, 100.0, 50.0))
    write_results(results, records, total_routes=len(todo))
    try:  # the first route finished anywhere: that evaluator dies once
        os.rename(crash_once, f"{crash_once}.taken")
        sys.exit(4)
    except FileNotFoundError:
        pass
"""


def fake_carla(tmp_path):
    """A CARLA server that only listens, a leaderboard whose evaluator writes a record a route
    (its first finished route's evaluator dies once; route 99's every time), and a checkpoint."""
    import sys

    carla, board = tmp_path / "carla", tmp_path / "leaderboard"
    (carla / "PythonAPI" / "carla" / "dist").mkdir(parents=True)
    (carla / "PythonAPI" / "carla" / "dist" / "carla-0.9.10-py3.7-linux-x86_64.egg").write_bytes(b"")
    (carla / "CarlaUE4.sh").write_text(f"#!{sys.executable}\n{FAKE_SERVER}")
    (carla / "CarlaUE4.sh").chmod(0o755)
    (board / "leaderboard").mkdir(parents=True)
    (board / "leaderboard" / "leaderboard_evaluator.py").write_text(FAKE_EVALUATOR)
    (board / "leaderboard" / "crash_once").write_text("")
    (tmp_path / "scenario_runner" / "srunner").mkdir(parents=True)
    (tmp_path / "scenarios.json").write_text("{}")
    routes = "".join(f'<route id="{i}" town="Town05"/>' for i in ("1", "2", "3", "99", "4"))
    (tmp_path / "routes.xml").write_text(f"<routes>{routes}</routes>")
    cfg = load_config("sim_demo", ["model.decoder_depth=1"])
    ckpt = save_checkpoint(tmp_path / "ckpt", build_model(cfg.model), cfg)
    return dict(
        checkpoint=ckpt,
        carla_root=carla,
        leaderboard_root=board,
        routes=tmp_path / "routes.xml",
        scenarios=tmp_path / "scenarios.json",
        out=tmp_path / "out",
    )


def test_carla_shards_run_as_tasks_restart_crashes_and_record_a_route_that_always_fails(two_nodes, tmp_path, capsys):
    from efficientfuser.agents import leaderboard_run as lr
    from efficientfuser.eval.results import read_results

    paths = fake_carla(tmp_path)
    options = lr.CarlaEvalOptions(
        servers=2,
        max_restarts=1,
        settle=0.0,
        poll_interval=0.05,
        server_wait=30.0,
        server_cpus=1,
        server_gpus=0,
        ray=two_nodes.address,
        base_port=23000,
        base_tm_port=24000,
    )
    assert lr.carla_eval_command(**paths, options=options) == 0
    out = capsys.readouterr().out
    records = {r["route_id"]: r for r in read_results(paths["out"] / "merged_results.json")}
    assert sorted(records) == [f"RouteScenario_{i}" for i in ("1", "2", "3", "4", "99")]
    failed = records["RouteScenario_99"]
    assert failed["status"] == "Failed - Simulation crashed" and failed["meta"]["tries"] == 2
    assert "evaluator exited with 3" in failed["meta"]["failure"]
    assert all(r["status"] == "Completed" for k, r in records.items() if k != "RouteScenario_99")
    assert (tmp_path / "leaderboard" / "leaderboard" / "crash_once.taken").exists()  # one crash, resumed
    assert "evaluator exited with 4" in out and "2 shards as tasks of the Ray cluster" in out
    summary = json.loads((paths["out"] / "summary.json").read_text())
    assert summary["complete"] and summary["driving_score"] == pytest.approx(80.0)
    assert all((paths["out"] / "logs" / f"evaluator_{k}.log").exists() for k in (0, 1))
    # run again: every shard finished, nothing is sent
    assert lr.carla_eval_command(**paths, options=options) == 0
    assert "already finished" in capsys.readouterr().out


def test_bench2drive_shards_run_as_tasks_and_send_their_metric_files_back(two_nodes, tmp_path):
    from efficientfuser.agents import b2d_eval
    from tests.test_b2d_eval import OPTIONS, fake_checkout

    paths = fake_checkout(tmp_path)
    options = b2d_eval.Bench2DriveEvalOptions(**OPTIONS, ray=two_nodes.address, server_cpus=1, server_gpus=0)
    assert b2d_eval.b2d_eval_command(**paths, routes="dev10", options=options) == 0
    metrics = sorted(p.parent.name for p in (paths["out"] / "metrics").rglob("metric_info.json"))
    assert metrics == [f"RouteScenario_{i}_rep0_Town12_x" for i in (1, 2, 3)]
    summary = json.loads((paths["out"] / "summary.json").read_text())
    assert summary["complete"] and summary["comfort"] == pytest.approx(75.0)
    failed = json.loads((paths["out"] / "results" / "shard_0.json").read_text())["_checkpoint"]["records"][1]
    assert failed["status"] == b2d_eval.STATUS_GIVEN_UP
