"""EfficientViT (MSRA) backbones from timm, run one stage at a time so that the two views can
be fused between stages.

timm's ``EfficientVitMsra`` pads its local attention windows, so a rectangular input
(the 768x256 wider view) runs through the same parameters as a square one: the window size
is set by the shorter side, which stays 256, and every attention-bias table keeps the shape
it has at ImageNet's 224, so the ImageNet weights load strictly at 256x256 and at 256x768.

Each block's window attention runs through :class:`WindowAttention`: timm's parameters and
arithmetic, with the windows reassembled by two transposes that onnxruntime runs ~4x faster
than the single six-dimensional one timm's reverse becomes after graph optimisation. Each 1x1
convolution is a :class:`PointwiseConv`: the same parameter, trained on the CPU as a matrix
product over the pixels (mkldnn's 1x1 backward on the 2x2 and 4x4 maps costs twice that).

:meth:`EfficientVitBackbone.prepare_export` rewrites a backbone in place into its export form
(the same outputs to float rounding, fewer graph nodes): every BatchNorm folded into its
convolution (timm's ``ConvNorm.fuse``), each window's attention in the form of
:class:`~efficientfuser.model.group_attention.ExportGroupAttention`, and the input's standard
deviation folded into the first convolution.
"""

from __future__ import annotations

from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from timm.models.efficientvit_msra import ConvNorm, LocalWindowAttention
from torch import nn

from efficientfuser.config import IMAGE_STAGES, IMAGENET_WINDOW
from efficientfuser.model.group_attention import ExportGroupAttention
from efficientfuser.weights import WeightsError, load_strict, read_state_dict

HUB_IDS = {f"efficientvit_m{i}": f"timm/efficientvit_m{i}.r224_in1k" for i in range(6)}
_CLASSIFIER_PREFIX = "head."  # timm's ImageNet classifier, which the backbone leaves out


class PretrainedWeightsError(WeightsError):
    pass


class WindowAttention(nn.Module):
    """timm's ``LocalWindowAttention`` (same ``attn`` module, so the same state-dict keys):
    pad the map to whole windows, attend within each window, crop. Outputs equal timm's."""

    def __init__(self, local: LocalWindowAttention):
        super().__init__()
        self.attn = local.attn  # CascadedGroupAttention on one window

    def prepare_export(self) -> None:
        self.attn = ExportGroupAttention(self.attn)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        ws = self.attn.resolution
        if h == ws and w == ws:
            return self.attn(x)
        pad_b, pad_r = (-h) % ws, (-w) % ws
        nh, nw = (h + pad_b) // ws, (w + pad_r) // ws
        # partition through channels-last, as timm does (already a fast transpose there)
        x = F.pad(x.permute(0, 2, 3, 1), (0, 0, 0, pad_r, 0, pad_b))  # (B, pH, pW, C)
        x = x.reshape(b, nh, ws, nw, ws, c).transpose(2, 3)  # (B, nh, nw, ws, ws, C)
        x = x.reshape(b * nh * nw, ws, ws, c).permute(0, 3, 1, 2)  # (B·nh·nw, C, ws, ws)
        x = self.attn(x)
        # reverse: first lay each window row side by side, then stack the rows
        x = x.reshape(b, nh, nw, c, ws, ws).permute(0, 1, 3, 4, 2, 5)  # (B, nh, C, ws, nw, ws)
        x = x.reshape(b, nh, c, ws, nw * ws).transpose(1, 2)  # (B, C, nh, ws, pW)
        return x.reshape(b, c, nh * ws, nw * ws)[:, :, :h, :w].contiguous()  # (B, C, H, W)


class PointwiseConv(nn.Conv2d):
    """A 1x1 convolution (stride 1, no groups, no padding) that, training on the CPU with a
    channels-last input (unit channel stride, as in a channel slice of one), runs as ``linear``
    over the (B, H, W, C) pixels: the same sums, in another order (outputs and gradients equal
    to float rounding). mkldnn's 1x1 backward costs ~2x the matrix product on the
    2x2 and 4x4 maps of stages 1-2 (32 x 192 x 2 x 2 -> 384: 2.4 against 1.0 ms forward +
    backward, 2 threads): ~7 % of a sim_demo training step. Evaluation and export run the
    convolution itself."""

    @classmethod
    def from_conv(cls, conv: nn.Conv2d) -> PointwiseConv:
        new = cls(
            conv.in_channels,
            conv.out_channels,
            1,
            bias=conv.bias is not None,
            device=conv.weight.device,
            dtype=conv.weight.dtype,
        )
        new.weight, new.bias = conv.weight, conv.bias  # the same Parameters
        # the discarded init drew from the RNG, so a seeded run's later draws depend on it
        return new

    @staticmethod
    def applies(conv: nn.Module) -> bool:
        return (
            type(conv) is nn.Conv2d
            and conv.kernel_size == (1, 1)
            and conv.stride == (1, 1)
            and conv.padding == (0, 0)
            and conv.dilation == (1, 1)
            and conv.groups == 1
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and x.device.type == "cpu" and x.stride(1) == 1):
            return super().forward(x)
        y = F.linear(x.permute(0, 2, 3, 1), self.weight.flatten(1), self.bias)  # (B, H, W, O)
        return y.permute(0, 3, 1, 2)  # (B, O, H, W), channels-last


