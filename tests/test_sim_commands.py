"""``efficientfuser collect`` / ``evaluate`` on the embedded simulator: worker
processes change nothing, the collector's output is what the dataset reads, a checkpoint
drives and is scored and reported."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from efficientfuser.config import Config, ConfigError, load_config
from efficientfuser.config.sim_checks import checked_sim_config
from efficientfuser.eval.records import without_fields
from efficientfuser.sim.collect_routes import collect_routes, episode_seed
from efficientfuser.sim.driver_factory import DriverSpec
from efficientfuser.sim.evaluation import evaluate, evaluate_routes
from efficientfuser.sim.suites import TRAFFIC_SEED0, data_routes, get_suite, repeated, route_pool, training_routes

WALL_CLOCK = ("duration_system",)


def _strip(record):
    """A record without its wall-clock fields."""
    return without_fields(record, WALL_CLOCK)


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_evaluate_workers_match_one_process():
    routes = get_suite("sim-short")[:3]
    spec = DriverSpec("baseline", Config())
    one = evaluate_routes(spec, routes, workers=1, progress=False)
    two = evaluate_routes(spec, routes, workers=2, progress=False)
    assert [r["route_id"] for r in two] == [r.route_id for r in routes]
    assert _strip(one) == _strip(two)
    assert all("duration_system" in r["meta"] for r in one)


def test_collect_is_read_by_dataset_and_independent_of_workers(tmp_path):
    from efficientfuser.data.dataset import DrivingDataset

    cfg = load_config("sim_demo")
    routes = training_routes(2)
    assert episode_seed(0, routes[0]) != episode_seed(0, routes[1])
    assert episode_seed(0, routes[0]) != episode_seed(1, routes[0])
    stats1 = collect_routes(routes, tmp_path / "w1", cfg, noise_fraction=0.5, seed=3, workers=1, progress=False)
    stats2 = collect_routes(routes, tmp_path / "w2", cfg, noise_fraction=0.5, seed=3, workers=2, progress=False)
    assert stats1 == stats2 and stats1.episodes == 2 and stats1.kept >= 1
    tree1, tree2 = _tree(tmp_path / "w1"), _tree(tmp_path / "w2")
    assert tree1.keys() == tree2.keys() and tree1 == tree2  # same episodes, same bytes
    assert any("_noise/" in k for k in tree1)  # ... the noisy one included

    data = DrivingDataset(tmp_path / "w1", cfg, train=False)
    assert len(data) > 0
    H, W = cfg.data.camera_size
    moving = 0
    for i in range(0, len(data), 7):
        s, raw = data[i], data.raw(i)
        assert raw.focus_image is not None and raw.focus_image.parent.name == "rgb_focus"
        assert tuple(s["main"].shape[-2:]) == (H, W)
        assert not np.allclose(s["focus"].numpy(), s["main"].numpy())  # the zoomed render, not a copy
        if raw.ego.speed > 2.0:  # the expert drives forward here
            wp = s["waypoints"].numpy()
            assert wp[-1, 0] > 1.0 and wp[-1, 0] > abs(wp[-1, 1]), wp
            assert np.all(np.diff(wp[:, 0]) > -0.2), wp
            moving += 1
    assert moving > 0


def test_collect_resumes_without_redoing_episodes(tmp_path):
    cfg = load_config("sim_demo")
    routes = training_routes(1)
    first = collect_routes(routes, tmp_path, cfg, noise_fraction=0.0, workers=1, progress=False)
    again = collect_routes(routes, tmp_path, cfg, noise_fraction=0.0, workers=1, progress=False)
    assert first.episodes == 1 and again.episodes == 0


def test_model_checkpoint_evaluates_scores_and_reports(tmp_path):
    from efficientfuser.checkpoint import save_checkpoint
    from efficientfuser.eval.results import summarize_files
    from efficientfuser.model import build_model
    from efficientfuser.sim.driver_factory import checkpoint_config
    from efficientfuser.sim.report import write_report

    # a short timeout keeps the untrained model's drive (and its GIF) short
    cfg = load_config("sim_demo", ["model.decoder_depth=1", "sim.timeout_base_s=3", "sim.timeout_per_m_s=0.02"])
    ckpt = save_checkpoint(tmp_path / "ckpt", build_model(cfg.model), cfg)
    out = tmp_path / "eval" / "results.json"
    summary = evaluate("model", "sim-short", out, checkpoint=ckpt, workers=1, progress=False, limit=1)
    assert summary["routes"] == 1
    scored = summarize_files([out])
    assert scored["routes"] == 1
    assert scored["driving_score"] == pytest.approx(summary["driving_score"])

    gif = DriverSpec("model", checkpoint_config(ckpt), str(ckpt))
    report = write_report(out.parent, {"model": summary}, "sim-short", gif_driver=gif)
    text = report.read_text()
    assert report.name == "report.md" and "| model |" in text
    png, gif = out.parent / "infractions_model.png", out.parent / "route.gif"
    assert png.stat().st_size > 0 and gif.stat().st_size > 0
    assert png.name in text and gif.name in text
    import imageio.v2 as imageio

    frames = imageio.mimread(gif)
    assert len(frames) >= 2 and frames[0].shape[1] > frames[0].shape[0]  # main | focus side by side


def test_demo_drives_checkpoints_on_onnxruntime_as_on_torch(tmp_path):
    import os

    from efficientfuser.checkpoint import save_checkpoint
    from efficientfuser.demo import demo_command, prepare_checkpoint
    from efficientfuser.model import build_model

    cfg = load_config("sim_demo", ["model.decoder_depth=1", "sim.timeout_base_s=3", "sim.timeout_per_m_s=0.02"])
    folder = save_checkpoint(tmp_path / "ckpt", build_model(cfg.model), cfg)
    prepare_checkpoint(folder, "onnx")
    graph = folder / "model.onnx"
    stamp = graph.stat().st_mtime_ns
    prepare_checkpoint(folder, "onnx")  # up to date: not written again
    assert graph.stat().st_mtime_ns == stamp
    weights = folder / "model.safetensors"
    os.utime(weights, ns=(stamp + 10**9, stamp + 10**9))  # newer weights: exported again
    prepare_checkpoint(folder, "onnx")
    assert graph.stat().st_mtime_ns > stamp
    with pytest.raises(ConfigError, match="demo.backend"):
        demo_command(out=tmp_path / "demo", set=["demo.backend=tensorrt"])  # refused before any work
    with pytest.raises(ConfigError, match="--set demo.intervention_weight=-1: must be >= 0, got -1"):
        demo_command(out=tmp_path / "demo", set=["demo.intervention_weight=-1"])
    assert not (tmp_path / "demo").exists()

    runs = {
        b: evaluate(
            "model",
            "sim-short",
            tmp_path / b / "r.json",
            checkpoint=folder,
            workers=1,
            progress=False,
            limit=1,
            backend=b,
        )
        for b in ("torch", "onnx")
    }
    for key in ("driving_score", "route_completion", "infraction_penalty"):
        assert runs["onnx"][key] == pytest.approx(runs["torch"][key], abs=1e-3), key


def test_checked_sim_config_refuses_mismatched_camera():
    cfg = load_config("sim_bev", ["sim.main_size=[96,96]"])
    with pytest.raises(ConfigError) as err:
        checked_sim_config(cfg)
    assert "sim.main_size" in str(err.value) and "data.camera_size" in str(err.value)
    assert checked_sim_config(load_config("sim_demo")).main_size == (128, 128)


def test_checked_sim_config_refuses_a_waypoint_interval_other_than_the_sim_step():
    # TCP's 0.5 s would make the tracker read 0.4 s waypoints as a slower plan and brake
    with pytest.raises(ConfigError, match=r"control.waypoint_dt 0.5 must equal data.waypoint_stride 2 .* 0.4 s"):
        checked_sim_config(load_config("sim_demo", ["control.waypoint_dt=0.5"]))
    assert checked_sim_config(load_config("sim_demo", ["data.waypoint_stride=1", "control.waypoint_dt=0.2"]))


def test_evaluate_rejects_bad_arguments(tmp_path):
    with pytest.raises(ConfigError, match="--driver"):
        evaluate("pilot", "sim-short", tmp_path / "r.json")
    with pytest.raises(ConfigError, match="--checkpoint"):
        evaluate("model", "sim-short", tmp_path / "r.json")
    with pytest.raises(ConfigError, match="--limit"):
        evaluate("baseline", "sim-short", tmp_path / "r.json", limit=-1)
    with pytest.raises(ConfigError, match="--driver: must be one of model, expert, baseline, tracker"):
        evaluate("blind", "sim-short", tmp_path / "r.json")


def test_demo_fine_tunes_at_half_then_the_second_phase_rate():
    from efficientfuser.demo import finetune_config
    from efficientfuser.train.module import learning_rate

    cfg = load_config("sim_demo")
    tuned = finetune_config(cfg, 2)
    assert tuned.train.epochs == 2 and tuned.model == cfg.model and tuned.control == cfg.control
    assert [learning_rate(e, tuned.train) for e in (0, 1)] == [cfg.train.lr / 2, cfg.train.lr_second_phase]
    assert learning_rate(0, finetune_config(cfg, 1).train) == cfg.train.lr / 2
    assert tuned.data == cfg.data
    weighted = finetune_config(cfg, 1, {"interventions*": 3})
    assert weighted.data.weights == {"interventions*": 3.0} and cfg.data.weights == {}
    assert tuned.train.freeze_image_stages == 0 and finetune_config(cfg, 1, freeze=2).train.freeze_image_stages == 2


def test_demo_rounds_fine_tune_their_epochs_and_the_last_its_own():
    from efficientfuser.demo import demo_command, round_configs

    cfg = load_config("sim_demo")
    weights = {"interventions*": 3.0}
    tunes = round_configs(cfg, 3, 1, 2, weights)
    assert [t.train.epochs for t in tunes] == [1, 1, 2]
    assert all(t.data.weights == weights for t in tunes)
    assert [t.train.epochs for t in round_configs(cfg, 2, 1, 0, weights)] == [1, 1]  # 0: as the others
    assert round_configs(cfg, 0, 1, 2, weights) == []
    with pytest.raises(ConfigError, match="--set demo.last_finetune_epochs=-1: must be >= 0, got -1"):
        demo_command(out=Path("/nonexistent/demo"), set=["demo.last_finetune_epochs=-1"])
    assert [t.train.freeze_image_stages for t in round_configs(cfg, 2, 1, 2, weights, freeze=1)] == [1, 1]
    with pytest.raises(ConfigError, match="--set demo.finetune_freeze=4: must be 0 to 3"):
        demo_command(out=Path("/nonexistent/demo"), set=["demo.finetune_freeze=4"])


def test_tracker_driver_follows_the_experts_plan_with_the_recipes_tracker(tmp_path):
    # the sim recipe's tracker on perfect waypoints drives the first routes without a fault
    summary = evaluate(
        "tracker", "sim-short", tmp_path / "r.json", limit=2, progress=False, cfg=load_config("sim_demo")
    )
    assert summary["routes"] == 2 and summary["driving_score"] == pytest.approx(100.0)


def test_onnx_and_expert_workers_import_no_torch():
    """What a worker driving the expert, the baseline or an ONNX model imports leaves torch out
    (importing it costs each spawned worker seconds)."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import efficientfuser.sim.commands, efficientfuser.sim.evaluation, efficientfuser.sim.collect_routes\n"
        "import efficientfuser.agents.sim_agent, efficientfuser.deploy.runtime, efficientfuser.checkpoint\n"
        "print(sorted(m for m in ('torch', 'timm', 'lightning') if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.stdout.strip() == "[]"


