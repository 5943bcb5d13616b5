"""The network rewritten for export: the same weights and outputs, fewer graph nodes.

At batch 1 the ONNX graph is a long chain of small operators, and onnxruntime pays a fixed cost
per node (dispatch, and a layout reorder around every convolution that meets a reshape).
:func:`lean_copy` returns a copy of a trained network with:

- every BatchNorm folded into its convolution (timm's ``ConvNorm.fuse``);
- the ImageNet standard deviation folded into each backbone's first convolution (the mean
  stays a subtraction: the convolution zero-pads the *normalised* image, so folding the mean
  too would change the border pixels);
- timm's cascaded group attention on the (B, C, N) map: each head's query/key/value
  projection one MatMul, the query scale folded into its depthwise convolution, each head's
  bias table gathered once into a constant (:class:`LeanGroupAttention`); the heads stay one
  after another, since each reads the previous head's output;
- the decoder's and the fusion's attention written as plain matrix products on (B * N, C)
  tokens with the scale folded into the query weights (no ``scaled_dot_product_attention``
  decomposition, one Gemm a linear layer), the fusion gate folded into its output projection;
- the decoder's last block evaluated only for the prediction tokens when nothing downstream
  reads the others (learnable tokens and the per-step MLP future head).

Only export uses it; training and eager inference run the network as built. Outputs equal the
original's to float rounding (tests/test_lean_export.py).
"""
from __future__ import annotations

import copy

import torch
from timm.models.efficientvit_msra import CascadedGroupAttention, ConvNorm
from torch import nn

from efficientfuser.model.decoder import Decoder, DecoderBlock
from efficientfuser.model.efficientfuser import EfficientFuser
from efficientfuser.model.fusion import CrossAttention


