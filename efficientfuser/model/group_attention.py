"""timm's cascaded group attention (``CascadedGroupAttention``, in eval mode) in its export
form: the same outputs to float rounding, fewer graph nodes. :class:`WindowAttention
<efficientfuser.model.backbone.WindowAttention>` swaps it in for timm's module when the
backbone is prepared for export; training and eager inference run timm's module itself.
"""

from __future__ import annotations

import torch
from timm.models.efficientvit_msra import CascadedGroupAttention
from torch import nn


class ExportGroupAttention(nn.Module):
    """timm's attention on one window, on the map flattened to (B, C, N): the cascade (head i
    reads its own channel slice plus head i-1's output) stays, everything around it is folded.
    Each head's query/key/value projection is one MatMul instead of a 1x1 convolution, which
    onnxruntime would wrap in two layout reorders; the query scale is folded into the 5x5
    depthwise convolution on the queries (the one part that needs the (B, C, h, w) map); each
    head's bias table is gathered once into a constant (no Gather in the graph)."""

    def __init__(self, attn: CascadedGroupAttention):
        super().__init__()
        self.heads, self.resolution = attn.num_heads, attn.resolution
        self.key_dim, self.val_dim = attn.key_dim, attn.val_dim
        for i, qkv in enumerate(attn.qkvs):
            conv = qkv.fuse()
            self.register_buffer(f"qkv_w{i}", conv.weight.detach().flatten(1).clone(), persistent=False)  # (O, C)
            self.register_buffer(f"qkv_b{i}", conv.bias.detach()[:, None].clone(), persistent=False)  # (O, 1)
        dws = []
        for dw in attn.dws:  # q * scale folded into the depthwise conv
            conv = dw.fuse()
            with torch.no_grad():
                conv.weight.mul_(attn.scale)
                conv.bias.mul_(attn.scale)
            dws.append(conv)
        self.dws = nn.ModuleList(dws)
        self.proj = nn.Sequential(nn.ReLU(), attn.proj[1].fuse())
        with torch.no_grad():
            table = attn.attention_biases[:, attn.attention_bias_idxs]  # (heads, N, N)
        for i in range(self.heads):
            self.register_buffer(f"bias{i}", table[i].clone(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        n, kd, vd = h * w, self.key_dim, self.val_dim
        feats_in = x.reshape(b, c, n).split(c // self.heads, dim=1)  # (B, C/heads, N) each
        outs = []
        feat = feats_in[0]
        for i in range(self.heads):
            if i > 0:
                feat = feat + feats_in[i]
            qkv = getattr(self, f"qkv_w{i}") @ feat + getattr(self, f"qkv_b{i}")  # (B, 2kd + vd, N)
            q, k, v = qkv.split([kd, kd, vd], dim=1)
            q = self.dws[i](q.reshape(b, kd, h, w)).reshape(b, kd, n)  # scaled queries
            att = (q.transpose(1, 2) @ k + getattr(self, f"bias{i}")).softmax(-1)  # (B, N, N)
            feat = v @ att.transpose(1, 2)  # (B, vd, N)
            outs.append(feat)
        return self.proj(torch.cat(outs, 1).reshape(b, -1, h, w))