def test_intervention_rounds_can_drive_the_next_block_of_training_routes(tmp_path, monkeypatch):
    # round r drives the r-th block: other traffic each round, and over three rounds of 24 every
    # scenario of sim-short (the first 24 routes are intersections and roundabouts, no merge)
    from efficientfuser.demo import round_configs, train_and_tune
    from efficientfuser.sim import collect_routes, commands
    from efficientfuser.sim.collect import InterventionStats
    from efficientfuser.train import run

    driven = []
    monkeypatch.setattr(
        collect_routes,
        "intervention_routes",
        lambda routes, out, *a, **kw: driven.append(routes) or InterventionStats(),
    )
    commands.interventions_command(
        checkpoint=tmp_path, out=tmp_path / "i", episodes=24, waiting_episodes=8, route_block=2
    )
    (block,) = driven
    assert [r.route_id for r in block] == (
        [f"train_{i:04d}" for i in range(48, 72)] + [f"train-wait_{i:04d}" for i in range(16, 24)]
    )
    assert [(r.seed, r.density) for r in block[:24]] == [
        (r.seed, r.density) for r in training_routes(72, seed0=TRAFFIC_SEED0["interventions"])[48:]
    ]
    with pytest.raises(ConfigError, match="--route-block: must be >= 0, got -1$"):
        commands.interventions_command(checkpoint=tmp_path, out=tmp_path / "i", route_block=-1)
    assert not (tmp_path / "i").exists()
    drives = lambda routes: [(r.map_name, r.nodes) for r in routes]  # noqa: E731
    assert drives(training_routes(24, start=24)) == drives(route_pool("train")[24:48])  # the pool's next routes

    calls = []
    monkeypatch.setattr(
        collect_routes,
        "intervention_block",
        lambda **kw: calls.append((kw["out"].name, kw["block"], kw["checkpoint"].parent.name)) or InterventionStats(),
    )
    monkeypatch.setattr(run, "fit", lambda cfg, data, val, out, **kw: None)
    tunes = round_configs(load_config("sim_demo"), 3, 1, 2, {})
    demo = ["demo.backend=torch", "demo.workers=1"]
    last = train_and_tune(load_config("sim_demo", demo + ["demo.rotate_routes=true"]), tunes, tmp_path / "demo")
    assert last == tmp_path / "demo" / "model_tuned_3" / "best"
    assert calls == [
        ("interventions", 0, "model"),
        ("interventions_2", 1, "model_tuned"),
        ("interventions_3", 2, "model_tuned_2"),
    ]
    calls.clear()
    train_and_tune(load_config("sim_demo", demo), tunes, tmp_path / "demo")  # the default
    assert [block for _, block, _ in calls] == [0, 0, 0]


