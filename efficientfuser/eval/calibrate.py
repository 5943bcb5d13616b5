"""``efficientfuser calibrate-mixing``: choose eq. 4's ``k_c`` and ``k_w`` on held-out data.

The loss estimator predicts each branch's loss, but the two are in different units: the
waypoint L1 in metres, the control term in nats (a Beta KL) or in action units (the L1 of the
Beta mean). With ``k_c = k_w = 1`` Prefer compares those numbers as they come. The paper picks
the two "based on experience"; this module picks them by measurement:

1. run the network over held-out frames, in route order;
2. form both branches' controls as the agent does: the control branch by its Beta decoding
   (``control.beta_decode``), the trajectory branch by TCP's tracker stepped frame by frame
   along each route (its PID windows filled as in a drive) and tidied as before mixing;
3. score a command by TCP's validation metric on actions, ``|d throttle| + 5 |d steer| +
   |d brake|`` against the expert's, averaged over the frames;
4. score each (k_c, k_w) of a log-spaced grid and keep the best (ties: the pair nearest 1, 1);
   a best pair on the grid's edge widens the grid a decade that way, and again, until the best
   is inside it or at :data:`K_LIMITS` (the record's ``edge`` says which k stayed at a limit:
   0.01 was a common edge, where the predicted control loss wants less weight still),
   by one of two objectives (``--objective``): ``branch_choice`` (the default), how well Prefer
   predicts which branch's command is the closer to the expert's (the mean log-likelihood of
   that label over the frames where one is, Prefer read as the probability that it is the
   control branch), or ``mix_error``, the error of the dynamic mix itself.

Why the first is the default: where one branch is the closer on most frames, ``mix_error`` pins
Prefer to it (the pair at the grid's edge) and the mix becomes that branch, which leaves the
other's strengths out of the drive (the tracker stops at lights better than the control
branch); ``branch_choice`` keeps Prefer a probability and so keeps mixing.

The report also gives the control branch alone, the trajectory branch alone, TCP's fixed mix
(alpha with the turning status, stepped along each route) and the dynamic mix at k = 1.
"""

from __future__ import annotations

import json as jsonlib
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Optional

import numpy as np

from efficientfuser import safe_json
from efficientfuser.config import Config, ConfigError
from efficientfuser.config.demo import OBJECTIVES
from efficientfuser.control.mixing import (
    Controls,
    TurningStatus,
    blend_batch,
    clean_trajectory_batch,
    decode_actions,
    finalize_batch,
    mix_tcp,
    prefer_batch,
)

ACTION_WEIGHTS = np.array([1.0, 5.0, 1.0])  # TCP's validation metric: throttle, 5 x steer, brake
K_GRID = tuple(float(k) for k in np.round(np.logspace(-2, 3, 21), 4))  # 0.01 .. 1000, 4 a decade
K_LIMITS = (1e-6, 1e6)  # how far the grid widens, a decade at a time, from an edge optimum
STEPS_A_DECADE = 4
CALIBRATION_FILE = "calibration.json"


@dataclass
class BranchFrames:
    """Per held-out frame (N of them, in route order): both branches' controls, the expert's,
    the predicted losses, and where each route starts."""

    ctrl: np.ndarray  # (N, 3) [throttle, steer, brake]
    traj: np.ndarray  # (N, 3), tidied (clean_trajectory_batch)
    expert: np.ndarray  # (N, 3)
    loss_control: np.ndarray  # (N,)
    loss_waypoint: np.ndarray  # (N,)
    route_starts: np.ndarray  # (N,) bool: the first frame of a route

    @cached_property
    def gap(self) -> np.ndarray:
        """(N,) the control branch's action error less the trajectory branch's."""
        return action_error(self.ctrl, self.expert) - action_error(self.traj, self.expert)


