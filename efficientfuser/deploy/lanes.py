"""The two-lane export: the graphs that let the main and the focus backbone run concurrently,
one core each (run by ``deploy/lane_runtime.py``).

A single ONNX graph of EfficientFuser is a long chain of small operators (window attention,
depthwise convolutions) that two threads barely speed up. The two views, however, only meet
at the cross attention after each stage, so each view's stage can run on its own core:

    lane main:   stem(main) ----- stage1(m0 <- f0) ----- stage2(m1 <- f1) --+
    lane focus:  stem(focus) ---- stage1(f0 <- m0) ----- stage2(f1 <- m0) --+-> head(m2, f2, measurements)

Each box is its own graph (single-threaded session); the head graph holds the last fusion,
the decoder and the heads. Outputs equal the single graph's (tested).

The main view's backbone has about twice the focus view's work, so its lane sets the pace.
Its patch embedding (four 3x3 stride-2 convolutions, a quarter of its lane) is therefore
split by rows: the main lane embeds the top half of the image while the focus lane embeds the
bottom half before its own stem. The split is exact without a halo on the top half: at stride
S the last output row of the top half reads input rows up to H/2 - 1. The bottom half starts S
rows early and drops its first output row, the only one that read the zero padding at the cut.
The folder's ``lanes.yaml``, written last, holds the config and says whether the split is used.
It and every graph carry the fingerprints of the weights and the network (deploy/fingerprint.py);
each graph holds its own weights, so the folder can be copied or moved whole.
"""

from __future__ import annotations

from pathlib import Path

import torch
import yaml

from efficientfuser.atomic import atomic_path, write_text
from efficientfuser.config import Config, ConfigError
from efficientfuser.deploy.fingerprint import NETWORK_KEY, WEIGHTS_KEY, graph_metadata
from efficientfuser.deploy.graph_writer import write_graph
from efficientfuser.deploy.lane_runtime import LANES_META, STAGES, VIEWS
from efficientfuser.deploy.lean import lean_copy
from efficientfuser.interface import CONFIG_METADATA_KEY, OUTPUT_NAMES
from efficientfuser.model import EfficientFuser, example_inputs


class _Stem(torch.nn.Module):
    def __init__(self, model: EfficientFuser, view: str):
        super().__init__()
        self.model, self.view = model, view

    def forward(self, image):
        return self.model.stem(self.view, image)


class _EmbedRows(torch.nn.Module):
    """The main view's patch embedding of image rows [first, last), less its first ``drop``
    output rows."""

    def __init__(self, model: EfficientFuser, first: int, last: int, drop: int):
        super().__init__()
        self.model, self.first, self.last, self.drop = model, first, last, drop

    def forward(self, image):
        rows = self.model.normalize(image[:, :, self.first : self.last])
        return self.model.main_backbone.embed(rows)[:, :, self.drop :]


class _MainStage0(torch.nn.Module):
    def __init__(self, model: EfficientFuser):
        super().__init__()
        self.model = model

    def forward(self, embedded):
        return self.model.main_backbone.stage(0, embedded)


def embed_split_rows(model: EfficientFuser) -> int | None:
    """The patch embedding's stride S if the main view's embedding can be split in two exactly
    (every convolution 3x3, stride 2, padding 1, and H a multiple of 2 S), else None."""
    embed = model.main_backbone.patch_embed
    convs = [m for m in embed.modules() if isinstance(m, torch.nn.Conv2d)]
    if not convs or any(c.kernel_size != (3, 3) or c.stride != (2, 2) or c.padding != (1, 1) for c in convs):
        return None
    stride = 2 ** len(convs)
    return stride if model.cfg.main_size[0] % (2 * stride) == 0 else None


class _Stage(torch.nn.Module):
    def __init__(self, model: EfficientFuser, view: str, i: int):
        super().__init__()
        self.model, self.view, self.i = model, view, i

    def forward(self, own, other):
        return self.model.stage(self.i, self.view, own, other)


class _Head(torch.nn.Module):
    def __init__(self, model: EfficientFuser):
        super().__init__()
        self.model = model

    def forward(self, m, f, speed, target_point, command):
        model, last = self.model, STAGES - 1
        m2, f2 = model.cross_attend(last, "main", m, f), model.cross_attend(last, "focus", f, m)
        out = model.decode(
            m2.flatten(2).transpose(1, 2), model.focus_proj(f2.flatten(2).transpose(1, 2)), speed, target_point, command
        )
        return tuple(out[k] for k in OUTPUT_NAMES)