def _use_pointwise_products(net: nn.Module) -> None:
    for parent in list(net.modules()):
        for name, child in list(parent.named_children()):
            if PointwiseConv.applies(child):
                setattr(parent, name, PointwiseConv.from_conv(child))


def _fold_conv_norms(net: nn.Module) -> None:
    for parent in list(net.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, ConvNorm):
                setattr(parent, name, child.fuse())


def _use_window_attention(net: nn.Module) -> None:
    for block in list(net.modules()):  # a list: the loop replaces modules
        mixer = getattr(block, "mixer", None)
        if mixer is not None and isinstance(mixer.m, LocalWindowAttention):
            mixer.m = WindowAttention(mixer.m)


class EfficientVitBackbone(nn.Module):
    """Patch embedding + the three EfficientViT stages; no pooling, no classifier. ``window``:
    the local attention window of every stage (timm's 7); a stage whose grid is no larger
    attends over the whole grid at once, unpadded."""

    def __init__(self, name: str, img_size: tuple[int, int], window: int = IMAGENET_WINDOW):
        super().__init__()
        net = timm.create_model(
            name, pretrained=False, num_classes=0, img_size=tuple(img_size), window_size=(window,) * IMAGE_STAGES
        )
        _use_window_attention(net)
        _use_pointwise_products(net)
        self.name = name
        self.patch_embed = net.patch_embed  # (B,3,H,W) -> (B,C0,H/16,W/16)
        self.stages = net.stages  # three stages, strides 1, 2, 2
        self.widths = [info["num_chs"] for info in net.feature_info]
        self.img_size = tuple(img_size)
        h, w = self.img_size[0] // 16, self.img_size[1] // 16
        self.grids = []
        for i in range(len(self.stages)):
            if i > 0:
                h, w = (h - 1) // 2 + 1, (w - 1) // 2 + 1
            self.grids.append((h, w))

    def prepare_export(self, input_std: torch.Tensor) -> None:
        """The export form (module docstring), in eval mode; the first convolution then reads
        ``image - mean`` where it read ``(image - mean) / input_std`` (per channel). The mean
        stays a subtraction: the convolution zero-pads the normalised image, so folding the
        mean too would change the border pixels."""
        for block in list(self.modules()):
            if isinstance(block, WindowAttention):
                block.prepare_export()
        _fold_conv_norms(self)
        with torch.no_grad():
            self.patch_embed.conv1.weight.div_(input_std.view(1, -1, 1, 1))

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        return self.patch_embed(x)

    def stage(self, i: int, x: torch.Tensor) -> torch.Tensor:
        return self.stages[i](x)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        x = self.embed(x)
        for i in range(len(self.stages)):
            x = self.stage(i, x)
            feats.append(x)
        return feats

    # -- ImageNet weights -------------------------------------------------------------------
    def load_pretrained(self, source: str) -> None:
        """``source``: "timm-hub" (downloads timm's ImageNet checkpoint) or a local file
        (.safetensors or a torch state dict, read with weights_only=True). Loaded strictly:
        every tensor of the backbone must be in the file with its shape, and the file may hold
        nothing else but timm's classifier (``head.*``)."""
        path = _hub_file(self.name) if source == "timm-hub" else Path(source)
        state = read_state_dict(path, PretrainedWeightsError)
        state = {k: v for k, v in state.items() if not k.startswith(_CLASSIFIER_PREFIX)}
        load_strict(self, state, f"{path} ({self.name})", PretrainedWeightsError)


def _hub_file(name: str) -> Path:
    """Download timm's ImageNet checkpoint (needs network access to the model hub)."""
    from huggingface_hub import hf_hub_download

    try:
        return Path(hf_hub_download(HUB_IDS[name], "model.safetensors"))
    except Exception as exc:
        raise PretrainedWeightsError(
            f"could not fetch {HUB_IDS[name]} from the model hub ({exc.__class__.__name__}); "
            f"download it elsewhere and pass the file path instead of 'timm-hub'"
        ) from exc
