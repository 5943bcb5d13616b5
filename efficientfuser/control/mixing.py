"""From the two branches' outputs to one control: Beta decoding and the two mixing rules.

* :func:`decode_actions` (batched) and :func:`decode_beta_action` (one step): the deterministic
  action of the control branch's Beta distributions over [acc, steer]: TCP's rule (mode when
  both parameters exceed 1, else the edge or mean), the mean (what the control loss trains on
  data without Beta targets), or ``mean_steer``: TCP's rule on acc, the mean on steer
  (``control.beta_decode``).
* :func:`prefer_from_losses`: the paper's eq. 4, the weight on the control branch from the loss
  estimator's predicted losses: ``1 - exp(k_c L_c) / (exp(k_c L_c) + exp(k_w L_w))``.
* :func:`mix_dynamic`: ``Prefer * control branch + (1 - Prefer) * waypoint tracker``.
* :func:`mix_tcp` with :class:`TurningStatus`: TCP's fixed rule. While not turning the waypoint
  branch gets ``1 - alpha``; while turning (more than 10 of the last 20 |steer| above 0.1) the
  control branch does.
* :func:`mix_one`: one branch alone (the ablation's "control" and "trajectory" modes).

The dynamic mix does not read the turning status: Prefer alone sets the weight, turning or not
(the status is still kept and reported, so a drive's diagnostics compare with TCP's rule).

Both mixes end the same way: throttle clipped to [0, max_throttle], steer to [-1, 1], brake to
[0, 1], and a brake above 0.5 zeroes the throttle.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from efficientfuser.config import BETA_DECODES

STEER_HISTORY = 20  # TCP keeps this many |steer| values
TURNING_STEER = 0.1  # a |steer| above this counts as steering
TURNING_COUNT = 10  # more than this many such values: turning
BRAKE_KILLS_THROTTLE = 0.5


@dataclass
class Controls:
    """One control command, CARLA's convention (steer positive to the right)."""

    throttle: float = 0.0
    steer: float = 0.0
    brake: float = 0.0

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.throttle, self.steer, self.brake)

    def as_dict(self) -> dict[str, float]:
        return {"throttle": self.throttle, "steer": self.steer, "brake": self.brake}


# control.beta_decode -> the point rule of [acc, steer]
DECODE_RULES = {"tcp": ("tcp", "tcp"), "mean": ("mean", "mean"), "mean_steer": ("tcp", "mean")}
assert set(DECODE_RULES) == set(BETA_DECODES)


def beta_points(alpha: np.ndarray, beta: np.ndarray, rule: str = "tcp") -> np.ndarray:
    """The point value in [0, 1] of Beta(alpha, beta), elementwise. ``rule="tcp"``: TCP's, the
    mode (a-1)/(a+b-2) when both exceed 1; 0 when only beta does; 1 when only alpha does; the
    mean a/(a+b) otherwise. ``rule="mean"``: the mean a/(a+b) always. TCP's rule suits Beta
    targets (its KL loss shapes the whole distribution); a network trained by the L1 on the
    mean leaves the concentration free, and there TCP's rule jumps to 0 or 1 wherever one
    parameter falls below 1 (full lock where the mean asked for half)."""
    if rule not in ("tcp", "mean"):
        raise ValueError(f"Beta point rule: 'tcp' or 'mean', got {rule!r}")
    a, b = np.asarray(alpha, dtype=np.float64), np.asarray(beta, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        mode = (a - 1) / (a + b - 2)
        mean = a / np.maximum(a + b, 1e-5)
    if rule == "mean":
        return mean
    return np.where((a > 1) & (b > 1), mode, np.where((a <= 1) & (b > 1), 0.0, np.where((b <= 1) & (a > 1), 1.0, mean)))


def decode_actions(alpha, beta, rule: str = "tcp") -> np.ndarray:
    """(..., 2) Beta parameters over [acc, steer] -> (..., 3) [throttle, steer, brake]: each
    value decoded by ``DECODE_RULES[rule]`` (``rule``: control.beta_decode) and mapped to
    [-1, 1] by 2x - 1; acc >= 0 is throttle, a negative acc is brake = |acc|."""
    if rule not in DECODE_RULES:
        raise ValueError(f"Beta decoding: one of {BETA_DECODES}, got {rule!r}")
    a, b = np.asarray(alpha, dtype=np.float64), np.asarray(beta, dtype=np.float64)
    acc_rule, steer_rule = DECODE_RULES[rule]
    acc = beta_points(a[..., 0], b[..., 0], acc_rule) * 2 - 1
    steer = beta_points(a[..., 1], b[..., 1], steer_rule) * 2 - 1
    return np.stack([np.clip(acc, 0, 1), np.clip(steer, -1, 1), np.clip(-acc, 0, 1)], axis=-1)


def decode_beta_action(alpha: Sequence[float], beta: Sequence[float], rule: str = "tcp") -> Controls:
    """Controls of the control branch from one pair of Beta parameters (:func:`decode_actions`)."""
    alpha, beta = np.asarray(alpha, dtype=np.float64).reshape(-1), np.asarray(beta, dtype=np.float64).reshape(-1)
    if alpha.shape != (2,) or beta.shape != (2,):
        raise ValueError(f"alpha and beta must hold 2 values [acc, steer], got {alpha.shape}, {beta.shape}")
    return Controls(*(float(v) for v in decode_actions(alpha, beta, rule)))


def prefer_batch(loss_control, loss_waypoint, k_c: float = 1.0, k_w: float = 1.0) -> np.ndarray:
    """Eq. 4 elementwise: the weight of the control branch, ``1 - softmax(k_c L_c, k_w L_w)[0]``,
    computed stably as ``sigmoid(k_w L_w - k_c L_c)``: a smaller predicted control loss favours
    the control branch."""
    z = k_w * np.asarray(loss_waypoint, dtype=np.float64) - k_c * np.asarray(loss_control, dtype=np.float64)
    e = np.exp(-np.abs(z))
    return np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))