class LeanGroupAttention(nn.Module):
    """timm's ``CascadedGroupAttention`` (eval) on one window, on the map flattened to
    (B, C, N): the cascade (head i reads its own channel slice plus head i-1's output) stays,
    everything around it is folded. Each head's query/key/value projection is one MatMul
    instead of a 1x1 convolution, which onnxruntime would wrap in two layout reorders; only
    the 5x5 depthwise convolution on the queries needs the (B, C, h, w) map."""

    def __init__(self, attn: CascadedGroupAttention):
        super().__init__()
        self.heads, self.resolution = attn.num_heads, attn.resolution
        self.key_dim, self.val_dim = attn.key_dim, attn.val_dim
        for i, qkv in enumerate(attn.qkvs):
            conv = qkv.fuse()
            self.register_buffer(f"qkv_w{i}", conv.weight.detach().flatten(1).clone(), persistent=False)  # (O, C)
            self.register_buffer(f"qkv_b{i}", conv.bias.detach()[:, None].clone(), persistent=False)      # (O, 1)
        dws = []
        for dw in attn.dws:                      # q * scale folded into the depthwise conv
            conv = dw.fuse()
            with torch.no_grad():
                conv.weight.mul_(attn.scale)
                conv.bias.mul_(attn.scale)
            dws.append(conv)
        self.dws = nn.ModuleList(dws)
        self.proj = nn.Sequential(nn.ReLU(), attn.proj[1].fuse())
        with torch.no_grad():
            table = attn.attention_biases[:, attn.attention_bias_idxs]           # (heads, N, N)
        for i in range(self.heads):              # one constant a head: no Gather in the graph
            self.register_buffer(f"bias{i}", table[i].clone(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        n, kd, vd = h * w, self.key_dim, self.val_dim
        feats_in = x.reshape(b, c, n).split(c // self.heads, dim=1)             # (B, C/heads, N) each
        outs = []
        feat = feats_in[0]
        for i in range(self.heads):
            if i > 0:
                feat = feat + feats_in[i]
            qkv = getattr(self, f"qkv_w{i}") @ feat + getattr(self, f"qkv_b{i}")  # (B, 2kd + vd, N)
            q, k, v = qkv.split([kd, kd, vd], dim=1)
            q = self.dws[i](q.reshape(b, kd, h, w)).reshape(b, kd, n)           # scaled queries
            att = (q.transpose(1, 2) @ k + getattr(self, f"bias{i}")).softmax(-1)  # (B, N, N)
            feat = v @ att.transpose(1, 2)                                        # (B, vd, N)
            outs.append(feat)
        return self.proj(torch.cat(outs, 1).reshape(b, -1, h, w))


def _fold_conv_norms(module: nn.Module) -> None:
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, ConvNorm):
                setattr(parent, name, child.fuse())


def _lean_group_attention(module: nn.Module) -> None:
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, CascadedGroupAttention):
                setattr(parent, name, LeanGroupAttention(child))


def _fold_std(first: nn.Conv2d, std: torch.Tensor) -> None:
    """``first`` now reads ``image - mean`` instead of ``(image - mean) / std``."""
    with torch.no_grad():
        first.weight.div_(std.view(1, -1, 1, 1))


class SubtractMean(nn.Module):
    def __init__(self, mean: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", mean.clone(), persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return image - self.mean


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Scaled queries (B, h, Nq, d), keys and values (B, h, Nk, d) -> (B, Nq, h * d)."""
    out = (q @ k.transpose(-1, -2)).softmax(-1) @ v                              # (B, h, Nq, d)
    b, h, nq, d = out.shape
    return out.transpose(1, 2).reshape(b, nq, h * d)


def _scaled_rows(linear: nn.Linear, rows: slice, scale: float | torch.Tensor) -> nn.Linear:
    """A copy of ``linear`` whose output ``rows`` are multiplied by ``scale``."""
    out = copy.deepcopy(linear)
    with torch.no_grad():
        s = scale if isinstance(scale, torch.Tensor) else torch.tensor(scale)
        out.weight[rows] *= s.view(-1, 1) if s.dim() else s
        out.bias[rows] *= s
    return out


class LeanDecoderBlock(nn.Module):
    """:class:`DecoderBlock` with the query scale in the qkv weights, on tokens flattened to
    (B * N, C) so that every linear layer is one Gemm (a 3-D MatMul + Add costs onnxruntime two
    reshapes around it). ``keep``: evaluate the block only for the first ``keep`` tokens of
    each sequence (the others still serve as keys and values)."""

    def __init__(self, block: DecoderBlock, keep: int | None = None):
        super().__init__()
        attn = block.attn
        self.heads, self.keep = attn.heads, keep
        self.head_dim = attn.qkv.out_features // 3 // attn.heads
        dim = self.heads * self.head_dim
        self.norm1, self.norm2, self.mlp, self.proj = block.norm1, block.norm2, block.mlp, attn.proj
        self.qkv = _scaled_rows(attn.qkv, slice(0, dim), self.head_dim ** -0.5)

    def forward(self, x: torch.Tensor, batch: int) -> torch.Tensor:
        # x: (B * N, C)
        n, c = x.shape[0] // batch, x.shape[1]
        qkv = self.qkv(self.norm1(x)).reshape(batch, n, 3 * self.heads, self.head_dim).transpose(1, 2)
        q, k, v = qkv.split(self.heads, dim=1)                                   # (B, h, N, d)
        if self.keep is not None:
            x, q = x.reshape(batch, n, c)[:, : self.keep].reshape(-1, c), q[:, :, : self.keep]
        x = x + self.proj(_attend(q, k, v).reshape(-1, c))
        return x + self.mlp(self.norm2(x))


class LeanDecoder(nn.Module):
    """:class:`Decoder` of :class:`LeanDecoderBlock` (same call; no attention maps)."""

    def __init__(self, decoder: Decoder, keep_last: int | None):
        super().__init__()
        last = len(decoder.blocks) - 1
        self.blocks = nn.ModuleList(LeanDecoderBlock(b, keep_last if i == last else None)
                                    for i, b in enumerate(decoder.blocks))
        self.norm = decoder.norm

    def forward(self, x: torch.Tensor, need_weights: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
        if need_weights:
            raise ValueError("the lean decoder returns no attention maps (export only)")
        b, _, c = x.shape
        x = x.reshape(-1, c)                                                      # (B * N, C)
        for block in self.blocks:
            x = block(x, b)
        return self.norm(x).reshape(b, -1, c), []


class LeanCrossAttention(nn.Module):
    """:class:`CrossAttention` with the query scale in ``q`` and the gate in ``proj``."""

    def __init__(self, cross: CrossAttention):
        super().__init__()
        self.heads = cross.heads
        self.pool_layer = nn.AvgPool2d(cross.pool, ceil_mode=True) if cross.pool > 1 else nn.Identity()
        dim = cross.q.out_features
        self.head_dim = dim // cross.heads
        self.norm_q, self.norm_kv, self.kv = cross.norm_q, cross.norm_kv, cross.kv
        self.q = _scaled_rows(cross.q, slice(None), self.head_dim ** -0.5)
        self.proj = _scaled_rows(cross.proj, slice(None), cross.gate.detach())

    def forward(self, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        # tokens flattened to (B * HW, C): each linear layer one Gemm
        b, c, h, w = x.shape
        ctx = self.pool_layer(ctx)
        q_tok = x.flatten(2).transpose(1, 2).reshape(b * h * w, c)               # (B*HW, Cq)
        kv_tok = ctx.flatten(2).transpose(1, 2).reshape(-1, ctx.shape[1])        # (B*hw, Ckv)
        q = self.q(self.norm_q(q_tok)).reshape(b, h * w, self.heads, self.head_dim).transpose(1, 2)
        kv = self.kv(self.norm_kv(kv_tok)).reshape(b, -1, 2 * self.heads, self.head_dim).transpose(1, 2)
        k, v = kv.split(self.heads, dim=1)                                       # (B, h, hw, d)
        out = self.proj(_attend(q, k, v).reshape(-1, c))                         # (B*HW, Cq), gated
        return x + out.reshape(b, h * w, c).transpose(1, 2).reshape(b, c, h, w)


def _prunable_tokens(model: EfficientFuser) -> int | None:
    """How many leading tokens the heads read after the decoder, if that is all they read."""
    c = model.cfg
    return model.n_pred if c.learnable_tokens and c.future_head == "mlp" else None


def lean_copy(model: EfficientFuser) -> EfficientFuser:
    """A copy of ``model`` (eval mode) rewritten for export; ``model`` is left as it is."""
    lean = copy.deepcopy(model).eval()
    std = lean.normalize.std.flatten()
    for backbone in (lean.main_backbone, lean.focus_backbone):
        if backbone is None:
            continue
        _lean_group_attention(backbone)
        _fold_conv_norms(backbone)
        _fold_std(backbone.patch_embed.conv1, std)
    lean.normalize = SubtractMean(lean.normalize.mean)
    if lean.fusions is not None:
        for fusion in lean.fusions:
            fusion.main_from_focus = LeanCrossAttention(fusion.main_from_focus)
            fusion.focus_from_main = LeanCrossAttention(fusion.focus_from_main)
    lean.decoder = LeanDecoder(lean.decoder, _prunable_tokens(lean))
    return lean
