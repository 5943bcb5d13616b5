"""Training data from the embedded simulator, in TCP's layout: the expert's own drives, and its
takeovers of a trained model's drives (HG-DAgger).

Both are hooks on the one episode loop (:func:`efficientfuser.sim.world.run_episode`): a driver
that decides what the car gets (:class:`NoisyExpert`, :class:`Takeover`) and a recorder called
at every step that writes the frames with the expert's action as the label, through
:class:`efficientfuser.data.writer.EpisodeWriter` (an episode appears whole or not at all).

* :func:`collect` drives routes with the expert, a fraction of them with noise on the control
  the car receives (the label stays the clean action), so the data shows recoveries. Crashed
  episodes are dropped.
* :func:`collect_interventions` lets a model drive, through the same
  :class:`~efficientfuser.agents.sim_agent.SimAgent` that is evaluated; the expert is asked for
  its action at every step, and when a :class:`TakeoverRule` fires it drives for
  ``hold_steps`` steps. Imitation of the expert's own drives never shows the states the model
  gets itself into (a car off the lane centre in a roundabout, or standing at a clear junction);
  each takeover is written as its own episode (``<route>_take<NN>``), so the waypoint targets
  (the next frames' positions) are the expert's trajectory, never the model's.
"""

from __future__ import annotations

import shutil
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from efficientfuser.config import AgentConfig, SimConfig
from efficientfuser.data.writer import EpisodeWriter
from efficientfuser.eval.records import COLLISIONS_VEHICLE
from efficientfuser.rig import Rig
from efficientfuser.sim.drivers import Expert
from efficientfuser.sim.routes import wrap
from efficientfuser.sim.world import Observation, SimWorld, run_episode


def measurements_of(obs: Observation) -> dict:
    """TCP's measurement keys: x/y = north/east metres, theta = compass, target and commands."""
    return {
        "x": obs.position[0],
        "y": obs.position[1],
        "theta": obs.compass,
        "speed": obs.speed,
        "x_target": obs.target_point[0],
        "y_target": obs.target_point[1],
        "target_command": int(obs.command),
        "command": int(obs.command),
        "timestamp": obs.timestamp,
    }


def supervision(action, waiting: bool) -> dict:
    """One frame's labels: ``action`` = [throttle, steer, brake] and ``only_ap_brake`` (1 when
    the expert brakes because it yields to traffic, TCP's flag). No Beta targets (the expert
    has no distribution): training builds them from the action where it is asked to
    (``train.loss.action_concentration``)."""
    return {"action": np.array(action, dtype=np.float32), "only_ap_brake": np.array(float(waiting), dtype=np.float32)}


def _add(writer: EpisodeWriter, obs: Observation, action, waiting: bool, include_focus: bool) -> None:
    writer.add(
        obs.front_rgb,
        measurements_of(obs),
        supervision(action, waiting),
        focus_rgb=obs.focus_rgb if include_focus else None,
    )


# ----------------------------------------------------------------------------------------------
# the expert's drives


@dataclass
class CollectStats:
    episodes: int = 0
    kept: int = 0
    crashed: int = 0
    frames: int = 0
    waiting_frames: int = 0


class NoisyExpert:
    """The expert, and on a noisy episode Gaussian noise (std ``noise_std`` on acceleration
    and steer, in units of the control range, held for 1-3 steps) on the control the car gets;
    ``label`` and ``waiting`` are the clean action's."""

    def __init__(self, expert: Expert, rng: np.random.Generator, noisy: bool, noise_std: tuple[float, float]) -> None:
        self.expert, self.rng, self.noisy, self.noise_std = expert, rng, noisy, noise_std
        self.label, self.waiting = (0.0, 0.0, 0.0), False

    def reset(self) -> None:
        self.expert.reset()
        self.hold, self.offset = 0, np.zeros(2)

    def set_route(self, route_points) -> None:
        self.expert.set_route(route_points)

    def step(self, obs: Observation):
        clean = self.expert.step(obs)
        self.label, self.waiting = clean, self.expert.waiting
        if not self.noisy:
            return clean
        if self.hold <= 0:
            self.offset = self.rng.normal(0.0, self.noise_std)
            self.hold = int(self.rng.integers(1, 4))
        self.hold -= 1
        acc = clean[0] - clean[2] + self.offset[0]
        return max(acc, 0.0), float(np.clip(clean[1] + self.offset[1], -1, 1)), max(-acc, 0.0)


class ExpertRecorder:
    """Writes every ``save_every``-th step with the expert's label; past the route's end
    (``world.done``), with the coasting control as the label."""

    def __init__(self, writer: EpisodeWriter, driver: NoisyExpert, save_every: int, include_focus: bool):
        self.writer, self.driver, self.save_every, self.include_focus = writer, driver, save_every, include_focus
        self.steps = self.waits = 0

    def __call__(self, obs: Observation, control, world: SimWorld) -> None:
        if self.steps % self.save_every == 0:
            label, waiting = (control, False) if world.done else (self.driver.label, self.driver.waiting)
            _add(self.writer, obs, label, waiting, self.include_focus)
            self.waits += int(waiting)
        self.steps += 1