def prefer_from_losses(loss_control: float, loss_waypoint: float, k_c: float = 1.0, k_w: float = 1.0) -> float:
    """One step's Prefer (:func:`prefer_batch`)."""
    return float(prefer_batch(float(loss_control), float(loss_waypoint), k_c, k_w))


def finalize_batch(controls: np.ndarray, max_throttle: float) -> np.ndarray:
    """(..., 3) [throttle, steer, brake] clipped to range; a brake above 0.5 zeroes the
    throttle (TCP)."""
    c = np.asarray(controls, dtype=np.float64)
    throttle = np.clip(c[..., 0], 0.0, max_throttle)
    brake = np.clip(c[..., 2], 0.0, 1.0)
    throttle = np.where(brake > BRAKE_KILLS_THROTTLE, 0.0, throttle)
    return np.stack([throttle, np.clip(c[..., 1], -1.0, 1.0), brake], axis=-1)


def clean_trajectory_batch(traj: np.ndarray) -> np.ndarray:
    """TCP's tidying of the tracker's (..., 3) output before mixing: a brake below 0.05 is
    dropped, and so is any brake smaller than the throttle."""
    t = np.array(traj, dtype=np.float64)
    t[..., 2] = np.where((t[..., 2] < 0.05) | (t[..., 0] > t[..., 2]), 0.0, t[..., 2])
    return t


def blend_batch(ctrl: np.ndarray, traj: np.ndarray, w_ctrl, max_throttle: float) -> np.ndarray:
    """``w_ctrl * ctrl + (1 - w_ctrl) * traj`` over (..., 3) controls (``w_ctrl`` broadcast over
    the leading axes), then :func:`finalize_batch`. ``traj`` is used as given (tidy it first)."""
    w = np.clip(np.asarray(w_ctrl, dtype=np.float64), 0.0, 1.0)[..., None]
    return finalize_batch(w * np.asarray(ctrl, np.float64) + (1 - w) * np.asarray(traj, np.float64), max_throttle)


def _controls(row: np.ndarray) -> Controls:
    return Controls(*(float(v) for v in row))


def finalize(throttle: float, steer: float, brake: float, max_throttle: float) -> Controls:
    """One command through :func:`finalize_batch`."""
    return _controls(finalize_batch(np.array([throttle, steer, brake]), max_throttle))


def clean_trajectory_controls(traj: Controls) -> Controls:
    """One command through :func:`clean_trajectory_batch`."""
    return _controls(clean_trajectory_batch(np.array(traj.as_tuple())))


def blend(ctrl: Controls, traj: Controls, w_ctrl: float, max_throttle: float) -> Controls:
    """One pair of commands through :func:`blend_batch`."""
    return _controls(blend_batch(np.array(ctrl.as_tuple()), np.array(traj.as_tuple()), w_ctrl, max_throttle))


def mix_dynamic(ctrl: Controls, traj: Controls, prefer: float, max_throttle: float) -> tuple[Controls, dict]:
    """The paper's dynamic mix; the branch with weight >= 0.5 is reported as the winner."""
    prefer = float(np.clip(prefer, 0.0, 1.0))
    out = blend(ctrl, clean_trajectory_controls(traj), prefer, max_throttle)
    return out, {"control_weight": prefer, "branch": "ctrl" if prefer >= 0.5 else "traj"}


def mix_one(ctrl: Controls, traj: Controls, branch: str, max_throttle: float) -> tuple[Controls, dict]:
    """One branch's controls alone (``branch``: "control" or "trajectory"), tidied and clipped as
    in the mixes."""
    if branch not in ("control", "trajectory"):
        raise ValueError(f"branch: 'control' or 'trajectory', got {branch!r}")
    w_ctrl = 1.0 if branch == "control" else 0.0
    out = blend(ctrl, clean_trajectory_controls(traj), w_ctrl, max_throttle)
    return out, {"control_weight": w_ctrl, "branch": "ctrl" if w_ctrl else "traj"}


class TurningStatus:
    """TCP's turning detector over the last 20 final |steer| values."""

    def __init__(self) -> None:
        self.history: deque[float] = deque(maxlen=STEER_HISTORY)

    def reset(self) -> None:
        self.history.clear()

    @property
    def turning(self) -> bool:
        return sum(1 for s in self.history if s > TURNING_STEER) > TURNING_COUNT

    def update(self, steer: float) -> bool:
        """Record the final steer of this step; return the status for the next step."""
        self.history.append(abs(float(steer)))
        return self.turning


def mix_tcp(ctrl: Controls, traj: Controls, turning: bool, alpha: float, max_throttle: float) -> tuple[Controls, dict]:
    """TCP's fixed rule: not turning, the waypoint branch gets ``1 - alpha`` (branch "traj");
    turning, the control branch does (branch "ctrl")."""
    w_ctrl = 1.0 - alpha if turning else alpha
    out = blend(ctrl, clean_trajectory_controls(traj), w_ctrl, max_throttle)
    return out, {"control_weight": w_ctrl, "branch": "ctrl" if turning else "traj"}
