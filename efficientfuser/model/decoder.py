"""The decoder-only transformer over [prediction | measurement | focus | main] tokens.

GPT-style pre-norm blocks. There is no causal mask: the prediction tokens come first in the
sequence and must see every sensor token (paper Fig. 3 and 5 show them attending to all).

:meth:`Decoder.prepare_export` rewrites the decoder in place into its export form (the same
outputs to float rounding, fewer graph nodes): the query scale folded into the q/k/v weights,
the attention as plain matrix products, the tokens flattened to (B * N, C) from the first block
to the last so that every linear layer is one Gemm (a 3-D MatMul + Add costs onnxruntime two
reshapes around it), and, when the caller reads only the first ``keep_last`` tokens, the last
block evaluated for those alone (the others still serve as its keys and values).
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import nn

from efficientfuser.model.attention import attention_weights, merge_heads


class SelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.export_form = False

    def prepare_export(self) -> None:
        """Fold the query scale into ``qkv``'s query rows; tokens then come as (B * N, C)."""
        dim = self.proj.out_features
        scale = torch.tensor((dim // self.heads) ** -0.5)
        with torch.no_grad():
            self.qkv.weight[:dim] *= scale
            self.qkv.bias[:dim] *= scale
        self.export_form = True

    def forward(
        self, x: torch.Tensor, need_weights: bool = False, batch: Optional[int] = None, keep: Optional[int] = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.export_form:
            return self._export_forward(x, batch, keep), None
        b, n, c = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)  # (B,h,N,d)
        if need_weights:
            att = attention_weights(q, k, (c // self.heads) ** -0.5)  # (B,h,N,N)
            out = att @ v
        else:
            att = None
            out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(merge_heads(out)), att

    def _export_forward(self, x: torch.Tensor, batch: int, keep: Optional[int]) -> torch.Tensor:
        """``x`` (B * N, C) -> (B * keep, C), or (B * N, C) when ``keep`` is None."""
        n, c = x.shape[0] // batch, x.shape[1]
        head_dim = self.proj.out_features // self.heads  # an int, not a graph node
        qkv = self.qkv(x).reshape(batch, n, 3 * self.heads, head_dim).transpose(1, 2)
        q, k, v = qkv.split(self.heads, dim=1)  # (B, h, N, d)
        if keep is not None:
            q = q[:, :, :keep]
        return self.proj(merge_heads(attention_weights(q, k) @ v).reshape(-1, c))


class DecoderBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SelfAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(
        self, x: torch.Tensor, need_weights: bool = False, batch: Optional[int] = None, keep: Optional[int] = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``x`` (B, N, C); in the export form (B * N, C) of ``batch`` sequences, of which the
        first ``keep`` tokens each come out (all when None)."""
        y, att = self.attn(self.norm1(x), need_weights, batch, keep)
        if keep is not None:
            c = self.norm1.normalized_shape[0]  # an int, not a graph node
            x = x.reshape(batch, -1, c)[:, :keep].reshape(-1, c)
        x = x + y
        x = x + self.mlp(self.norm2(x))
        return x, att


class Decoder(nn.Module):
    def __init__(self, dim: int, depth: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.blocks = nn.ModuleList(DecoderBlock(dim, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.export_form = False
        self.keep_last: Optional[int] = None

    def prepare_export(self, keep_last: Optional[int]) -> None:
        """The export form (module docstring); ``keep_last``: how many leading tokens the caller
        reads (None: all)."""
        for block in self.blocks:
            block.attn.prepare_export()
        self.export_form, self.keep_last = True, keep_last

    def forward(self, x: torch.Tensor, need_weights: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if self.export_form:
            return self._export_forward(x, need_weights), []
        maps = []
        for block in self.blocks:
            x, att = block(x, need_weights)
            if att is not None:
                maps.append(att)
        return self.norm(x), maps

    def _export_forward(self, x: torch.Tensor, need_weights: bool) -> torch.Tensor:
        if need_weights:
            raise ValueError("the decoder's export form returns no attention maps")
        b, _, c = x.shape
        x = x.reshape(-1, c)  # (B * N, C)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            x, _ = block(x, batch=b, keep=self.keep_last if i == last else None)
        return self.norm(x).reshape(b, -1, c)
