"""Intervention data (HG-DAgger): when the expert takes over, what is written, and that
the collection does not depend on the number of worker processes."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from efficientfuser.config import load_config
from efficientfuser.config.sim_checks import checked_sim_config
from efficientfuser.data.dataset import DrivingDataset
from efficientfuser.data.sources import needed_future
from efficientfuser.sim.collect import (
    HEADING,
    LATERAL,
    NO_YIELD,
    STALL,
    TakeoverRule,
    collect_interventions,
    takeover_reason,
)
from efficientfuser.sim.collect_routes import intervention_routes
from efficientfuser.sim.routes import Projection
from efficientfuser.sim.suites import TRAFFIC_SEED0, training_routes
from tests.sim_drivers import ScriptedDriver

TAKEOVER_ROUTE = training_routes(1, seed0=TRAFFIC_SEED0["interventions"])


def _obs(lateral=0.0, heading=0.0):
    path = SimpleNamespace(project=lambda xy, hint=None: Projection(10.0, lateral, 0, 0), heading=np.zeros(1))
    ego = SimpleNamespace(position=np.zeros(2), heading=heading)
    return SimpleNamespace(privileged=SimpleNamespace(path=path, ego=ego))


def test_takeover_reasons():
    rule = TakeoverRule()
    calm = SimpleNamespace(hint=0, waiting=False)
    yielding = SimpleNamespace(hint=0, waiting=True)
    go, brake = (0.5, 0.0, 0.0), (0.0, 0.0, 0.8)
    assert takeover_reason(rule, _obs(), go, go, calm, 0) is None
    assert takeover_reason(rule, _obs(lateral=-1.2), go, go, calm, 0) == LATERAL
    assert takeover_reason(rule, _obs(heading=0.5), go, go, calm, 0) == HEADING
    assert takeover_reason(rule, _obs(), brake, go, calm, rule.stall_steps - 1) is None
    assert takeover_reason(rule, _obs(), brake, go, calm, rule.stall_steps) == STALL
    assert takeover_reason(rule, _obs(), go, brake, yielding, 0) == NO_YIELD  # it would not yield
    assert takeover_reason(rule, _obs(), brake, brake, yielding, 0) is None  # it yields too
    with pytest.raises(ValueError, match="hold_steps"):
        TakeoverRule(hold_steps=0)


@pytest.mark.parametrize(
    "control, reasons",
    [
        ((0.5, 1.0, 0.0), {LATERAL, HEADING}),  # steers off
        ((0.0, 0.0, 1.0), {STALL}),
    ],
)  # never goes
def test_takeovers_are_written_as_expert_episodes(tmp_path, control, reasons):
    cfg = load_config("sim_demo")
    rule, need = TakeoverRule(hold_steps=12), needed_future(cfg)  # a sample needs `need` later frames
    stats = collect_interventions(
        TAKEOVER_ROUTE, tmp_path, ScriptedDriver([control]), checked_sim_config(cfg), rule, min_frames=need + 1
    )
    assert stats.routes == 1 and stats.takeovers >= 1
    assert set(stats.reasons) <= reasons and stats.reasons
    episodes = sorted(p for p in tmp_path.iterdir() if p.is_dir())
    assert len(episodes) == stats.kept >= 1
    assert all("_take" in p.name for p in episodes)
    counts = [len(list((p / "measurements").glob("*.json"))) for p in episodes]
    assert sum(counts) == stats.frames and all(need + 1 <= c <= rule.hold_steps for c in counts)
    data = DrivingDataset(tmp_path, cfg, train=False)
    assert len(data) == sum(c - need for c in counts)
    actions = np.stack([data.raw(i).supervision.action for i in range(len(data))])
    assert not np.allclose(actions, np.array(control)), "labels must be the expert's, not the driver's"
    again = collect_interventions(
        TAKEOVER_ROUTE, tmp_path, ScriptedDriver([control]), checked_sim_config(cfg), rule, min_frames=need + 1
    )
    assert again.routes == 0 and sorted(p for p in tmp_path.iterdir() if p.is_dir()) == episodes


def test_intervention_collection_is_independent_of_workers(tmp_path):
    from efficientfuser.checkpoint import save_checkpoint
    from efficientfuser.model import build_model

    cfg = load_config("sim_demo", ["model.decoder_depth=1", "sim.timeout_base_s=10", "sim.timeout_per_m_s=0.02"])
    ckpt = save_checkpoint(tmp_path / "ckpt", build_model(cfg.model), cfg)
    routes = training_routes(2, seed0=TRAFFIC_SEED0["interventions"])
    one = intervention_routes(routes, tmp_path / "w1", ckpt, workers=1, progress=False)
    two = intervention_routes(routes, tmp_path / "w2", ckpt, workers=2, progress=False)
    assert one.routes == two.routes == 2 and one.takeovers == two.takeovers >= 1

    def tree(folder: Path):
        return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}

    assert tree(tmp_path / "w1") == tree(tmp_path / "w2")
