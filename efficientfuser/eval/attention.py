"""``efficientfuser attention``: the decoder's attention maps (the paper's Fig. 5).

The decoder runs over one sequence of tokens, in this order (``model.token_groups``)::

    [prediction (waypoint, control) | measurement (3) | focus grid | main grid]

with each image grid the last backbone stage, row-major (``backbone.grids[-1]`` = (h, w)).
For one frame, one layer and one head (both 0-based, as in the paper's "Layer0 Head3"):

* :func:`attention_for` gives the (N, N) softmax matrix; row i is where token i looks, and
  every row sums to 1.
* :func:`image_attention` takes the prediction tokens' rows of it and folds their columns
  over the image tokens back onto the focus and main grids (raw weights, not renormalised, so
  the two grids together hold the share of attention the prediction tokens give the images).
* :func:`render_attention_figure` draws (a) the matrix with the groups split by red lines and
  labelled, and (b) the prediction tokens' image attention upsampled onto both camera views.

Rendering uses matplotlib's Agg canvas directly; the global backend is never touched.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from efficientfuser.atomic import atomic_path
from efficientfuser.errors import UserError
from efficientfuser.model.efficientfuser import INPUT_NAMES

GROUP_NAMES = ("prediction", "measurement", "focus", "main")
PREDICTION_TOKEN_NAMES = ("waypoint token", "control token")
ROW_MODES = ("mean", "each")


class AttentionError(UserError, ValueError):
    """A bad request (flag value, missing input); the CLI prints it without a traceback."""


# ----------------------------------------------------------------------------------- numbers
def decoder_shape(model: Any) -> tuple[int, int]:
    """(layers, heads) of the model's decoder."""
    blocks = model.decoder.blocks
    return len(blocks), int(blocks[0].attn.heads)


def check_layer_head(model: Any, layer: int, head: int) -> None:
    """Raise :class:`AttentionError` naming ``--layer`` / ``--head`` and the valid range."""
    layers, heads = decoder_shape(model)
    for flag, value, n, what in (("--layer", layer, layers, "layers"), ("--head", head, heads, "heads")):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise AttentionError(f"{flag}: must be an integer, got {value!r}")
        if not 0 <= int(value) < n:
            raise AttentionError(
                f"{flag} {value} is out of range: the decoder has {n} {what}, valid {flag} values are 0..{n - 1}"
            )


