"""Cross attention between the main-view and focus-view feature maps (paper Fig. 2).

After every backbone stage each view's map queries the other's: queries come from one view,
keys and values from the other, and the result is added back (scaled by a learnt gate) before
the next stage. The large stage-0 maps (16x16 at 256 px) pool their keys/values first.

:meth:`CrossAttention.prepare_export` rewrites a module in place into its export form (the
same outputs to float rounding, fewer graph nodes): the query scale folded into ``q``, the
gate into ``proj``, the attention as plain matrix products, and the tokens flattened to
(B * HW, C) so that every linear layer is one Gemm.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from efficientfuser.model.attention import attention_weights, merge_heads


class CrossAttention(nn.Module):
    """Queries from ``x`` (B,Cq,H,W) attend to ``ctx`` (B,Ckv,h,w); returns ``x`` + update."""

    def __init__(self, dim_q: int, dim_kv: int, heads: int, pool: int = 1, gate_init: float = 0.1):
        super().__init__()
        if dim_q % heads:
            raise ValueError(f"cross attention: query width {dim_q} is not divisible by {heads} heads")
        self.heads = heads
        self.pool = pool
        self.norm_q = nn.LayerNorm(dim_q)
        self.norm_kv = nn.LayerNorm(dim_kv)
        self.q = nn.Linear(dim_q, dim_q)
        self.kv = nn.Linear(dim_kv, 2 * dim_q)
        self.proj = nn.Linear(dim_q, dim_q)
        self.gate = nn.Parameter(torch.full((dim_q,), gate_init))
        self.export_form = False

    def prepare_export(self) -> None:
        """Fold the query scale into ``q`` and the gate into ``proj`` (the gate then unused)."""
        scale = torch.tensor((self.q.out_features // self.heads) ** -0.5)
        with torch.no_grad():
            for linear, s in ((self.q, scale), (self.proj, self.gate.detach())):
                linear.weight *= s.view(-1, 1) if s.dim() else s
                linear.bias *= s
        self.export_form = True

    def forward(self, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        if self.pool > 1:
            ctx = F.avg_pool2d(ctx, self.pool, ceil_mode=True)
        if self.export_form:
            return self._export_forward(x, ctx)
        b, c, h, w = x.shape
        q_tok = x.flatten(2).transpose(1, 2)  # (B, HW, Cq)
        kv_tok = ctx.flatten(2).transpose(1, 2)  # (B, hw, Ckv)
        q = self.q(self.norm_q(q_tok))  # (B, HW, Cq)
        k, v = self.kv(self.norm_kv(kv_tok)).chunk(2, dim=-1)  # (B, hw, Cq) each
        q, k, v = (t.unflatten(-1, (self.heads, c // self.heads)).transpose(1, 2) for t in (q, k, v))
        out = F.scaled_dot_product_attention(q, k, v)  # (B, heads, HW, Cq/heads)
        out = self.proj(out.transpose(1, 2).flatten(2))  # (B, HW, Cq)
        out = (out * self.gate).transpose(1, 2).reshape(b, c, h, w)
        return x + out

    def _export_forward(self, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        d = self.q.out_features // self.heads  # an int, not a graph node
        q_tok = x.flatten(2).transpose(1, 2).reshape(b * h * w, c)  # (B*HW, Cq)
        kv_tok = ctx.flatten(2).transpose(1, 2).reshape(-1, ctx.shape[1])  # (B*hw, Ckv)
        q = self.q(self.norm_q(q_tok)).reshape(b, h * w, self.heads, d).transpose(1, 2)  # scaled
        kv = self.kv(self.norm_kv(kv_tok)).reshape(b, -1, 2 * self.heads, d).transpose(1, 2)
        k, v = kv.split(self.heads, dim=1)  # (B, h, hw, d)
        out = self.proj(merge_heads(attention_weights(q, k) @ v).reshape(-1, c))  # (B*HW, Cq), gated
        return x + out.reshape(b, h * w, c).transpose(1, 2).reshape(b, c, h, w)


class BidirectionalFusion(nn.Module):
    """Main <- focus and focus <- main cross attention at one scale."""

    def __init__(self, dim_main: int, dim_focus: int, heads: int, pool: int = 1):
        super().__init__()
        self.main_from_focus = CrossAttention(dim_main, dim_focus, heads, pool)
        self.focus_from_main = CrossAttention(dim_focus, dim_main, heads, pool)

    def prepare_export(self) -> None:
        self.main_from_focus.prepare_export()
        self.focus_from_main.prepare_export()

    def forward(self, main: torch.Tensor, focus: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.main_from_focus(main, focus), self.focus_from_main(focus, main)
