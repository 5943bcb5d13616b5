"""``efficientfuser ablate``: the paper's ablations (its Tables 2-4) in closed loop.

Each variant of the network is trained the way ``efficientfuser demo`` trains its model (the
same expert drives, collected once and shared; its own rounds of takeovers and fine-tuning;
its mixing calibrated on the same drives in the validation town), on several seeds, and driven
on the recipe's ``demo.suite`` (``test-short``; records from before the towns were driven on
``sim-short``). On one trained model (the first seed of ``--mixing-variant``) the mixing modes
are driven too: the same weights, only ``control.mixing`` and eq. 4's k changed.

Layout: ``--out`` holds the heavy part (data, checkpoints: ``data/``, ``heldout/``,
``runs/<variant>/seed<k>/``, ``mixing/<mode>/``); ``--results`` the small one, which is what a
sweep resumes from: ``runs/<variant>_seed<k>.json`` and ``mixing/<mode>.json`` (one record a
finished drive, written atomically), and the tables ``ablation.md``, ``ablation.json`` and
``ablation.png``. Interrupted, the same command goes on with what has no record.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Optional

from efficientfuser.ablate_runs import (
    DEFAULT_VARIANTS,
    MIXING_MODES,
    VARIANTS,
    MixingMode,
    Sweep,
    Variant,
    mixing_checkpoint,
    run_mixing,
    run_variant,
    spread_runs,
)
from efficientfuser.atomic import atomic_path, write_text
from efficientfuser.config import Config, ConfigError, load_config
from efficientfuser.run_lock import folder_lock
from efficientfuser.sweep_records import RUN_NAME, bad_record, check_record, read_record

__all__ = [
    "DEFAULT_VARIANTS",
    "MIXING_MODES",
    "VARIANTS",
    "MixingMode",
    "Sweep",
    "Variant",
    "ablate_command",
    "mixing_checkpoint",
    "read_record",
]


def mean_and_stderr(values: list[float]) -> tuple[float, Optional[float]]:
    """Mean and its standard error across seeds (None with one seed)."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, None
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n)


def variant_rows(records: list[dict]) -> list[dict]:
    """One row a variant: DS mean ± standard error across seeds, and the means of the rest."""
    rows = []
    for name in dict.fromkeys(r["variant"] for r in records):
        runs = [r for r in records if r["variant"] == name]
        ds, se = mean_and_stderr([r["driving_score"] for r in runs])
        row = {
            "variant": name,
            "what": VARIANTS[name].what,
            "seeds": sorted(r["seed"] for r in runs),
            "driving_score": ds,
            "driving_score_se": se,
            "seed_scores": [r["driving_score"] for r in sorted(runs, key=lambda r: r["seed"])],
        }
        for key in ("route_completion", "infraction_penalty", "collisions_vehicle_per_km", "red_light_per_km"):
            row[key] = mean_and_stderr([r[key] for r in runs])[0]
        row.update(params_m=runs[0]["params_m"], gmacs=runs[0]["gmacs"], wall_s=sum(r["wall_s"] for r in runs))
        rows.append(row)
    return rows


def markdown_tables(rows: list[dict], mixing: dict[str, dict], meta: dict) -> str:
    def se(v: Optional[float]) -> str:
        return "" if v is None else f" ± {v:.1f}"

    lines = [
        f"Machine: {meta['machine']}. Recipe `{meta['recipe']}`, {meta.get('suite', 'sim-short')} "
        f"x {meta['repetitions']} "
        f"repetitions a run; DS ± its standard error across seeds.",
        "",
        "| variant | seeds | DS | per seed | RC | penalty | collisions / km | red lights / km | "
        "params M | GMACs | wall |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['variant']} ({r['what']}) | {len(r['seeds'])} | {r['driving_score']:.1f}"
            f"{se(r['driving_score_se'])} | {' / '.join(f'{s:.1f}' for s in r['seed_scores'])} | "
            f"{r['route_completion']:.1f} | {r['infraction_penalty']:.3f} | "
            f"{r['collisions_vehicle_per_km']:.2f} | {r['red_light_per_km']:.2f} | {r['params_m']:.2f} | "
            f"{r['gmacs']:.3f} | {r['wall_s'] / 60:.0f} min |"
        )
    if mixing:
        lines += [
            "",
            f"Mixing modes, one model ({next(iter(mixing.values()))['variant']}, seed 0); DS ± its "
            "standard error over the routes driven:",
            "",
            "| mode | DS | RC | penalty | collisions / km | red lights / km |",
            "|---|---|---|---|---|---|",
        ]
        for mode, m in mixing.items():
            lines.append(
                f"| {mode} ({m['what']}) | {m['driving_score']:.1f}{se(m['driving_score_stderr'])} | "
                f"{m['route_completion']:.1f} | {m['infraction_penalty']:.3f} | "
                f"{m['collisions_vehicle_per_km']:.2f} | {m['red_light_per_km']:.2f} |"
            )
    return "\n".join(lines) + "\n"