def episode_meta(route) -> dict:
    """What an episode records of its drive (``data.writer.EPISODE_META``): its town and the
    town's split, the route and its traffic seed."""
    town = route.town
    return {"town": town.name, "split": town.split, "route_id": route.route_id, "traffic_seed": int(route.seed)}


def collect(
    routes: Iterable,
    out_dir,
    sim_cfg: SimConfig | None = None,
    noise_fraction: float = 0.5,
    noise_std: tuple[float, float] = (0.25, 0.15),
    save_every: int = 1,
    include_focus: bool = True,
    seed: int = 0,
    log=None,
    run_on: int = 0,
    agent_cfg: AgentConfig | None = None,
    rig: Rig | None = None,
) -> CollectStats:
    """Drive ``routes`` (``Route`` objects, e.g. ``suites.training_routes(n)`` or a suite)
    with the expert and write one TCP-layout episode per route under ``out_dir``, a route
    already there skipped.

    A fraction ``noise_fraction`` of the episodes is driven by :class:`NoisyExpert`. Episodes
    in which the ego crashed are dropped entirely. Every ``save_every``-th step is written
    (5 Hz policy: 1 = 5 Hz, like TCP's 2 Hz at 2-3). ``run_on``: after arriving, the car
    coasts on for this many more steps, recorded with that control as the label, so that the
    last frames before the route's end have the later frames their waypoints need
    (``data.sources.needed_future``) and become samples; the routes end 30 m before their spur
    does. ``agent_cfg``, ``rig``: the route planner's distances and the cameras
    (:class:`~efficientfuser.sim.world.SimWorld`)."""
    cfg = sim_cfg or SimConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    world = SimWorld(cfg, agent_cfg, rig)
    expert = Expert(cfg)
    rng = np.random.default_rng(seed)
    stats = CollectStats()
    try:
        for route in routes:
            noisy = bool(rng.uniform() < noise_fraction)
            name = f"{route.route_id}{'_noise' if noisy else ''}"
            if (out_dir / name).exists():
                continue
            stats.episodes += 1
            writer = EpisodeWriter(out_dir, name, meta=episode_meta(route))
            driver = NoisyExpert(expert, rng, noisy, noise_std)
            recorder = ExpertRecorder(writer, driver, save_every, include_focus)
            try:
                run_episode(route, driver, world=world, views=True, on_step=recorder, run_on=run_on)
            except BaseException:
                writer.abort()
                raise
            crashed = bool(world.monitor.infractions[COLLISIONS_VEHICLE])
            if crashed or writer.count == 0:
                writer.abort()
                stats.crashed += int(crashed)
            else:
                writer.close()
                stats.kept += 1
                stats.frames += writer.count
                stats.waiting_frames += recorder.waits
            if log is not None:
                log(
                    f"{name}: {'crashed, dropped' if crashed else f'{writer.count} frames'} "
                    f"RC={world.monitor.route_completion:.0f}"
                )
    finally:
        world.close()
    return stats


# ----------------------------------------------------------------------------------------------
# the expert's takeovers of a model's drives

STALL, LATERAL, HEADING, NO_YIELD = "stall", "lateral", "heading", "no_yield"


@dataclass(frozen=True)
class TakeoverRule:
    """When the expert takes the wheel from the model (speeds m/s, distances m)."""

    max_lateral_m: float = 1.0  # off the planned lanes' centre line by more than this
    max_heading_rad: float = 0.35  # heading off the lane's by more than this (20 deg)
    stall_steps: int = 5  # standing while the expert would go, this many steps
    stall_speed: float = 0.5
    go_throttle: float = 0.3  # the expert's throttle that counts as "go"
    yield_brake: float = 0.5  # the expert brakes at least this while the model accelerates
    hold_steps: int = 15  # steps the expert drives per takeover (3 s at 5 Hz)

    def __post_init__(self) -> None:
        if self.hold_steps < 1 or self.stall_steps < 1:
            raise ValueError("TakeoverRule: hold_steps and stall_steps must be >= 1")