@dataclass
class Calibration:
    k_c: float
    k_w: float
    objective: str  # what chose them (OBJECTIVES)
    frames: int
    errors: dict[str, float]  # mode -> mean action error
    prefer_mean: float  # the calibrated Prefer, averaged over the frames
    branch_choice: float  # how often the calibrated Prefer >= 0.5 names the closer branch
    edge: dict[str, Optional[str]] = field(default_factory=dict)  # k -> "low" / "high": still at
    # K_LIMITS after widening (the objective wants it further: k_c "low" means the predicted
    # control loss is best ignored); None: the optimum is inside the grid


def action_error(controls: np.ndarray, expert: np.ndarray) -> np.ndarray:
    """(..., 3) commands against the expert's -> (...) weighted L1 (:data:`ACTION_WEIGHTS`)."""
    return np.abs(np.asarray(controls) - expert) @ ACTION_WEIGHTS


def branch_frames(model, cfg: Config, dataset, batch_size: int = 64, progress: bool = True) -> BranchFrames:
    """Run ``model`` (torch, eval mode) over ``dataset`` (no augmentation) and form both branches'
    controls frame by frame (the tracker restarted at each route's first frame)."""
    import torch
    from tqdm import tqdm

    from efficientfuser.control.pid import WaypointTracker
    from efficientfuser.data.loader import CheckedLoader
    from efficientfuser.model import INPUT_NAMES

    keys = [dataset.route_name(i) for i in range(len(dataset))]
    starts = np.array([i == 0 or keys[i] != keys[i - 1] for i in range(len(keys))])
    tracker = WaypointTracker(cfg.control)
    ctrl, traj, expert, l_c, l_w = [], [], [], [], []
    n = 0
    loader = CheckedLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    with torch.inference_mode():
        for batch in tqdm(loader, desc="calibrate: held-out frames", disable=not progress):
            out = model(**{k: batch[k] for k in INPUT_NAMES})
            ctrl.append(decode_actions(out["alpha"].numpy(), out["beta"].numpy(), cfg.control.beta_decode))
            speeds = batch["speed"][:, 0].numpy() * cfg.data.speed_scale
            for wp, speed, target in zip(out["waypoints"].numpy(), speeds, batch["target_point"].numpy()):
                if starts[n]:
                    tracker.reset()
                traj.append(tracker.step(wp, float(speed), target)[:3])
                n += 1
            expert.append(batch["action"].numpy())
            l_c.append(out["pred_loss_control"][:, 0].numpy())
            l_w.append(out["pred_loss_waypoint"][:, 0].numpy())
    return BranchFrames(
        np.concatenate(ctrl),
        clean_trajectory_batch(np.array(traj)),
        np.concatenate(expert),
        np.concatenate(l_c),
        np.concatenate(l_w),
        starts,
    )


def tcp_mix(frames: BranchFrames, alpha: float, max_throttle: float) -> np.ndarray:
    """TCP's fixed mix along each route: the turning status stepped with the mixed steer."""
    status = TurningStatus()
    out = np.empty_like(frames.ctrl)
    for i in range(len(out)):
        if frames.route_starts[i]:
            status.reset()
        mixed, _ = mix_tcp(Controls(*frames.ctrl[i]), Controls(*frames.traj[i]), status.turning, alpha, max_throttle)
        status.update(mixed.steer)
        out[i] = mixed.as_tuple()
    return out


def dynamic_error(frames: BranchFrames, k_c: float, k_w: float, max_throttle: float) -> float:
    w = prefer_batch(frames.loss_control, frames.loss_waypoint, k_c, k_w)
    return float(action_error(blend_batch(frames.ctrl, frames.traj, w, max_throttle), frames.expert).mean())


def control_closer(frames: BranchFrames) -> np.ndarray:
    """(N,) bool: the control branch's command is at least as close to the expert's."""
    return frames.gap <= 0


def choice_loss(frames: BranchFrames, k_c: float, k_w: float) -> float:
    """The mean negative log-likelihood, under Prefer, of which branch is the closer, over the
    frames where one is (a tie says nothing about the choice)."""
    gap = frames.gap
    decided = np.abs(gap) > 1e-9
    if not decided.any():
        return 0.0
    p = np.clip(prefer_batch(frames.loss_control[decided], frames.loss_waypoint[decided], k_c, k_w), 1e-6, 1 - 1e-6)
    return float(-np.mean(np.where(gap[decided] < 0, np.log(p), np.log(1 - p))))


