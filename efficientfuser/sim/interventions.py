"""Intervention data (HG-DAgger): a trained model drives, the expert watches and takes over.

Imitation from the expert's own drives never shows the states the model gets itself into: a
car a metre off the lane centre in a roundabout, or standing at a clear junction because the
model did not dare to go. Here the model drives the training routes through the same
:class:`~efficientfuser.agents.sim_agent.SimAgent` that is evaluated; the expert is asked for
its action at every step, and when a :class:`TakeoverRule` fires it drives for ``hold_steps``
steps. Each takeover is written as its own TCP-layout episode (``<route>_take<NN>``) with the
expert's actions as labels, so the waypoint targets (the next frames' positions) are the
expert's trajectory, never the model's.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from efficientfuser.eval.records import COLLISIONS_VEHICLE
from efficientfuser.sim.config import SimConfig
from efficientfuser.sim.expert import Expert, measurements_of
from efficientfuser.sim.routes import wrap
from efficientfuser.sim.world import Observation, SimWorld

STALL, LATERAL, HEADING, NO_YIELD = "stall", "lateral", "heading", "no_yield"


@dataclass(frozen=True)
class TakeoverRule:
    """When the expert takes the wheel from the model (speeds m/s, distances m)."""

    max_lateral_m: float = 1.0        # off the planned lanes' centre line by more than this
    max_heading_rad: float = 0.35     # heading off the lane's by more than this (20 deg)
    stall_steps: int = 5              # standing while the expert would go, this many steps
    stall_speed: float = 0.5
    go_throttle: float = 0.3          # the expert's throttle that counts as "go"
    yield_brake: float = 0.5          # the expert brakes at least this while the model accelerates
    hold_steps: int = 15              # steps the expert drives per takeover (3 s at 5 Hz)

    def __post_init__(self) -> None:
        if self.hold_steps < 1 or self.stall_steps < 1:
            raise ValueError("TakeoverRule: hold_steps and stall_steps must be >= 1")


def takeover_reason(rule: TakeoverRule, obs: Observation, model_control, expert_control,
                    expert: Expert, stalled_steps: int) -> Optional[str]:
    """Why the expert should take over at this step (None: let the model drive). Reads the
    privileged state, which only the expert and this rule ever see."""
    pv = obs.privileged
    proj = pv.path.project(pv.ego.position, expert.hint)
    if abs(proj.lateral) > rule.max_lateral_m:
        return LATERAL
    if abs(float(wrap(pv.ego.heading - pv.path.heading[proj.index]))) > rule.max_heading_rad:
        return HEADING
    if stalled_steps >= rule.stall_steps:
        return STALL
    m_throttle, _, m_brake = model_control
    if expert.waiting and expert_control[2] >= rule.yield_brake and m_brake < 0.1 and m_throttle > 0.05:
        return NO_YIELD
    return None


@dataclass
class InterventionStats:
    routes: int = 0
    takeovers: int = 0
    kept: int = 0                     # takeover episodes written
    frames: int = 0
    model_crashes: int = 0            # routes the model crashed on (between takeovers)
    reasons: Counter = field(default_factory=Counter)

    def add(self, other: "InterventionStats") -> None:
        for name in ("routes", "takeovers", "kept", "frames", "model_crashes"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.reasons.update(other.reasons)


def collect_interventions(routes: Iterable, out_dir, agent, sim_cfg: SimConfig | None = None,
                          rule: TakeoverRule | None = None, min_frames: int = 5,
                          include_focus: bool = True) -> InterventionStats:
    """Drive ``routes`` with ``agent`` (a SimAgent) under the expert's watch; write every
    takeover with at least ``min_frames`` frames (a sample needs the recorded frames of its
    waypoints after it: ``data.sources.needed_future``) under ``out_dir``. A takeover that ends in a
    collision is dropped. A finished route leaves a ``.<route_id>.done`` marker and is not
    driven again when the collection is rerun into the same folder."""
    import shutil

    from efficientfuser.data.writer import EpisodeWriter

    cfg = sim_cfg or SimConfig()
    rule = rule or TakeoverRule()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    world, expert = SimWorld(cfg), Expert(cfg)
    stats = InterventionStats()

    def finish(writer, crashed: bool) -> None:
        if crashed or writer.count < min_frames:
            writer.abort()
            return
        writer.close()
        stats.kept += 1
        stats.frames += writer.count

    try:
        for route in routes:
            done = out_dir / f".{route.route_id}.done"
            if done.exists():
                continue
            for stale in out_dir.glob(f"{route.route_id}_take*"):   # from an interrupted run
                shutil.rmtree(stale)
            stats.routes += 1
            obs = world.reset(route)
            expert.reset()
            agent.reset()
            agent.set_route(list(world.plan))
            writer, hold, stalled, taken = None, 0, 0, 0
            try:
                while not world.done:
                    clean = expert.step(obs)
                    model = agent.step(obs)     # always stepped: its planner and PIDs stay current
                    stalled = stalled + 1 if (obs.speed < rule.stall_speed and clean[0] >= rule.go_throttle
                                              and model[0] < 0.05) else 0
                    if hold == 0:
                        reason = takeover_reason(rule, obs, model, clean, expert, stalled)
                        if reason is not None:
                            writer = EpisodeWriter(out_dir, f"{route.route_id}_take{taken:02d}")
                            hold, stalled, taken = rule.hold_steps, 0, taken + 1
                            stats.takeovers += 1
                            stats.reasons[reason] += 1
                    control = model
                    if hold > 0:
                        sup = {"action": np.array(clean, dtype=np.float32),
                               "only_ap_brake": np.array(float(expert.waiting), dtype=np.float32)}
                        writer.add(obs.front_rgb, measurements_of(obs), sup,
                                   focus_rgb=obs.focus_rgb if include_focus else None)
                        control, hold = clean, hold - 1
                        if hold == 0:
                            finish(writer, crashed=False)
                            writer = None
                    obs = world.step(control)
            except BaseException:
                if writer is not None:
                    writer.abort()
                raise
            crashed = bool(world.monitor.infractions[COLLISIONS_VEHICLE])
            if writer is not None:            # the route ended while the expert drove
                finish(writer, crashed)
            elif crashed:
                stats.model_crashes += 1
            done.touch()
    finally:
        world.close()
    return stats


def describe(stats: InterventionStats) -> str:
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(stats.reasons.items())) or "none"
    rate = stats.takeovers / max(stats.routes, 1)
    return (f"{stats.routes} routes driven by the model, {stats.takeovers} takeovers "
            f"({rate:.1f} per route: {reasons}), {stats.kept} episodes / {stats.frames} frames "
            f"kept, {stats.model_crashes} model crashes")