def takeover_reason(
    rule: TakeoverRule, obs: Observation, model_control, expert_control, expert: Expert, stalled_steps: int
) -> Optional[str]:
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
    kept: int = 0  # takeover episodes written
    frames: int = 0
    model_crashes: int = 0  # routes the model crashed on (between takeovers)
    reasons: Counter = field(default_factory=Counter)

    def add(self, other: InterventionStats) -> None:
        for name in ("routes", "takeovers", "kept", "frames", "model_crashes"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.reasons.update(other.reasons)


class Takeover:
    """The model drives; the expert is asked at every step (and the model too, so that its
    planner and PIDs stay current) and takes the wheel for ``rule.hold_steps`` steps when the
    rule fires. After a step: ``started`` (the reason of a takeover that began with it, else
    None), ``driving`` (the expert drove it), ``ended`` (a takeover's last step), ``label``
    and ``waiting`` (the expert's)."""

    uses_views = True  # the model reads the cameras

    def __init__(self, agent, expert: Expert, rule: TakeoverRule) -> None:
        self.agent, self.expert, self.rule = agent, expert, rule

    def reset(self) -> None:
        self.expert.reset()
        self.agent.reset()
        self.hold = self.stalled = self.taken = 0

    def set_route(self, route_points) -> None:
        self.agent.set_route(route_points)

    def step(self, obs: Observation):
        rule = self.rule
        clean = self.expert.step(obs)
        model = self.agent.step(obs)
        self.stalled = (
            self.stalled + 1
            if (obs.speed < rule.stall_speed and clean[0] >= rule.go_throttle and model[0] < 0.05)
            else 0
        )
        self.started = None
        if self.hold == 0:
            self.started = takeover_reason(rule, obs, model, clean, self.expert, self.stalled)
            if self.started is not None:
                self.hold, self.stalled, self.taken = rule.hold_steps, 0, self.taken + 1
        self.label, self.waiting = clean, self.expert.waiting
        self.driving = self.hold > 0
        if not self.driving:
            self.ended = False
            return model
        self.hold -= 1
        self.ended = self.hold == 0
        return clean


class TakeoverRecorder:
    """Writes each takeover of ``driver`` as its own episode; one shorter than ``min_frames``
    (a sample needs its waypoints' later frames) or one that ends in a collision is dropped."""

    def __init__(
        self,
        out_dir: Path,
        route_id: str,
        driver: Takeover,
        stats: InterventionStats,
        min_frames: int,
        include_focus: bool,
        meta: Optional[dict] = None,
    ) -> None:
        self.out_dir, self.route_id, self.driver, self.stats = out_dir, route_id, driver, stats
        self.min_frames, self.include_focus, self.meta = min_frames, include_focus, meta
        self.writer: Optional[EpisodeWriter] = None

    def __call__(self, obs: Observation, control, world: SimWorld) -> None:
        d = self.driver
        if d.started is not None:
            self.writer = EpisodeWriter(self.out_dir, f"{self.route_id}_take{d.taken - 1:02d}", meta=self.meta)
            self.stats.takeovers += 1
            self.stats.reasons[d.started] += 1
        if d.driving:
            _add(self.writer, obs, d.label, d.waiting, self.include_focus)
            if d.ended:
                self.finish(crashed=False)

    def finish(self, crashed: bool) -> None:
        """Publish the open takeover, or drop it."""
        writer, self.writer = self.writer, None
        if crashed or writer.count < self.min_frames:
            writer.abort()
            return
        writer.close()
        self.stats.kept += 1
        self.stats.frames += writer.count

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.abort()


def done_marker(out_dir: Path, route_id: str) -> Path:
    """The file that says ``route_id``'s takeovers under ``out_dir`` are all written."""
    return Path(out_dir) / f".{route_id}.done"


def collect_interventions(
    routes: Iterable,
    out_dir,
    agent,
    sim_cfg: SimConfig | None = None,
    rule: TakeoverRule | None = None,
    min_frames: int = 5,
    include_focus: bool = True,
    agent_cfg: AgentConfig | None = None,
    rig: Rig | None = None,
) -> InterventionStats:
    """Drive ``routes`` with ``agent`` (a SimAgent) under the expert's watch; write every
    takeover with at least ``min_frames`` frames (a sample needs the recorded frames of its
    waypoints after it: ``data.sources.needed_future``) under ``out_dir``. A takeover that ends in a
    collision is dropped. A finished route leaves a ``.<route_id>.done`` marker and is not
    driven again when the collection is rerun into the same folder. ``agent_cfg``, ``rig``: the
    route planner's distances and the cameras (:class:`~efficientfuser.sim.world.SimWorld`)."""
    cfg = sim_cfg or SimConfig()
    rule = rule or TakeoverRule()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    world, expert = SimWorld(cfg, agent_cfg, rig), Expert(cfg)
    stats = InterventionStats()
    try:
        for route in routes:
            done = done_marker(out_dir, route.route_id)
            if done.exists():
                continue
            for stale in out_dir.glob(f"{route.route_id}_take*"):  # from an interrupted run
                shutil.rmtree(stale)
            stats.routes += 1
            driver = Takeover(agent, expert, rule)
            recorder = TakeoverRecorder(
                out_dir, route.route_id, driver, stats, min_frames, include_focus, episode_meta(route)
            )
            try:
                run_episode(route, driver, world=world, views=True, on_step=recorder)
            except BaseException:
                recorder.abort()
                raise
            crashed = bool(world.monitor.infractions[COLLISIONS_VEHICLE])
            if recorder.writer is not None:  # the route ended while the expert drove
                recorder.finish(crashed)
            elif crashed:
                stats.model_crashes += 1
            done.touch()
    finally:
        world.close()
    return stats


def describe(stats: InterventionStats) -> str:
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(stats.reasons.items())) or "none"
    rate = stats.takeovers / max(stats.routes, 1)
    return (
        f"{stats.routes} routes driven by the model, {stats.takeovers} takeovers "
        f"({rate:.1f} per route: {reasons}), {stats.kept} episodes / {stats.frames} frames "
        f"kept, {stats.model_crashes} model crashes"
    )