def calibrate(
    frames: BranchFrames, cfg: Config, objective: str = "branch_choice", grid: Sequence[float] = K_GRID
) -> Calibration:
    """The (k_c, k_w) of ``grid`` x ``grid`` best by ``objective``, and every mode's error."""
    if objective not in OBJECTIVES:
        raise ValueError(f"--objective: one of {OBJECTIVES}, got {objective!r}")
    if len(frames.expert) == 0:
        raise ValueError("calibrate-mixing: the held-out data has no frames")
    top = cfg.control.max_throttle

    def score(kc: float, kw: float) -> float:
        return dynamic_error(frames, kc, kw, top) if objective == "mix_error" else choice_loss(frames, kc, kw)

    k_c, k_w, edge = search_k(score, grid)
    prefer = prefer_batch(frames.loss_control, frames.loss_waypoint, k_c, k_w)
    errors = {
        "control": float(action_error(finalize_batch(frames.ctrl, top), frames.expert).mean()),
        "trajectory": float(action_error(finalize_batch(frames.traj, top), frames.expert).mean()),
        "tcp": float(action_error(tcp_mix(frames, cfg.control.tcp_alpha, top), frames.expert).mean()),
        "dynamic_k1": dynamic_error(frames, 1.0, 1.0, top),
        "dynamic_calibrated": dynamic_error(frames, k_c, k_w, top),
    }
    return Calibration(
        k_c,
        k_w,
        objective,
        len(frames.expert),
        errors,
        float(prefer.mean()),
        float(((prefer >= 0.5) == control_closer(frames)).mean()),
        edge,
    )


def _widened(axis: list[float], low: bool) -> list[float]:
    """``axis`` with a decade more points below its first (``low``) or above its last, within
    :data:`K_LIMITS`."""
    end = axis[0] if low else axis[-1]
    steps = [10 ** ((-1 if low else 1) * i / STEPS_A_DECADE) for i in range(1, STEPS_A_DECADE + 1)]
    new = [float(f"{end * s:.4g}") for s in steps]
    new = [k for k in new if K_LIMITS[0] <= k <= K_LIMITS[1]]
    return sorted(new) + axis if low else axis + new


def search_k(
    score: Callable[[float, float], float], grid: Sequence[float] = K_GRID
) -> tuple[float, float, dict[str, Optional[str]]]:
    """The (k_c, k_w) of ``grid`` x ``grid`` with the least ``score`` (ties: the pair nearest
    1, 1), each axis widened a decade at a time past an edge the best pair sits on, until the
    best is inside or at :data:`K_LIMITS`; with, per k, the limit it stayed at (None: inside)."""
    axes = {"k_c": sorted(grid), "k_w": sorted(grid)}
    scores: dict[tuple[float, float], float] = {}

    def best() -> tuple[float, float]:
        for kc in axes["k_c"]:
            for kw in axes["k_w"]:
                if (kc, kw) not in scores:
                    scores[(kc, kw)] = score(kc, kw)
        ranked = min((scores[(kc, kw)], abs(math.log(kc)) + abs(math.log(kw)), kc, kw) for kc, kw in scores)
        return ranked[2], ranked[3]

    while True:
        chosen = dict(zip(axes, best()))
        grown = False
        for name, k in chosen.items():
            axis = axes[name]
            for low, end in ((True, axis[0]), (False, axis[-1])):
                if k == end and len(axis) > 1:
                    wider = _widened(axis, low)
                    grown |= len(wider) > len(axis)
                    axes[name] = axis = wider
        if not grown:
            break
    edge = {
        name: ("low" if k == axes[name][0] else "high" if k == axes[name][-1] else None) for name, k in chosen.items()
    }
    return chosen["k_c"], chosen["k_w"], edge