def _export(
    module: torch.nn.Module,
    args: tuple,
    names: list[str],
    out: Path,
    outputs: list[str],
    dynamo: bool,
    metadata: dict[str, str],
) -> None:
    with atomic_path(out) as tmp:
        write_graph(module, args, tmp, names, outputs, dynamo, metadata)


def _stage_maps(model: EfficientFuser, x: dict[str, torch.Tensor]) -> dict[str, list[torch.Tensor]]:
    """Each view's feature map after each stage, on the example inputs ``x`` (each stage graph's
    example inputs)."""
    with torch.no_grad():
        maps = {v: [model.stem(v, x[v])] for v in VIEWS}
        for i in range(1, STAGES):
            m, f = maps["main"][-1], maps["focus"][-1]
            maps["main"].append(model.stage(i, "main", m, f))
            maps["focus"].append(model.stage(i, "focus", f, m))
    return maps


def _export_split_embed(
    model: EfficientFuser, cfg: Config, main: torch.Tensor, stride: int, folder: Path, dynamo: bool, fingerprints: dict
) -> None:
    """The main view's embedding as two graphs of its top and bottom rows (``stride`` rows of
    overlap), and the rest of its stage 0 as a third."""
    half = cfg.model.main_size[0] // 2
    top, bottom = _EmbedRows(model, 0, half, 0), _EmbedRows(model, half - stride, cfg.model.main_size[0], 1)
    _export(top, (main,), ["main"], folder / "main_embed_top.onnx", ["out"], dynamo, fingerprints)
    _export(bottom, (main,), ["main"], folder / "main_embed_bottom.onnx", ["out"], dynamo, fingerprints)
    with torch.no_grad():
        embedded = torch.cat([top(main), bottom(main)], dim=2)
    _export(_MainStage0(model), (embedded,), ["embedded"], folder / "main_0.onnx", ["out"], dynamo, fingerprints)


def export_lanes(model: EfficientFuser, cfg: Config, folder: str | Path, dynamo: bool = True) -> Path:
    """Write the lane graphs into ``folder`` (static batch 1) with ``lanes.yaml`` describing them
    (``dynamo``: as in :func:`efficientfuser.deploy.export.export_onnx`)."""
    if not cfg.model.focus_view:
        raise ConfigError(
            "--lanes: the two-lane runtime runs the two views side by side, and "
            "model.focus_view is false (export one graph with --onnx)"
        )
    folder = Path(folder)
    meta = graph_metadata(model, cfg, folder)  # of the weights as given, before the lean copy
    fingerprints = {k: meta[k] for k in (WEIGHTS_KEY, NETWORK_KEY)}
    folder.mkdir(parents=True, exist_ok=True)
    model = lean_copy(model)
    x = example_inputs(cfg.model, batch=1)
    maps = _stage_maps(model, x)
    stride = embed_split_rows(model)
    if stride is not None:
        _export_split_embed(model, cfg, x["main"], stride, folder, dynamo, fingerprints)
    for v in VIEWS:
        other = "focus" if v == "main" else "main"
        if not (v == "main" and stride is not None):
            _export(_Stem(model, v), (x[v],), [v], folder / f"{v}_0.onnx", ["out"], dynamo, fingerprints)
        for i in range(1, STAGES):
            _export(
                _Stage(model, v, i),
                (maps[v][i - 1], maps[other][i - 1]),
                ["own", "other"],
                folder / f"{v}_{i}.onnx",
                ["out"],
                dynamo,
                fingerprints,
            )
    _export(
        _Head(model),
        (maps["main"][-1], maps["focus"][-1], x["speed"], x["target_point"], x["command"]),
        ["m", "f", "speed", "target_point", "command"],
        folder / "head.onnx",
        list(OUTPUT_NAMES),
        dynamo,
        fingerprints,
    )
    # written last, atomically: a folder without it is not a lanes folder (LaneRuntime says so)
    write_text(
        folder / LANES_META,
        yaml.safe_dump(
            {
                CONFIG_METADATA_KEY: cfg.to_dict(),
                "stages": STAGES,
                "split_main_embed": stride is not None,
                **fingerprints,
            },
            sort_keys=False,
        ),
    )
    return folder


__all__ = ["export_lanes", "embed_split_rows"]
