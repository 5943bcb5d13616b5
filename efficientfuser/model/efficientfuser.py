"""EfficientFuser (paper section 2), assembled from the blocks in this package.

    main (B,3,Hm,Wm) --EfficientViT-M1 stage i--+--> cross attention <--+-- stage i EfficientViT-M0-- focus (B,3,Hf,Wf)
                                                (after each of the 3 stages, both directions)
    image tokens --> mean --> speed (TCP's intermediate supervision: before the measurements join)
    tokens = [2 prediction | 3 measurement | focus grid | main grid]   (B, 37, 192) at 256x256
    decoder-only transformer (8 pre-norm layers, no causal mask)
    waypoint token -> GRU -> 4 waypoints (ego frame, m)      control token -> Beta(acc, steer)
    future control steps (per-step MLP, or TCP's control GRU attending over the image tokens)
    loss estimator(GRU state, control features) -> predicted losses -> Prefer (eq. 4)
    value and latent heads of both branches (TCP's auxiliary targets; training only)

Images enter as RGB floats in [0, 1]; ImageNet normalisation happens inside the network, so
the dataset, the agents and the ONNX graph all feed the same thing. ``model.focus_view: false``
drops the focus backbone, the fusion and the focus tokens (the main camera alone); the network
still takes a ``focus`` input, unused, so every variant has the same interface.

:meth:`EfficientFuser.prepare_export` rewrites a network in place into its export form, each
part by its own ``prepare_export`` (the same outputs to float rounding, fewer graph nodes:
``deploy/lean.py``); training and eager inference run the network as built.
"""

from __future__ import annotations

import torch
from torch import nn

from efficientfuser.config import ModelConfig
from efficientfuser.interface import INPUT_NAMES, OUTPUT_NAMES  # noqa: F401 (re-exported)
from efficientfuser.model.backbone import EfficientVitBackbone
from efficientfuser.model.decoder import Decoder
from efficientfuser.model.fusion import BidirectionalFusion
from efficientfuser.model.heads import ControlHead, LossEstimator, MeasurementEncoder, WaypointGRU, mlp

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# parts not taken from an ImageNet backbone (fusion, decoder, heads) start from Gaussian noise
# (the paper's training setup), drawn from a normal truncated at 2 standard deviations
TRUNCATE_AT = 2.0
TRUNCATED_STD = 0.8796  # the standard deviation of N(0, 1) truncated at +-2
FIXED_STD = 0.02  # model.init "normal_0.02"


def _trunc_normal_(t: torch.Tensor, std: float) -> None:
    """``t`` ~ N(0, s^2) truncated at +-2 s, s chosen so that the draws have ``std``."""
    s = std / TRUNCATED_STD
    nn.init.trunc_normal_(t, std=s, a=-TRUNCATE_AT * s, b=TRUNCATE_AT * s)


def init_linear(module: nn.Module, scheme: str) -> None:
    """Every ``nn.Linear`` below ``module`` as ``model.init`` says: "normal", weights and biases
    Gaussian with PyTorch's default variance, 1 / (3 fan_in); "normal_0.02", weights Gaussian with
    std 0.02 and biases 0 (GPT's and ViT's); "uniform" leaves PyTorch's default uniform draws."""
    if scheme == "uniform":
        return
    for m in module.modules():
        if isinstance(m, nn.Linear):
            fan_in_std = (3.0 * m.in_features) ** -0.5
            _trunc_normal_(m.weight, fan_in_std if scheme == "normal" else FIXED_STD)
            if m.bias is not None:
                if scheme == "normal":
                    _trunc_normal_(m.bias, fan_in_std)
                else:
                    nn.init.zeros_(m.bias)


class ImageNormalize(nn.Module):
    """RGB in [0, 1] -> the backbones' ImageNet statistics (no parameters: nothing in the state
    dict). In the export form the division by ``std`` is folded into the backbones' first
    convolutions, and only the mean is subtracted here."""

    def __init__(self, mean: tuple[float, ...], std: tuple[float, ...]):
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, -1, 1, 1), persistent=False)
        self.std_folded = False

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if self.std_folded:
            return image - self.mean
        return (image - self.mean) / self.std


