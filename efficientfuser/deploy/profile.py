"""Size and compute of every configuration: parameters and MACs, fvcore-style.

fvcore counts one multiply-add as one "flop", which is how the paper (and TCP's 25.8 M /
17.1 G) counts. fvcore skips ``scaled_dot_product_attention`` and ``gru_cell`` unless given a
rule, so both are counted here: attention as its two matmuls (QK^T and AV), the GRU cell as its
two gate matmuls.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Optional

import torch

from efficientfuser.config import Config, load_config, recipe_names
from efficientfuser.model import INPUT_NAMES, build_model, example_inputs

# (params M, GMACs) as the paper's tables give them; None where a table has no number.
PAPER_NUMBERS: dict[str, tuple[Optional[float], Optional[float]]] = {
    "paper": (9.7, 0.51),
    "wider_view": (9.7, 1.46),
    "ablation_no_cross_attention": (9.2, None),
    "ablation_m5_m4": (37.5, None),
    "ablation_depth1": (6.6, 0.39),
    "ablation_depth4": (8.0, 0.44),
    "ablation_depth12": (11.5, 0.59),
    "ablation_no_tokens": (9.7, 0.51),
    "ablation_tcp_mixing": (9.7, 0.51),
}


def _shape(value: Any) -> list[int]:
    from fvcore.nn.jit_handles import get_shape

    return get_shape(value)


def _sdpa_macs(inputs: list[Any], outputs: list[Any]) -> int:
    q, k = _shape(inputs[0]), _shape(inputs[1])  # (..., N, d), (..., M, d)
    batch = 1
    for dim in q[:-2]:
        batch *= dim
    n, d, m = q[-2], q[-1], k[-2]
    return batch * n * m * d * 2  # QK^T and AV


def _gru_cell_macs(inputs: list[Any], outputs: list[Any]) -> int:
    x, h = _shape(inputs[0]), _shape(inputs[1])  # (B, in), (B, hidden)
    return x[0] * 3 * h[1] * (x[1] + h[1])


def count_macs(model: torch.nn.Module, inputs: dict[str, torch.Tensor]) -> int:
    """MACs of one call of the network on ``inputs`` (named as the model's)."""
    return macs_of_call(model, tuple(inputs[k] for k in INPUT_NAMES))


def macs_of_call(model: torch.nn.Module, args: tuple) -> int:
    """MACs of ``model(*args)``: any module, such as the benchmark's reference."""
    from fvcore.nn import FlopCountAnalysis

    analysis = FlopCountAnalysis(model, args)
    analysis.set_op_handle("aten::scaled_dot_product_attention", _sdpa_macs, "aten::gru_cell", _gru_cell_macs)
    analysis.unsupported_ops_warnings(False)
    analysis.uncalled_modules_warnings(False)
    return int(analysis.total())


@dataclass
class ProfileRow:
    config: str
    params_m: float
    gmacs: float
    paper_params_m: Optional[float]
    paper_gmacs: Optional[float]
    cross_attention_params_m: float

    def deviation(self, ours: float, paper: Optional[float]) -> str:
        return "–" if paper is None else f"{(ours - paper) / paper * 100:+.1f}%"


def profile_config(cfg: Config) -> ProfileRow:
    model = build_model(cfg.model, load_pretrained=False).eval()
    params = sum(p.numel() for p in model.parameters())
    cross = sum(p.numel() for p in model.fusions.parameters()) if model.fusions is not None else 0
    with torch.no_grad():
        macs = count_macs(model, example_inputs(cfg.model, batch=1))
    paper_p, paper_g = PAPER_NUMBERS.get(cfg.name, (None, None))
    return ProfileRow(cfg.name, params / 1e6, macs / 1e9, paper_p, paper_g, cross / 1e6)


def profile_command(config: Optional[str] = None, all: bool = False, json: bool = False) -> int:
    """Parameters (M) and GMACs of one configuration (--config) or every paper recipe (--all).

    Beside each: the paper's number and the deviation. --json prints a JSON list of
    {config, params_m, gmacs, paper_params_m, paper_gmacs}.
    """
    names = [n for n in PAPER_NUMBERS if n in recipe_names()] if all or not config else [config]
    rows = [profile_config(load_config(name)) for name in names]
    if json:
        print(
            _json_dumps(
                [
                    {
                        "config": r.config,
                        "params_m": round(r.params_m, 4),
                        "gmacs": round(r.gmacs, 4),
                        "paper_params_m": r.paper_params_m,
                        "paper_gmacs": r.paper_gmacs,
                    }
                    for r in rows
                ]
            )
        )
        return 0
    print(f"{'config':32s} {'params M':>9s} {'paper':>6s} {'dev':>7s}   {'GMACs':>7s} {'paper':>6s} {'dev':>7s}")
    for r in rows:
        pp = "–" if r.paper_params_m is None else f"{r.paper_params_m:.1f}"
        pg = "–" if r.paper_gmacs is None else f"{r.paper_gmacs:.2f}"
        print(
            f"{r.config:32s} {r.params_m:9.3f} {pp:>6s} {r.deviation(r.params_m, r.paper_params_m):>7s}"
            f"   {r.gmacs:7.3f} {pg:>6s} {r.deviation(r.gmacs, r.paper_gmacs):>7s}"
        )
    return 0


def _json_dumps(obj: Any) -> str:
    return json.dumps(obj, indent=2)
