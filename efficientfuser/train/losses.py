"""One loss function for training and validation, and TCP's validation metric.

Terms (weights in ``train.loss``; docs/method.md gives each one's source):
- waypoint: L1 between predicted and expert waypoints (ego frame, m);
- control: 0.5 KL(Beta_expert || Beta_pred) on acc + 0.5 on steer, as TCP; for samples without
  Beta targets, L1 between the predicted Beta mean (mapped to [-1, 1]) and the expert's
  [acc, steer], or (``action_concentration`` k > 0) the same KL against a Beta of
  concentration k whose mode is the expert's action;
- future_control: the same over the future steps;
- speed: L1 between the speed predicted from the image tokens and the measured speed / speed_scale;
- feature / traj_feature / future_feature: MSE of the control branch's, the waypoint branch's
  and the future steps' latents against the expert's, only where the data has one;
- value: MSE of both branches' value heads against the expert's value, only where it has one;
- loss_estimator: L1 between the predicted and the actual per-sample waypoint and control
  losses (the actual ones detached), which is what Prefer (eq. 4) is computed from.
"""

from __future__ import annotations

import logging

import torch
from torch.distributions import Beta, kl_divergence

from efficientfuser.config import LossConfig
from efficientfuser.control.mixing import decode_actions

log = logging.getLogger(__name__)
_warned_no_feature = False


def _beta_kl(gt_alpha, gt_beta, alpha, beta) -> torch.Tensor:
    """(..., 2) -> (...) : 0.5 KL on acc + 0.5 KL on steer."""
    kl = kl_divergence(Beta(gt_alpha, gt_beta), Beta(alpha, beta))  # (..., 2)
    return 0.5 * kl[..., 0] + 0.5 * kl[..., 1]


def _acc_steer(action) -> torch.Tensor:
    """(..., 3) [throttle, steer, brake] -> (..., 2) [acc, steer] in [-1, 1]."""
    acc = torch.where(action[..., 0] > 0, action[..., 0], -action[..., 2])
    return torch.stack([acc, action[..., 1]], dim=-1)


def _action_l1(action, alpha, beta) -> torch.Tensor:
    """(..., 3) expert [throttle, steer, brake] vs the Beta means -> (...)."""
    pred = 2 * alpha / (alpha + beta) - 1
    return (pred - _acc_steer(action)).abs().mean(dim=-1)


def action_beta_targets(action, concentration: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 3) actions -> Beta (alpha, beta), each (..., 2), with mode at the action (mapped
    to [0, 1]) and alpha + beta = 2 + ``concentration``."""
    mode = ((_acc_steer(action) + 1) / 2).clamp(0.0, 1.0)
    return 1 + concentration * mode, 1 + concentration * (1 - mode)


def _control_loss(action, gt_alpha, gt_beta, has_dist, alpha, beta, concentration: float) -> torch.Tensor:
    """Per sample (and step): KL where Beta targets exist; elsewhere the action L1, or with
    ``concentration`` > 0 the KL against :func:`action_beta_targets`."""
    known = has_dist > 0.5
    if concentration > 0:
        made_alpha, made_beta = action_beta_targets(action, concentration)
        gt_alpha = torch.where(known[..., None], gt_alpha, made_alpha)
        gt_beta = torch.where(known[..., None], gt_beta, made_beta)
        known = torch.ones_like(known)
    kl = _beta_kl(gt_alpha.clamp_min(1e-3), gt_beta.clamp_min(1e-3), alpha, beta)
    return torch.where(known, kl, _action_l1(action, alpha, beta))


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    mask = mask.to(values.dtype)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def compute_losses(
    out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], weights: LossConfig
) -> dict[str, torch.Tensor]:
    """All terms and their weighted sum ``total``; every value is a scalar tensor."""
    global _warned_no_feature
    wp_per = (out["waypoints"] - batch["waypoints"]).abs().mean(dim=(1, 2))  # (B,)
    kappa = weights.action_concentration
    ctrl_per = _control_loss(
        batch["action"],
        batch["action_alpha"],
        batch["action_beta"],
        batch["has_dist"],
        out["alpha"],
        out["beta"],
        kappa,
    )  # (B,)
    steps = out["future_alpha"].shape[1]
    fut = _control_loss(
        batch["future_action"][:, :steps],
        batch["future_alpha"][:, :steps],
        batch["future_beta"][:, :steps],
        batch["future_has_dist"][:, :steps],
        out["future_alpha"],
        out["future_beta"],
        kappa,
    )  # (B, F)
    losses = {
        "waypoint": wp_per.mean(),
        "control": ctrl_per.mean(),
        "future_control": fut.mean() if steps else wp_per.new_zeros(()),
        "speed": (out["pred_speed"] - batch["speed_target"]).abs().mean(),
    }
    has_feature = batch["has_feature"]
    if has_feature.sum() == 0 and not _warned_no_feature:
        log.info("the data has no expert features: the feature losses are zero")
        _warned_no_feature = True
    # masked, not skipped: without features the terms are 0 but the feature heads stay in the
    # graph (DDP wants every parameter to take part in the loss)
    losses["feature"] = _masked_mean(((out["feature"] - batch["feature"]) ** 2).mean(-1), has_feature)
    losses["traj_feature"] = _masked_mean(((out["traj_feature"] - batch["feature"]) ** 2).mean(-1), has_feature)
    f_mask = batch["future_has_feature"][:, :steps]
    losses["future_feature"] = _masked_mean(
        ((out["future_feature"] - batch["future_feature"][:, :steps]) ** 2).mean(-1), f_mask
    )
    value = batch["value"].reshape(-1, 1)
    losses["value"] = _masked_mean(
        ((out["value_traj"] - value) ** 2 + (out["value_ctrl"] - value) ** 2)[:, 0], batch["has_value"]
    )
    est = (out["pred_loss_waypoint"][:, 0] - wp_per.detach()).abs() + (
        out["pred_loss_control"][:, 0] - ctrl_per.detach()
    ).abs()
    losses["loss_estimator"] = est.mean()
    losses["total"] = sum(getattr(weights, k) * v for k, v in losses.items())
    return losses


def decoded_actions(alpha: torch.Tensor, beta: torch.Tensor, rule: str = "tcp") -> torch.Tensor:
    """(B, 2) Beta parameters -> (B, 3) [throttle, steer, brake] as the agent decodes them
    (``rule``: control.beta_decode)."""
    actions = decode_actions(alpha.detach().cpu().numpy(), beta.detach().cpu().numpy(), rule)
    return torch.as_tensor(actions, dtype=alpha.dtype, device=alpha.device)


def tcp_metric(
    out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], rule: str = "tcp"
) -> dict[str, torch.Tensor]:
    """TCP's validation metric: waypoint L1 + throttle L1 + 5 x steer L1 + brake L1, the
    actions decoded by ``rule`` as the agent decodes them."""
    act = decoded_actions(out["alpha"], out["beta"], rule)
    err = (act - batch["action"]).abs().mean(dim=0)  # (3,)
    wp = (out["waypoints"] - batch["waypoints"]).abs().mean()
    return {
        "tcp_metric": wp + err[0] + 5 * err[1] + err[2],
        "throttle_l1": err[0],
        "steer_l1": err[1],
        "brake_l1": err[2],
    }