def plot_rows(rows: list[dict], mixing: dict[str, dict], out_png: Path, suite: str = "sim-short") -> Path:
    """DS per variant (bar: mean, whisker: standard error, dots: seeds) and per mixing mode."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10.0, 3.8), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 2, 1)
    for i, r in enumerate(rows):
        ax.bar(i, r["driving_score"], yerr=r["driving_score_se"] or 0.0, color="#4c72b0", capsize=4)
        ax.plot([i] * len(r["seed_scores"]), r["seed_scores"], "o", color="#dd8452", markersize=4)
    ax.set_xticks(range(len(rows)))
    ax.set_xticklabels([r["variant"] for r in rows], fontsize=8, rotation=15)
    ax.set_ylabel(f"driving score ({suite})")
    ax.set_title("variants: mean ± s.e. across seeds", fontsize=9)
    bx = fig.add_subplot(1, 2, 2)
    modes = list(mixing)
    bx.bar(
        range(len(modes)),
        [mixing[m]["driving_score"] for m in modes],
        yerr=[mixing[m]["driving_score_stderr"] or 0.0 for m in modes],
        color="#55a868",
        capsize=4,
    )
    bx.set_xticks(range(len(modes)))
    bx.set_xticklabels(modes, fontsize=8, rotation=15)
    bx.set_title("mixing modes, one model: ± s.e. over routes", fontsize=9)
    for a in (ax, bx):
        a.set_ylim(0, 100)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png")
    return out_png


def finished_records(sweep: Sweep) -> list[dict]:
    """Every run record in ``--results``, by variant (in VARIANTS' order) and seed: the tables hold
    all that was driven, whichever variants and seeds this call was given. A file whose name is
    not ``<variant>_seed<k>.json`` is left out with a warning; a record that is not what its name
    says, or that holds another record's checkpoint (a copy), is refused."""
    records, checkpoints = [], {}
    for path in sweep.run_records():
        name = RUN_NAME.fullmatch(path.stem)
        if name is None:
            print(f"warning: {path}: not named <variant>_seed<k>.json; left out of the tables", file=sys.stderr)
            continue
        record = check_record(path, read_record(path), (name["variant"], int(name["seed"])), VARIANTS)
        if (first := checkpoints.setdefault(record["checkpoint"], path)) != path:
            raise bad_record(path, f"checkpoint {record['checkpoint']!r} is also {first.name}'s (a copied record?)")
        records.append(record)
    order = list(VARIANTS)
    return sorted(records, key=lambda r: (order.index(r["variant"]), r["seed"]))


def finished_mixing(sweep: Sweep) -> dict[str, dict]:
    """Every mixing-mode record in ``--results``, in MIXING_MODES' order; all drive one model."""
    records = {}
    for mode in MIXING_MODES:
        path = sweep.mixing_record(mode)
        if (done := read_record(path)) is None:
            continue
        records[mode] = check_record(path, done, mode, VARIANTS)
        first = next(iter(records.values()))
        if done["variant"] != first["variant"]:
            raise bad_record(path, f"variant {done['variant']!r} is not the {first['variant']!r} of the other modes")
    return records


def write_tables(sweep: Sweep) -> None:
    records = finished_records(sweep)
    rows, mixing = variant_rows(records), finished_mixing(sweep)
    # the machines that trained the runs (one seed draws another network on each kind of CPU)
    machines = "; ".join(dict.fromkeys(r.get("machine", "not recorded") for r in records))
    meta = {
        "machine": machines,
        "recipe": sweep.recipe,
        "overrides": sweep.overrides,
        "repetitions": sweep.repetitions,
        "suite": sweep.config(next(iter(VARIANTS)), 0).demo.suite,
    }
    write_text(
        sweep.results / "ablation.json", json.dumps({"meta": meta, "variants": rows, "mixing": mixing}, indent=2)
    )
    write_text(sweep.results / "ablation.md", markdown_tables(rows, mixing, meta))
    plot_rows(rows, mixing, sweep.results / "ablation.png", meta["suite"])


def ablate_command(
    recipe: str = "sim_demo",
    variants: Optional[list[str]] = None,
    seeds: int = 3,
    out: Path = Path("outputs/ablate"),
    results: Path = Path("outputs/ablate/results"),
    repetitions: int = 0,
    mixing: bool = True,
    mixing_variant: str = "full",
    set: Optional[list[str]] = None,
    ray: Optional[str] = None,
    run_cpus: float = 1.0,
) -> int:
    """Train and drive the paper's ablations on the embedded simulator, as `demo` trains its model.

    --variants (default: full no_focus no_cross_attention no_tokens; also depth1 depth4
    tcp_gru), each on --seeds seeds (train.seed 0..N-1), driven on the recipe's demo.suite --repetitions
    times (0: the recipe's demo.repetitions); with --mixing, the first seed of
    --mixing-variant is also driven with each mixing mode. Seeds run in the outer loop, so a
    sweep cut short has every variant's first seeds. Resumable: records in --results are kept
    and skipped; the tables there are rewritten after every record, from every record there
    (so a call with fewer variants or seeds adds rows and drops none). One sweep at a time
    may use an --out or --results (a second is refused, naming the first). --ray ADDRESS runs
    each (variant, seed) as a task of a Ray cluster asking --run-cpus CPUs (its training's
    threads), its drives spread over the cluster; the records, checkpoints and tables are
    written here."""
    names = list(variants or DEFAULT_VARIANTS)
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        raise ConfigError(f"--variants: unknown {unknown}; one of {list(VARIANTS)}")
    if seeds < 1:
        raise ConfigError(f"--seeds: must be >= 1, got {seeds}")
    if mixing and mixing_variant not in names:
        raise ConfigError(f"--mixing-variant {mixing_variant!r} is not among --variants {names}")
    base = load_config(recipe, set or [])
    sweep = Sweep(recipe, list(set or []), Path(out), Path(results), repetitions or base.demo.repetitions)
    # one sweep at a time in --out and --results (a rerun goes on from them)
    with folder_lock(sweep.out), folder_lock(sweep.results):
        return run_sweep(sweep, base, names, seeds, mixing, mixing_variant, ray, run_cpus)


def run_sweep(
    sweep: Sweep,
    base: Config,
    names: list[str],
    seeds: int,
    mixing: bool,
    mixing_variant: str,
    ray: Optional[str] = None,
    run_cpus: float = 1.0,
) -> int:
    """:func:`ablate_command`'s work, in its folders (held by the caller)."""
    from efficientfuser.demo import HELDOUT, collect_expert, collect_heldout

    t0 = time.time()
    collect_expert(base, sweep.out / "data" / "expert", ray)
    collect_heldout(base, sweep.out / HELDOUT, ray)
    runs = [(name, seed) for seed in range(seeds) for name in names]
    if ray is None:
        records = (run_variant(sweep, name, seed) for name, seed in runs)
    else:
        records = spread_runs(sweep, runs, ray, run_cpus)
    for record in records:
        if mixing and record["variant"] == mixing_variant and record["seed"] == 0:
            run_mixing(sweep, mixing_variant, record, ray)
        write_tables(sweep)
    print((sweep.results / "ablation.md").read_text())
    print(f"ablation tables in {sweep.results} ({time.time() - t0:.0f} s this call)")
    return 0