def write_calibration(checkpoint: Path, result: Calibration) -> Path:
    """``model.k_c`` and ``model.k_w`` into the checkpoint's ``config.yaml`` (atomically), and the
    report beside it as ``calibration.json``; returns the config file."""
    from efficientfuser.atomic import write_text
    from efficientfuser.checkpoint import resolve_checkpoint
    from efficientfuser.config import load_config

    config_file = resolve_checkpoint(checkpoint)[1]
    cfg = load_config(config_file)
    cfg.model.k_c, cfg.model.k_w = result.k_c, result.k_w
    cfg.save(config_file)
    write_text(config_file.parent / CALIBRATION_FILE, jsonlib.dumps(asdict(result), indent=2))
    return config_file


def format_calibration(result: Calibration) -> str:
    names = {
        "control": "control branch only",
        "trajectory": "trajectory branch only",
        "tcp": "TCP's fixed mix",
        "dynamic_k1": "dynamic, k_c = k_w = 1",
        "dynamic_calibrated": f"dynamic, k_c = {result.k_c:g}, k_w = {result.k_w:g}",
    }
    lines = [
        f"mixing on {result.frames} held-out frames (error: |d throttle| + 5 |d steer| + |d brake|); "
        f"k chosen by {result.objective}"
    ]
    lines += [f"  {names[k]:<34} {v:.4f}" for k, v in result.errors.items()]
    lines.append(
        f"  calibrated Prefer: mean {result.prefer_mean:.2f}; names the closer branch on "
        f"{result.branch_choice:.0%} of the frames"
    )
    return "\n".join(lines)


def refuse_test_data(roots, flag: str, what: str) -> None:
    """The protocol: nothing that chooses reads a test town's drives (their ``episode.json``)."""
    from efficientfuser.data.writer import episodes_of_split

    found = episodes_of_split(roots, "test")
    if found:
        route, town = found[0]
        raise ConfigError(
            f"{flag}: {route} is a drive in the test town {town} ({len(found)} such episodes); "
            f"nothing {what} on test drives: use training or validation drives"
        )


def calibrate_mixing_command(
    *,
    checkpoint: Path,
    data: list[str],
    objective: str = "branch_choice",
    write: bool = True,
    json: bool = False,
    batch_size: int = 64,
    progress: bool = True,
) -> int:
    """Choose eq. 4's k_c and k_w for a trained checkpoint on held-out data (TCP-format roots, not
    trained on) and write them into the checkpoint's config.yaml (--no-write: only report).

    --objective branch_choice (default): the k under which Prefer best predicts which branch's
    command is the closer to the expert's; mix_error: the k whose dynamic mix errs least.

    Prints the action error (TCP's metric: throttle + 5 x steer + brake L1) of the control
    branch alone, the trajectory branch alone, TCP's fixed mix, the dynamic mix at k = 1 and at
    the chosen pair."""
    from efficientfuser.checkpoint import load_checkpoint
    from efficientfuser.data.dataset import DrivingDataset

    if objective not in OBJECTIVES:
        raise ConfigError(f"--objective: one of {', '.join(OBJECTIVES)}, got {objective!r}")
    refuse_test_data(data, "--data", "calibrates")
    model, cfg = load_checkpoint(checkpoint)
    dataset = DrivingDataset(data, cfg, train=False)
    result = calibrate(branch_frames(model, cfg, dataset, batch_size, progress), cfg, objective)
    if write:
        written = write_calibration(checkpoint, result)
    if json:
        print(jsonlib.dumps(asdict(result), indent=2))
    else:
        print(format_calibration(result))
        if write:
            print(f"k_c = {result.k_c:g}, k_w = {result.k_w:g} written to {written}")
    return 0


def calibration_of(checkpoint: Path) -> Optional[dict]:
    """The report ``calibrate-mixing`` left beside a checkpoint's config, if any."""
    from efficientfuser.checkpoint import resolve_checkpoint

    path = resolve_checkpoint(checkpoint)[1].parent / CALIBRATION_FILE
    return safe_json.read_json(path) if path.exists() else None
