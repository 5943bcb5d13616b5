"""The two-lane runtime: the main and the focus backbone run concurrently, one core each.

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
"""
from __future__ import annotations

import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch
import yaml

from efficientfuser.atomic import atomic_path, write_text
from efficientfuser.config import Config, ConfigError, config_from_dict
from efficientfuser.interface import CONFIG_METADATA_KEY, INPUT_NAMES, OUTPUT_NAMES
from efficientfuser.model import EfficientFuser, example_inputs

STAGES = 3
VIEWS = ("main", "focus")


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
        rows = self.model.normalize(image[:, :, self.first:self.last])
        return self.model.main_backbone.embed(rows)[:, :, self.drop:]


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
        m2, f2 = model.fuse(last, "main", m, f), model.fuse(last, "focus", f, m)
        out = model.decode(m2.flatten(2).transpose(1, 2), model.focus_proj(f2.flatten(2).transpose(1, 2)),
                           speed, target_point, command)
        return tuple(out[k] for k in OUTPUT_NAMES)


def _export(module: torch.nn.Module, args: tuple, names: list[str], out: Path, outputs: list[str],
            dynamo: bool) -> None:
    with warnings.catch_warnings(), torch.no_grad(), atomic_path(out) as tmp:
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(tmp), input_names=names, output_names=outputs,
                          dynamo=dynamo, optimize=dynamo, verbose=False)


def export_lanes(model: EfficientFuser, cfg: Config, folder: str | Path, dynamo: bool = True) -> Path:
    """Write the lane graphs into ``folder`` (static batch 1) with ``lanes.yaml`` describing them
    (``dynamo``: as in :func:`efficientfuser.deploy.export.export_onnx`)."""
    if not cfg.model.focus_view:
        raise ConfigError("--lanes: the two-lane runtime runs the two views side by side, and "
                         "model.focus_view is false (export one graph with --onnx)")
    from efficientfuser.deploy.lean import lean_copy

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    model = lean_copy(model)
    x = example_inputs(cfg.model, batch=1)
    with torch.no_grad():
        maps = {v: [model.stem(v, x[v])] for v in VIEWS}
        for i in range(1, STAGES):
            m, f = maps["main"][-1], maps["focus"][-1]
            maps["main"].append(model.stage(i, "main", m, f))
            maps["focus"].append(model.stage(i, "focus", f, m))
    stride = embed_split_rows(model)
    if stride is not None:
        half = cfg.model.main_size[0] // 2
        top, bottom = _EmbedRows(model, 0, half, 0), _EmbedRows(model, half - stride, cfg.model.main_size[0], 1)
        _export(top, (x["main"],), ["main"], folder / "main_embed_top.onnx", ["out"], dynamo)
        _export(bottom, (x["main"],), ["main"], folder / "main_embed_bottom.onnx", ["out"], dynamo)
        with torch.no_grad():
            embedded = torch.cat([top(x["main"]), bottom(x["main"])], dim=2)
        _export(_MainStage0(model), (embedded,), ["embedded"], folder / "main_0.onnx", ["out"], dynamo)
    for v in VIEWS:
        other = "focus" if v == "main" else "main"
        if not (v == "main" and stride is not None):
            _export(_Stem(model, v), (x[v],), [v], folder / f"{v}_0.onnx", ["out"], dynamo)
        for i in range(1, STAGES):
            _export(_Stage(model, v, i), (maps[v][i - 1], maps[other][i - 1]), ["own", "other"],
                    folder / f"{v}_{i}.onnx", ["out"], dynamo)
    _export(_Head(model), (maps["main"][-1], maps["focus"][-1], x["speed"], x["target_point"], x["command"]),
            ["m", "f", "speed", "target_point", "command"], folder / "head.onnx", list(OUTPUT_NAMES), dynamo)
    # written last, atomically: a folder without it is not a lanes folder (LaneRuntime says so)
    write_text(folder / "lanes.yaml", yaml.safe_dump({CONFIG_METADATA_KEY: cfg.to_dict(), "stages": STAGES,
                                                      "split_main_embed": stride is not None}, sort_keys=False))
    return folder