def test_the_traffic_seed_blocks_keep_their_values_and_do_not_overlap():
    assert TRAFFIC_SEED0 == {
        "sim-short": 1000,
        "sim-long": 2000,
        "val-short": 3000,
        "test-short": 4000,
        "test-long": 5000,
        "expert": 50_000,
        "expert-waiting": 90_000,
        "interventions": 60_000,
        "interventions-waiting": 100_000,
        "heldout": 70_000,
        "heldout-waiting": 80_000,
    }
    assert [r.seed for r in get_suite("sim-short")] == list(range(1000, 1032))
    assert [r.seed for r in get_suite("sim-long")] == list(range(2000, 2010))
    assert [r.seed for r in repeated(get_suite("sim-long")[:2], 2)] == [2000, 2001, 2000 + 7919, 2001 + 7919]
    expert = data_routes("expert", 3, 2)
    assert [r.route_id for r in expert] == [
        "train_0000",
        "train_0001",
        "train_0002",
        "train-wait_0000",
        "train-wait_0001",
    ]
    assert [r.seed for r in expert] == [50_000, 50_001, 50_002, 90_000, 90_001]
    assert [r.seed for r in data_routes("heldout", 1, 1)] == [70_000, 80_000]
    assert [r.seed for r in data_routes("interventions", 2, 1, block=1)] == [60_002, 60_003, 100_001]
    firsts = sorted(TRAFFIC_SEED0.values())
    assert all(b - a >= 1000 for a, b in zip(firsts, firsts[1:]))