class EfficientFuser(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.main_backbone = EfficientVitBackbone(cfg.main_backbone, cfg.main_size, cfg.attention_window)
        wm = self.main_backbone.widths
        dim = wm[-1]  # d_model = the last-stage width (192)
        self.dim = dim
        self.focus_backbone = self.fusions = None
        self.focus_proj = nn.Identity()
        self.n_focus = 0
        if cfg.focus_view:
            self.focus_backbone = EfficientVitBackbone(cfg.focus_backbone, cfg.focus_size, cfg.attention_window)
            wf = self.focus_backbone.widths
            if cfg.cross_attention:
                self.fusions = nn.ModuleList(
                    BidirectionalFusion(
                        wm[i], wf[i], cfg.cross_attention_heads, pool=cfg.cross_attention_pool0 if i == 0 else 1
                    )
                    for i in range(len(wm))
                )
            if wf[-1] != dim:
                self.focus_proj = nn.Linear(wf[-1], dim)
            self.n_focus = self.focus_backbone.grids[-1][0] * self.focus_backbone.grids[-1][1]
        self.n_main = self.main_backbone.grids[-1][0] * self.main_backbone.grids[-1][1]
        self.n_pred = cfg.num_pred_tokens if cfg.learnable_tokens else 0
        self.n_meas = 3
        n_tokens = self.n_pred + self.n_meas + self.n_focus + self.n_main
        if cfg.learnable_tokens:
            self.pred_tokens = nn.Parameter(torch.randn(1, self.n_pred, dim) * 0.02)  # Gaussian init
        self.measurements = MeasurementEncoder(dim)
        self.pos_embed = nn.Parameter(torch.randn(1, n_tokens, dim) * 0.02)
        self.decoder = Decoder(dim, cfg.decoder_depth, dim // cfg.decoder_head_dim, cfg.mlp_ratio)
        self.waypoints = WaypointGRU(dim, cfg.gru_hidden, cfg.num_waypoints)
        self.control = ControlHead(
            dim, cfg.head_hidden, cfg.gru_hidden, cfg.feature_dim, cfg.future_head, self.n_focus + self.n_main
        )
        self.speed_head = mlp(dim, cfg.head_hidden, 1)
        self.feature_head = nn.Linear(cfg.head_hidden, cfg.feature_dim)
        # TCP's auxiliary heads: each branch's value (Roach's) and the waypoint branch's latent
        self.traj_feature_head = nn.Linear(dim, cfg.feature_dim)
        self.value_heads = nn.ModuleDict({"traj": nn.Linear(dim, 1), "ctrl": nn.Linear(cfg.head_hidden, 1)})
        self.loss_estimator = LossEstimator(cfg.head_hidden, cfg.gru_hidden, cfg.k_c, cfg.k_w)
        for part in self.children():
            if part not in (self.main_backbone, self.focus_backbone):
                init_linear(part, cfg.init)
        self.normalize = ImageNormalize(IMAGENET_MEAN, IMAGENET_STD)

    @property
    def token_groups(self) -> dict[str, tuple[int, int]]:
        """[start, end) of each token group in the decoder sequence (for attention maps)."""
        groups, start = {}, 0
        for name, n in (
            ("prediction", self.n_pred),
            ("measurement", self.n_meas),
            ("focus", self.n_focus),
            ("main", self.n_main),
        ):
            groups[name] = (start, start + n)
            start += n
        return groups

    def prepare_export(self) -> None:
        """Rewrite this network in place, in eval mode, into its export form (for ONNX export
        only: BatchNorm folded, it can no longer be trained): the backbones (BatchNorm folded,
        the ImageNet std folded into their first convolutions, the window attention folded),
        the fusion and the decoder (scales and gates folded, tokens flattened to Gemms), the
        decoder's last block evaluated for the prediction tokens alone when nothing after it
        reads the others (learnable tokens and the per-step MLP future head). Once only: a
        second call changes nothing."""
        if self.normalize.std_folded:
            return
        self.eval()
        for backbone in (self.main_backbone, self.focus_backbone):
            if backbone is not None:
                backbone.prepare_export(self.normalize.std.flatten())
        self.normalize.std_folded = True
        for fusion in self.fusions if self.fusions is not None else ():
            fusion.prepare_export()
        c = self.cfg
        self.decoder.prepare_export(self.n_pred if c.learnable_tokens and c.future_head == "mlp" else None)

    def _check(self, name: str, x: torch.Tensor, shape: tuple) -> None:
        if x.dim() != len(shape) or tuple(x.shape[1:]) != shape[1:]:
            raise ValueError(f"{name}: expected shape (B, {', '.join(map(str, shape[1:]))}), got {tuple(x.shape)}")

    # The image path in pieces, so that a runtime can run the two views' lanes concurrently
    # (deploy/lanes.py): stem -> stage 0; then for each later stage, cross-attend the previous
    # stage's maps and run the stage; the last cross attention happens in ``decode``'s caller.
    def stem(self, view: str, image: torch.Tensor) -> torch.Tensor:
        backbone = self.main_backbone if view == "main" else self.focus_backbone
        return backbone.stage(0, backbone.embed(self.normalize(image)))

    def cross_attend(self, i: int, view: str, own: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        """``own`` (this view's stage-i map) updated by cross attention to ``other``."""
        if self.fusions is None:
            return own
        block = self.fusions[i]
        return block.main_from_focus(own, other) if view == "main" else block.focus_from_main(own, other)

    def stage(self, i: int, view: str, own: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        """Stage i (>= 1) of one view, on its stage i-1 map fused with the other view's."""
        backbone = self.main_backbone if view == "main" else self.focus_backbone
        return backbone.stage(i, self.cross_attend(i - 1, view, own, other))

    def image_stages(self, n: int) -> list[nn.Module]:
        """The image path's first ``n`` stages, in order: both patch embeddings, then per stage
        i < n both views' stage i and the fusion after it (``train.freeze_image_stages``)."""
        stages = len(self.main_backbone.stages)
        if not 0 <= n <= stages:
            raise ValueError(f"the image path has {stages} stages, asked for the first {n}")
        if n == 0:
            return []
        backbones = [self.main_backbone] + ([self.focus_backbone] if self.focus_backbone is not None else [])
        parts = [b.patch_embed for b in backbones]
        for i in range(n):
            parts += [b.stages[i] for b in backbones]
            if self.fusions is not None:
                parts.append(self.fusions[i])
        return parts

    def encode_images(self, main: torch.Tensor, focus: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both backbones, fused after every stage; returns the last-stage token grids
        (B, n_main, dim) and (B, n_focus, dim) (n_focus 0 without a focus view)."""
        if self.focus_backbone is None:
            m = self.stem("main", main)
            for i in range(1, len(self.main_backbone.stages)):
                m = self.main_backbone.stage(i, m)
            return m.flatten(2).transpose(1, 2), m.new_zeros(m.shape[0], 0, self.dim)
        m, f = self.stem("main", main), self.stem("focus", focus)
        for i in range(1, len(self.main_backbone.stages)):
            m, f = self.stage(i, "main", m, f), self.stage(i, "focus", f, m)
        last = len(self.main_backbone.stages) - 1
        m, f = self.cross_attend(last, "main", m, f), self.cross_attend(last, "focus", f, m)
        return m.flatten(2).transpose(1, 2), self.focus_proj(f.flatten(2).transpose(1, 2))

    def forward(
        self,
        main: torch.Tensor,
        focus: torch.Tensor,
        speed: torch.Tensor,
        target_point: torch.Tensor,
        command: torch.Tensor,
        need_attention: bool = False,
    ) -> dict[str, torch.Tensor]:
        c = self.cfg
        b = main.shape[0]
        self._check("main", main, (b, 3, *c.main_size))
        self._check("focus", focus, (b, 3, *c.focus_size))
        self._check("speed", speed, (b, 1))
        self._check("target_point", target_point, (b, 2))
        self._check("command", command, (b, 6))
        main_tok, focus_tok = self.encode_images(main, focus)  # (B,16,192), (B,16,192)
        return self.decode(main_tok, focus_tok, speed, target_point, command, need_attention)

    def decode(
        self,
        main_tok: torch.Tensor,
        focus_tok: torch.Tensor,
        speed: torch.Tensor,
        target_point: torch.Tensor,
        command: torch.Tensor,
        need_attention: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Decoder and heads over the image tokens and the measurements."""
        c = self.cfg
        b = main_tok.shape[0]
        # speed from the image path alone, before the measurement tokens join (TCP): read after
        # the decoder it could copy the speed input
        pred_speed = self.speed_head(torch.cat([focus_tok, main_tok], dim=1).mean(dim=1))  # (B,1)
        meas_tok = self.measurements(speed, target_point, command)  # (B,3,192)
        parts = [meas_tok, focus_tok, main_tok]
        if c.learnable_tokens:
            parts.insert(0, self.pred_tokens.expand(b, -1, -1))  # (B,2,192)
        x = torch.cat(parts, dim=1) + self.pos_embed  # (B,N,192)
        x, maps = self.decoder(x, need_attention)
        if c.learnable_tokens:
            wp_token, ctrl_token = x[:, 0], x[:, 1]
        else:  # ablation: the heads read the mean of the sensor tokens
            wp_token = ctrl_token = x.mean(dim=1)
        image_tokens = x[:, self.n_pred + self.n_meas :]
        waypoints, states = self.waypoints(wp_token, target_point)  # (B,4,2), (B,4,256)
        ctrl = self.control(ctrl_token, states[:, : c.future_steps], image_tokens)
        l_c, l_w, prefer = self.loss_estimator(ctrl["x_c"], states[:, -1])
        out = {
            "waypoints": waypoints,
            "alpha": ctrl["alpha"],
            "beta": ctrl["beta"],
            "future_alpha": ctrl["future_alpha"],
            "future_beta": ctrl["future_beta"],
            "pred_speed": pred_speed,
            "feature": self.feature_head(ctrl["x_c"]),
            "future_feature": ctrl["future_feature"],
            "pred_loss_control": l_c,
            "pred_loss_waypoint": l_w,
            "prefer": prefer,
            # training only (not in OUTPUT_NAMES: an exported graph leaves them out)
            "traj_feature": self.traj_feature_head(wp_token),
            "value_traj": self.value_heads["traj"](wp_token),
            "value_ctrl": self.value_heads["ctrl"](ctrl["x_c"]),
        }
        if need_attention:
            out["attention"] = torch.stack(maps, dim=1)  # (B, layers, heads, N, N)
        return out


def build_model(cfg: ModelConfig, load_pretrained: bool = True) -> EfficientFuser:
    """The network for ``cfg``; ImageNet weights for the backbones when the config names them."""
    model = EfficientFuser(cfg)
    if load_pretrained and cfg.pretrained:
        model.main_backbone.load_pretrained(cfg.pretrained)
        focus_source = cfg.focus_pretrained or (cfg.pretrained if cfg.pretrained == "timm-hub" else None)
        if focus_source and model.focus_backbone is not None:
            model.focus_backbone.load_pretrained(focus_source)
    return model


def example_inputs(cfg: ModelConfig, batch: int = 1, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random inputs of the right shapes (tests, profiling, export)."""
    g = torch.Generator().manual_seed(seed)
    command = torch.zeros(batch, 6)
    command[torch.arange(batch), torch.randint(0, 6, (batch,), generator=g)] = 1.0
    return {
        "main": torch.rand(batch, 3, *cfg.main_size, generator=g),
        "focus": torch.rand(batch, 3, *cfg.focus_size, generator=g),
        "speed": torch.rand(batch, 1, generator=g),
        "target_point": torch.randn(batch, 2, generator=g) * 10,
        "command": command,
    }