class _Handover:
    """The maps the two lanes hand each other within one call. A lane that waits for the
    other's map spins (``time.sleep(0)`` releases the GIL and keeps the core awake) instead of
    sleeping on a lock: waking a halted core costs more than a stage's hand-over on a VM."""

    def __init__(self):
        self.maps: dict[object, np.ndarray] = {}
        self.error: BaseException | None = None

    def put(self, key: object, value: np.ndarray) -> None:
        self.maps[key] = value

    def get(self, key: object) -> np.ndarray:
        while key not in self.maps:
            if self.error is not None:
                raise RuntimeError("the focus lane failed") from self.error
            time.sleep(0)
        return self.maps[key]


class LaneRuntime:
    """Same call as :class:`efficientfuser.deploy.runtime.OnnxModel`, on a lanes folder."""

    def __init__(self, folder: str | Path):
        import onnxruntime as ort

        from efficientfuser.deploy.runtime import session_options

        self.folder = Path(folder)
        meta_file = self.folder / "lanes.yaml"
        if not meta_file.exists():
            raise FileNotFoundError(f"{meta_file}: not a lanes folder (export it with --lanes)")
        meta = yaml.safe_load(meta_file.read_text())
        self.config: Config = config_from_dict(meta[CONFIG_METADATA_KEY])

        def session(name: str):
            return ort.InferenceSession(str(self.folder / name), session_options(threads=1),
                                        providers=["CPUExecutionProvider"])

        self.lanes = {v: [session(f"{v}_{i}.onnx") for i in range(STAGES)] for v in VIEWS}
        self.embed_halves = ((session("main_embed_top.onnx"), session("main_embed_bottom.onnx"))
                             if meta.get("split_main_embed", False) else None)
        self.head = ort.InferenceSession(str(self.folder / "head.onnx"), session_options(spin=True),
                                         providers=["CPUExecutionProvider"])   # both cores
        self.pool = ThreadPoolExecutor(max_workers=1)   # the focus lane; main runs in the caller

    def _focus_lane(self, feeds: dict[str, np.ndarray], hand: "_Handover") -> None:
        """The focus core's part of a call: the bottom half of the main embedding (if split),
        then the focus view's stages, each after the main view's previous one."""
        try:
            if self.embed_halves is not None:
                hand.put("main_bottom", self.embed_halves[1].run(None, {"main": feeds["main"]})[0])
            lf = self.lanes["focus"]
            f = lf[0].run(None, {"focus": feeds["focus"]})[0]
            hand.put(("focus", 0), f)
            for i in range(1, STAGES):
                f = lf[i].run(None, {"own": f, "other": hand.get(("main", i - 1))})[0]
                hand.put(("focus", i), f)
        except BaseException as exc:                    # the main lane must not wait for ever
            hand.error = exc
            raise

    def __call__(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        feeds = {k: np.asarray(inputs[k], dtype=np.float32) for k in INPUT_NAMES}
        if feeds["main"].shape[0] != 1:
            raise ValueError(f"main: the lane runtime takes batch 1, got shape {feeds['main'].shape}")
        hand = _Handover()
        job = self.pool.submit(self._focus_lane, feeds, hand)
        lm = self.lanes["main"]
        if self.embed_halves is None:
            m = lm[0].run(None, {"main": feeds["main"]})[0]
        else:
            m_top = self.embed_halves[0].run(None, {"main": feeds["main"]})[0]
            m = lm[0].run(None, {"embedded": np.concatenate([m_top, hand.get("main_bottom")], axis=2)})[0]
        hand.put(("main", 0), m)
        for i in range(1, STAGES):
            m = lm[i].run(None, {"own": m, "other": hand.get(("focus", i - 1))})[0]
            hand.put(("main", i), m)
        f = hand.get(("focus", STAGES - 1))
        job.result()
        outs = self.head.run(None, {"m": m, "f": f, "speed": feeds["speed"],
                                    "target_point": feeds["target_point"], "command": feeds["command"]})
        return dict(zip(OUTPUT_NAMES, outs))


__all__ = ["export_lanes", "LaneRuntime"]
