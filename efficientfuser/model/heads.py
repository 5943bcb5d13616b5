"""Heads: measurement encoders, GRU waypoints, Beta control with its future steps (a per-step
MLP, or TCP's control GRU with waypoint-guided attention), and the loss estimator (eq. 4)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from efficientfuser.config import FUTURE_HEADS


def mlp(dim_in: int, hidden: int, dim_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim_in, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, dim_out))


class MeasurementEncoder(nn.Module):
    """Speed (1), target point (2) and command one-hot (6) -> three tokens of width ``dim``."""

    def __init__(self, dim: int):
        super().__init__()
        self.speed = mlp(1, dim, dim)
        self.target = mlp(2, dim, dim)
        self.command = mlp(6, dim, dim)

    def forward(self, speed: torch.Tensor, target_point: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        # (B,1), (B,2), (B,6) -> (B, 3, dim)
        return torch.stack([self.speed(speed), self.target(target_point), self.command(command)], dim=1)


class BetaHead(nn.Module):
    """Beta(alpha, beta) over [acc, steer], as TCP: softplus keeps both positive."""

    def __init__(self, dim: int):
        super().__init__()
        self.alpha = nn.Linear(dim, 2)
        self.beta = nn.Linear(dim, 2)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return F.softplus(self.alpha(x)) + 1e-3, F.softplus(self.beta(x)) + 1e-3


class WaypointGRU(nn.Module):
    """TCP's autoregressive waypoint decoder: GRUCell input = [position(2), target point(2)],
    each step adds a predicted offset to the previous position (ego frame, metres)."""

    def __init__(self, dim: int, hidden: int, steps: int):
        super().__init__()
        self.steps = steps
        self.init = nn.Linear(dim, hidden)
        self.cell = nn.GRUCell(4, hidden)
        self.delta = nn.Linear(hidden, 2)

    def forward(self, token: torch.Tensor, target_point: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.init(token)  # (B, hidden)
        pos = torch.zeros_like(target_point)  # (B, 2), the ego
        points, states = [], []
        for _ in range(self.steps):
            h = self.cell(torch.cat([pos, target_point], dim=1), h)
            pos = pos + self.delta(h)
            points.append(pos)
            states.append(h)
        return torch.stack(points, dim=1), torch.stack(states, dim=1)  # (B,T,2), (B,T,hidden)


class FutureControlMLP(nn.Module):
    """Future control features, one step at a time from X_c and the waypoint GRU's state of that
    step: ``ReLU(Linear([X_c, h_t]))``. Cheap (0.13 M parameters at the paper's widths)."""

    def __init__(self, hidden: int, gru_hidden: int):
        super().__init__()
        self.step = nn.Sequential(nn.Linear(hidden + gru_hidden, hidden), nn.ReLU(inplace=True))

    def forward(
        self,
        x_c: torch.Tensor,
        alpha: torch.Tensor,
        beta: torch.Tensor,
        gru_states: torch.Tensor,
        tokens: torch.Tensor,
        dist: BetaHead,
    ) -> torch.Tensor:
        t = gru_states.shape[1]
        return self.step(torch.cat([x_c[:, None].expand(-1, t, -1), gru_states], dim=-1))  # (B,T,hidden)


class FutureControlGRU(nn.Module):
    """TCP's future control branch, over the decoder's image tokens instead of TCP's ResNet map.

    A GRU cell (hidden ``hidden``, zero start) reads [x, alpha, beta] of the step before; the
    waypoint GRU's state of the same step and the cell's state score the image tokens (an MLP to
    one logit a token, softmax over the tokens); the pooled token and the cell's state give the
    update dx of x (x starts at X_c); each step's Beta comes from the shared Beta head."""

    def __init__(self, hidden: int, gru_hidden: int, token_dim: int, n_tokens: int):
        super().__init__()
        self.cell = nn.GRUCell(hidden + 4, hidden)
        self.attend = nn.Sequential(
            nn.Linear(hidden + gru_hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, n_tokens)
        )
        self.merge = mlp(hidden + token_dim, hidden, hidden)
        self.update = nn.Sequential(
            nn.Linear(hidden, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden), nn.ReLU(inplace=True)
        )

    def forward(
        self,
        x_c: torch.Tensor,
        alpha: torch.Tensor,
        beta: torch.Tensor,
        gru_states: torch.Tensor,
        tokens: torch.Tensor,
        dist: BetaHead,
    ) -> torch.Tensor:
        x, h = x_c, torch.zeros_like(x_c)  # (B, hidden) each
        steps = [x_c.new_zeros(x_c.shape[0], 0, x_c.shape[1])] if gru_states.shape[1] == 0 else []
        for t in range(gru_states.shape[1]):
            h = self.cell(torch.cat([x, alpha, beta], dim=1), h)
            weights = self.attend(torch.cat([h, gru_states[:, t]], dim=1)).softmax(dim=1)  # (B, N)
            pooled = torch.einsum("bn,bnd->bd", weights, tokens)  # (B, token_dim)
            x = x + self.update(self.merge(torch.cat([h, pooled], dim=1)))
            alpha, beta = dist(x)
            steps.append(x[:, None])
        return torch.cat(steps, dim=1)  # (B, T, hidden)


class ControlHead(nn.Module):
    """Control token -> features X_c -> Beta over [acc, steer]; the future steps' features from
    ``future`` (:class:`FutureControlMLP` or :class:`FutureControlGRU`), through the same Beta
    head; a linear map of each step's features to the expert's latent."""

    def __init__(
        self, dim: int, hidden: int, gru_hidden: int, feature_dim: int, future_head: str = "mlp", n_tokens: int = 0
    ):
        super().__init__()
        self.features = nn.Sequential(mlp(dim, hidden, hidden), nn.ReLU(inplace=True))
        self.dist = BetaHead(hidden)
        if future_head == "mlp":
            self.future = FutureControlMLP(hidden, gru_hidden)
        elif future_head == "tcp_gru":
            self.future = FutureControlGRU(hidden, gru_hidden, dim, n_tokens)
        else:
            raise ValueError(f"model.future_head: one of {FUTURE_HEADS}, got {future_head!r}")
        self.future_feature = nn.Linear(hidden, feature_dim)

    def forward(
        self, token: torch.Tensor, gru_states: torch.Tensor, image_tokens: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        x_c = self.features(token)  # (B, hidden)
        alpha, beta = self.dist(x_c)  # (B, 2) each
        fut = self.future(x_c, alpha, beta, gru_states, image_tokens, self.dist)  # (B, T, hidden)
        f_alpha, f_beta = self.dist(fut)  # (B, T, 2) each
        return {
            "x_c": x_c,
            "alpha": alpha,
            "beta": beta,
            "future_alpha": f_alpha,
            "future_beta": f_beta,
            "future_feature": self.future_feature(fut),
        }


class LossEstimator(nn.Module):
    """Paper eq. 4: predict the control and waypoint losses, and from them Prefer, the weight of
    the control branch. Reads its inputs detached, so it does not steer the features."""

    def __init__(self, control_dim: int, gru_hidden: int, k_c: float, k_w: float):
        super().__init__()
        self.control = nn.Linear(control_dim, 1)  # Linear_1(X_c) -> L_c
        self.waypoint = nn.Linear(gru_hidden, 1)  # Linear_2(X_w) -> L_w
        self.k_c, self.k_w = k_c, k_w

    def forward(self, x_c: torch.Tensor, x_w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        l_c = self.control(x_c.detach())  # (B, 1)
        l_w = self.waypoint(x_w.detach())  # (B, 1)
        # 1 - e^(k_c L_c) / (e^(k_c L_c) + e^(k_w L_w)) = sigmoid(k_w L_w - k_c L_c)
        prefer = torch.sigmoid(self.k_w * l_w - self.k_c * l_c)
        return l_c, l_w, prefer
