"""The attention arithmetic written as plain matrix products, shared by the decoder's and the
fusion's attention: the decoder's attention maps (Fig. 5), and both modules' export form
(no ``scaled_dot_product_attention`` decomposition in the graph).
"""

from __future__ import annotations

from typing import Optional

import torch


def attention_weights(q: torch.Tensor, k: torch.Tensor, scale: Optional[float] = None) -> torch.Tensor:
    """softmax(q k^T [* scale]) over the keys: queries (B, h, Nq, d), keys (B, h, Nk, d) ->
    (B, h, Nq, Nk). ``scale`` None: the queries come scaled."""
    att = q @ k.transpose(-2, -1)
    if scale is not None:
        att = att * scale
    return att.softmax(dim=-1)


def merge_heads(out: torch.Tensor) -> torch.Tensor:
    """(B, h, N, d) -> (B, N, h * d)."""
    b, h, n, d = out.shape
    return out.transpose(1, 2).reshape(b, n, h * d)