def _batched(model: Any, inputs: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """One frame's inputs (unbatched as a dataset item, or with a batch of 1) as (1, ...) tensors."""
    missing = [k for k in INPUT_NAMES if k not in inputs]
    if missing:
        raise AttentionError(f"inputs: missing {missing} (need {list(INPUT_NAMES)})")
    device = next(model.parameters()).device
    expected_dims = {"main": 3, "focus": 3, "speed": 1, "target_point": 1, "command": 1}
    out = {}
    for key in INPUT_NAMES:
        value = torch.as_tensor(np.asarray(inputs[key]) if not torch.is_tensor(inputs[key]) else inputs[key])
        value = value.detach().to(device=device, dtype=torch.float32)
        if value.dim() == expected_dims[key]:
            value = value.unsqueeze(0)
        elif value.dim() != expected_dims[key] + 1 or value.shape[0] != 1:
            raise AttentionError(
                f"inputs[{key!r}]: expected one frame, shape (...) of {expected_dims[key]} "
                f"dims or (1, ...), got {tuple(value.shape)}"
            )
        out[key] = value
    return out


@torch.no_grad()
def attention_maps(model: Any, inputs: Mapping[str, Any]) -> np.ndarray:
    """(layers, heads, N, N) float32 softmax attention of every decoder layer for one frame."""
    was_training = model.training
    model.eval()
    try:
        out = model(**_batched(model, inputs), need_attention=True)
    finally:
        model.train(was_training)
    return out["attention"][0].float().cpu().numpy()


def attention_for(model: Any, inputs: Mapping[str, Any], layer: int, head: int) -> np.ndarray:
    """(N, N) attention of decoder ``layer``, ``head`` (0-based) for one frame; rows sum to 1.

    ``inputs`` holds the model's five inputs (``main``, ``focus``, ``speed``, ``target_point``,
    ``command``) as tensors or arrays, unbatched (a dataset item) or with a batch of 1.
    """
    check_layer_head(model, layer, head)
    return attention_maps(model, inputs)[int(layer), int(head)]


def image_grids(model: Any) -> dict[str, tuple[int, int]]:
    """(h, w) of the focus and main token grids."""
    return {"focus": tuple(model.focus_backbone.grids[-1]), "main": tuple(model.main_backbone.grids[-1])}


def image_attention(model: Any, attention: np.ndarray, rows: str | int = "mean") -> dict[str, np.ndarray]:
    """The prediction tokens' attention over the image tokens, folded onto the token grids.

    ``attention`` is an (N, N) matrix from :func:`attention_for`. ``rows``: ``"mean"`` averages
    the prediction tokens' rows and gives ``{"focus": (hf, wf), "main": (hm, wm)}``; ``"each"``
    keeps one map per prediction token, ``(P, h, w)`` (P = 2: waypoint, control); an int picks
    that prediction token's row. The weights are the raw softmax values: summed over both grids
    they are the share of the chosen rows' attention that goes to the images.
    """
    attention = np.asarray(attention)
    groups = model.token_groups
    n = groups["main"][1]
    if attention.shape != (n, n):
        raise AttentionError(f"attention: expected ({n}, {n}) for this model, got {attention.shape}")
    p0, p1 = groups["prediction"]
    if p1 == p0:
        raise AttentionError(
            "this model has no prediction tokens (model.learnable_tokens is false), "
            "so there is no prediction-token attention to show"
        )
    pred = attention[p0:p1]  # (P, N)
    if isinstance(rows, str):
        if rows not in ROW_MODES:
            raise AttentionError(f"--rows: must be one of {list(ROW_MODES)} or a prediction token index, got {rows!r}")
        if rows == "mean":
            pred = pred.mean(axis=0)  # (N,)
    else:
        if not 0 <= int(rows) < p1 - p0:
            raise AttentionError(f"--rows {rows} is out of range: valid prediction token indices are 0..{p1 - p0 - 1}")
        pred = pred[int(rows)]
    out = {}
    for name, (h, w) in image_grids(model).items():
        start, end = groups[name]
        out[name] = np.ascontiguousarray(pred[..., start:end].reshape(*pred.shape[:-1], h, w))
    return out


def upsample(grid: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(h, w) or (P, h, w) token grid -> (H, W) or (P, H, W), bilinear (each token's weight
    sits at its patch centre)."""
    grid = np.asarray(grid, dtype=np.float32)
    x = torch.from_numpy(grid).reshape(-1, 1, *grid.shape[-2:])
    y = torch.nn.functional.interpolate(x, size=tuple(int(s) for s in size), mode="bilinear", align_corners=False)
    return y.reshape(*grid.shape[:-2], *y.shape[-2:]).numpy()


# ----------------------------------------------------------------------------------- figure
def _image_hwc(view: Any) -> np.ndarray:
    """(3, H, W) or (1, 3, H, W) float [0, 1] tensor/array -> (H, W, 3) float array."""
    arr = view.detach().cpu().numpy() if torch.is_tensor(view) else np.asarray(view)
    arr = arr.reshape(arr.shape[-3:]).astype(np.float32)
    return np.clip(arr.transpose(1, 2, 0), 0.0, 1.0)


def _grid_lines(ax: Any, grid_hw: tuple[int, int], image_hw: tuple[int, int]) -> None:
    """Faint lines at the token patch borders, so the heat map's resolution is visible."""
    (h, w), (ih, iw) = grid_hw, image_hw
    for i in range(1, h):
        ax.axhline(i * ih / h - 0.5, color="white", linewidth=0.5, alpha=0.5)
    for j in range(1, w):
        ax.axvline(j * iw / w - 0.5, color="white", linewidth=0.5, alpha=0.5)


def _draw_matrix(ax: Any, fig: Any, attention: np.ndarray, groups: dict, n: int, layer: int, head: int) -> None:
    """(a) the attention matrix, the token groups split by red lines and labelled on both axes."""
    im = ax.imshow(attention, cmap="viridis", vmin=0.0, interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    names = [g for g in GROUP_NAMES if groups[g][1] > groups[g][0]]
    for g in names[1:]:
        edge = groups[g][0] - 0.5
        ax.axhline(edge, color="red", linewidth=1.2)
        ax.axvline(edge, color="red", linewidth=1.2)
    centres = [(groups[g][0] + groups[g][1] - 1) / 2 for g in names]
    ax.set_xticks(centres)
    ax.set_xticklabels(names, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(centres)
    ax.set_yticklabels(names, fontsize=8)
    ax.set_xlim(-0.5, n - 0.5)
    ax.set_ylim(n - 0.5, -0.5)
    ax.set_xlabel("key (attended token)")
    ax.set_ylabel("query token")
    ax.set_title(f"(a) decoder attention, layer {layer} head {head}", fontsize=10)


def _draw_views(
    fig: Any, grid: Any, inputs: Mapping[str, Any], maps: dict[str, np.ndarray], row_labels: list[str]
) -> None:
    """(b) the prediction tokens' attention over the image tokens, upsampled onto both views:
    one row a prediction token (or their mean), one colour scale for every panel, stretched
    over the values shown, so the views compare directly and near-uniform maps of an untrained
    network still show structure."""
    views = {"main": _image_hwc(inputs["main"]), "focus": _image_hwc(inputs["focus"])}
    vmin = float(min(maps["main"].min(), maps["focus"].min()))
    vmax = float(max(maps["main"].max(), maps["focus"].max()))
    if vmax - vmin < 1e-9:
        vmin, vmax = vmin - 1e-3, vmax + 1e-3
    for r in range(maps["main"].shape[0]):
        for c, name in enumerate(("main", "focus")):
            ax = fig.add_subplot(grid[r, 1 + c])
            img = views[name]
            heat = upsample(maps[name][r], img.shape[:2])
            ax.imshow(img)
            hm = ax.imshow(heat, cmap="jet", alpha=0.45, vmin=vmin, vmax=vmax)
            share = float(maps[name][r].sum())
            ax.set_title(f"(b) {name} view: {share:.1%} of attention\n{row_labels[r]}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
            _grid_lines(ax, maps[name].shape[-2:], img.shape[:2])
        fig.colorbar(hm, ax=ax, fraction=0.046, pad=0.04, label="attention weight")


def render_attention_figure(
    model: Any,
    inputs: Mapping[str, Any],
    attention: np.ndarray,
    out_png: str | Path,
    layer: int,
    head: int,
    rows: str = "mean",
    title: Optional[str] = None,
    dpi: int = 110,
) -> Path:
    """Write the PNG: (a) the attention matrix, (b) prediction-token attention on both views."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    groups = model.token_groups
    n = groups["main"][1]
    n_pred = groups["prediction"][1] - groups["prediction"][0]
    maps = image_attention(model, attention, "each" if rows == "each" else "mean") if n_pred else None
    if maps is not None and rows != "each":
        maps = {k: v[None] for k, v in maps.items()}  # (1, h, w) per view
    map_rows = 0 if maps is None else maps["main"].shape[0]
    row_labels = (
        [PREDICTION_TOKEN_NAMES[i] if i < len(PREDICTION_TOKEN_NAMES) else f"prediction {i}" for i in range(map_rows)]
        if rows == "each"
        else ["mean of prediction tokens"]
    )

    fig_rows = max(1, map_rows)
    fig = Figure(figsize=(12.0, max(5.4, 3.0 * fig_rows + 0.6)), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(fig_rows, 3, width_ratios=(1.45, 1.0, 1.0))

    _draw_matrix(fig.add_subplot(grid[:, 0]), fig, attention, groups, n, layer, head)
    if maps is None:
        ax = fig.add_subplot(grid[:, 1:])
        ax.axis("off")
        ax.text(
            0.5,
            0.5,
            "no prediction tokens in this model\n(learnable_tokens: false)",
            ha="center",
            va="center",
            fontsize=10,
        )
    else:
        _draw_views(fig, grid, inputs, maps, row_labels)
    if title:
        fig.suptitle(title, fontsize=10)
    out = Path(out_png)
    with atomic_path(out) as tmp:  # a write cut short leaves no partial image under the name
        fig.savefig(tmp, format="png")
    return out


# ----------------------------------------------------------------------------------- command
def _frame_inputs(
    frame: Path, focus_frame: Optional[Path], speed: float, target_x: float, target_y: float, command: int, cfg: Any
) -> dict[str, np.ndarray]:
    from efficientfuser.data.features import model_inputs
    from efficientfuser.data.images import read_rgb

    front = read_rgb(frame, cfg.data.recorded_hw, field="--frame")
    focus = None if focus_frame is None else read_rgb(focus_frame, None, field="--focus-frame")
    try:
        return model_inputs(front, speed, np.array([target_x, target_y]), command, cfg, focus_rgb=focus)
    except UserError:
        raise
    except ValueError as exc:
        raise AttentionError(str(exc)) from exc


def attention_command(
    checkpoint: Optional[Path] = None,
    data: Optional[Path] = None,
    index: int = 0,
    frame: Optional[Path] = None,
    focus_frame: Optional[Path] = None,
    speed: float = 0.0,
    target_x: float = 10.0,
    target_y: float = 0.0,
    command: int = 4,
    layer: int = 0,
    head: int = 0,
    rows: str = "mean",
    out: Path = Path("attention.png"),
    device: str = "cpu",
) -> int:
    """Draw the decoder's attention for one frame (the paper's Fig. 5).

    The frame is sample --index of the dataset at --data, or --frame, a front camera PNG of
    data.camera_size (with --speed m/s, --target-x/--target-y the target point in the ego frame,
    metres forward/left, and --command a CARLA RoadOption value, default 4 = LANEFOLLOW;
    --focus-frame a second camera for the focus view). --layer and --head are 0-based.
    The PNG at --out shows (a) the attention matrix of that layer and head with the token groups
    (prediction, measurement, focus, main) split by red lines, and (b) the prediction tokens'
    attention over the image tokens on the main and focus views (--rows mean: the average of
    both prediction tokens; each: one row per token).
    """
    from efficientfuser.checkpoint import load_checkpoint

    if checkpoint is None:
        raise AttentionError("--checkpoint is required (a folder with model.safetensors and config.yaml)")
    if (data is None) == (frame is None):
        raise AttentionError("give exactly one of --data PATH (with --index) or --frame IMAGE.png")
    if rows not in ROW_MODES:
        raise AttentionError(f"--rows: must be one of {list(ROW_MODES)}, got {rows!r}")
    model, cfg = load_checkpoint(checkpoint)
    check_layer_head(model, layer, head)
    try:
        model = model.to(torch.device(device))
    except (RuntimeError, AssertionError) as exc:
        raise AttentionError(f"--device {device}: {exc}") from exc
    if data is not None:
        from efficientfuser.data.dataset import DrivingDataset

        dataset = DrivingDataset(data, cfg, train=False)
        try:
            inputs = dataset[index]
            source = dataset.describe(index)
        except IndexError as exc:
            raise AttentionError(f"--index: {exc}") from exc
    else:
        inputs = _frame_inputs(frame, focus_frame, speed, target_x, target_y, command, cfg)
        source = str(frame)
    attention = attention_for(model, inputs, layer, head)
    written = render_attention_figure(
        model, inputs, attention, out, layer, head, rows, title=f"{source}  ({Path(checkpoint).name})"
    )
    if model.token_groups["prediction"][1] > 0:
        maps = image_attention(model, attention, "mean")
        print(
            f"layer {layer} head {head}: prediction tokens give {maps['main'].sum():.1%} of their "
            f"attention to the main view, {maps['focus'].sum():.1%} to the focus view"
        )
    print(f"attention figure written to {written}")
    return 0
