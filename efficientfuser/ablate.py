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
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from efficientfuser.atomic import atomic_path, write_text
from efficientfuser.config import Config, ConfigError, load_config, recipe_names, recipe_overrides, recipe_summary
from efficientfuser.run_lock import folder_lock
from efficientfuser.sweep_records import RUN_NAME, bad_record, check_record, read_record


@dataclass(frozen=True)
class Variant:
    what: str
    overrides: tuple[str, ...]


ABLATION_RECIPE = "ablation_"  # variant X is the recipe ablation_X
DEFAULT_VARIANTS = ("full", "no_focus", "no_cross_attention", "no_tokens")


def ablation_variants() -> dict[str, Variant]:
    """One variant a recipe ``ablation_X``: its summary, and what it states beside its base (the
    paper's recipe) as overrides, applied over the sweep's recipe. The default variants first
    (the tables' order), then the others by name."""
    names = [n.removeprefix(ABLATION_RECIPE) for n in recipe_names() if n.startswith(ABLATION_RECIPE)]
    order = [*(n for n in DEFAULT_VARIANTS if n in names), *sorted(set(names) - set(DEFAULT_VARIANTS))]
    return {
        n: Variant(recipe_summary(ABLATION_RECIPE + n), tuple(recipe_overrides(ABLATION_RECIPE + n))) for n in order
    }


VARIANTS: dict[str, Variant] = ablation_variants()


@dataclass(frozen=True)
class MixingMode:
    what: str
    changes: dict[str, object]  # to the checkpoint's config
    objective: Optional[str] = None  # calibrate the copy's k by this (calibrate-mixing)


# "dynamic_calibrated" is the run itself (calibrated by the recipe's demo.calibration_objective)
MIXING_MODES: dict[str, MixingMode] = {
    "dynamic_calibrated": MixingMode("Prefer (eq. 4), k calibrated (branch_choice)", {}),
    "dynamic_mix_error": MixingMode("Prefer (eq. 4), k calibrated (mix_error)", {}, "mix_error"),
    "dynamic_k1": MixingMode("Prefer (eq. 4), k_c = k_w = 1", {"model.k_c": 1.0, "model.k_w": 1.0}),
    "tcp": MixingMode("TCP's fixed mix (alpha, turning status)", {"control.mixing": "tcp"}),
    "control": MixingMode("control branch only", {"control.mixing": "control"}),
    "trajectory": MixingMode("trajectory branch only", {"control.mixing": "trajectory"}),
}
RECORD_KEYS = ("driving_score", "driving_score_stderr", "route_completion", "infraction_penalty", "routes", "statuses")


@dataclass
class Sweep:
    """Where a sweep reads and writes, and what it runs."""

    recipe: str
    overrides: list[str]
    out: Path
    results: Path
    repetitions: int

    def config(self, variant: str, seed: int) -> Config:
        return load_config(self.recipe, [*self.overrides, *VARIANTS[variant].overrides, f"train.seed={seed}"])

    def run_record(self, variant: str, seed: int) -> Path:
        return self.results / "runs" / f"{variant}_seed{seed}.json"

    def run_records(self) -> list[Path]:
        """Every run record written so far (named as :meth:`run_record` names them)."""
        return sorted((self.results / "runs").glob("*_seed*.json"))

    def mixing_record(self, mode: str) -> Path:
        return self.results / "mixing" / f"{mode}.json"

    def run_folder(self, variant: str, seed: int) -> Path:
        return self.out / "runs" / variant / f"seed{seed}"


def drive_record(summary: dict) -> dict:
    """What a record keeps of an evaluation summary."""
    per_km = summary.get("infractions_per_km_pooled", {})
    return {
        **{k: summary[k] for k in RECORD_KEYS},
        "collisions_vehicle_per_km": per_km.get("collisions_vehicle", 0.0),
        "red_light_per_km": per_km.get("red_light", 0.0),
    }


def link_shared(link: Path, target: Path) -> None:
    """``link`` -> ``target`` (the shared expert drives inside a run's data folder); a real folder
    there (a run of ``efficientfuser demo`` adopted as a sweep's run) is left as it is."""
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.exists() and not link.is_symlink():
        return
    if link.is_symlink() and Path(os.readlink(link)) == target.resolve():
        return
    if link.is_symlink():
        link.unlink()
    link.symlink_to(target.resolve(), target_is_directory=True)


def run_variant(sweep: Sweep, variant: str, seed: int) -> dict:
    """Train, calibrate and drive one (variant, seed), unless its record exists; its record."""
    from efficientfuser.demo import check_suites, choose_calibration, demo_tunes, train_and_tune
    from efficientfuser.deploy.profile import profile_config
    from efficientfuser.machine import machine_name
    from efficientfuser.sim.evaluation import evaluate

    path = sweep.run_record(variant, seed)
    if (done := read_record(path)) is not None:
        return check_record(path, done, (variant, seed), VARIANTS)
    cfg = sweep.config(variant, seed)
    folder = sweep.run_folder(variant, seed)
    print(f"== ablate: {variant} ({VARIANTS[variant].what}), seed {seed} -> {folder}")
    check_suites(cfg)
    link_shared(folder / "data" / "expert", sweep.out / "data" / "expert")
    t0 = time.time()
    checkpoint = train_and_tune(cfg, demo_tunes(cfg), folder)
    d = cfg.demo
    calibration, _, _ = choose_calibration(cfg, checkpoint, sweep.out / "heldout", folder / "val", drive_val=False)
    summary = evaluate(
        "model",
        d.suite,
        folder / "model" / "results.json",
        checkpoint,
        d.workers,
        sweep.repetitions,
        backend=d.backend,
    )
    size = profile_config(cfg)
    record = {
        "variant": variant,
        "seed": seed,
        "overrides": list(VARIANTS[variant].overrides),
        **drive_record(summary),
        "params_m": round(size.params_m, 4),
        "gmacs": round(size.gmacs, 4),
        "calibration": calibration,
        "checkpoint": str(checkpoint),
        "wall_s": round(time.time() - t0, 1),
        "machine": machine_name(),
    }
    write_text(path, json.dumps(record, indent=2))
    return record


def mixing_checkpoint(checkpoint: Path, folder: Path, changes: dict[str, object]) -> Path:
    """A checkpoint folder with ``checkpoint``'s weights (and graph), hard-linked, and its config
    with ``changes`` (dotted keys) applied."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("model.safetensors", "model.onnx"):
        source, target = checkpoint / name, folder / name
        if source.exists() and not target.exists():
            try:
                os.link(source, target)
            except OSError:  # another file system
                shutil.copy2(source, target)
    load_config(checkpoint / "config.yaml", [f"{k}={v}" for k, v in changes.items()]).save(folder / "config.yaml")
    return folder


def run_mixing(sweep: Sweep, variant: str, base: dict) -> None:
    """Each mixing mode without a record driven with the checkpoint of ``base`` (a run record)."""
    from efficientfuser.demo import calibrate_checkpoint
    from efficientfuser.sim.evaluation import evaluate

    for mode, m in MIXING_MODES.items():
        path = sweep.mixing_record(mode)
        what = m.what
        if path.exists():
            continue
        if not m.changes and m.objective is None:  # the run's own drive
            record = {k: base[k] for k in base if k not in ("calibration", "wall_s", "checkpoint")}
        else:
            checkpoint = Path(base["checkpoint"])
            if not (checkpoint / "model.safetensors").exists():
                raise ConfigError(
                    f"mixing modes: {checkpoint} is gone; delete {sweep.run_record(variant, 0)} to train it again"
                )
            cfg = sweep.config(variant, 0)
            folder = mixing_checkpoint(checkpoint, sweep.out / "mixing" / mode, m.changes)
            print(f"== ablate: mixing {mode} ({what}) with {checkpoint}")
            calibration = calibrate_checkpoint(folder, sweep.out / "heldout", m.objective) if m.objective else None
            summary = evaluate(
                "model",
                cfg.demo.suite,
                folder / "results.json",
                folder,
                cfg.demo.workers,
                sweep.repetitions,
                backend=cfg.demo.backend,
            )
            record = {**drive_record(summary), **({"calibration": calibration} if calibration else {})}
        record = {"mode": mode, "what": what, "variant": variant, **record}
        write_text(path, json.dumps(record, indent=2))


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
) -> int:
    """Train and drive the paper's ablations on the embedded simulator, as `demo` trains its model.

    --variants (default: full no_focus no_cross_attention no_tokens; also depth1 depth4
    tcp_gru), each on --seeds seeds (train.seed 0..N-1), driven on the recipe's demo.suite --repetitions
    times (0: the recipe's demo.repetitions); with --mixing, the first seed of
    --mixing-variant is also driven with each mixing mode. Seeds run in the outer loop, so a
    sweep cut short has every variant's first seeds. Resumable: records in --results are kept
    and skipped; the tables there are rewritten after every record, from every record there
    (so a call with fewer variants or seeds adds rows and drops none). One sweep at a time
    may use an --out or --results (a second is refused, naming the first)."""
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
        return run_sweep(sweep, base, names, seeds, mixing, mixing_variant)


def run_sweep(sweep: Sweep, base: Config, names: list[str], seeds: int, mixing: bool, mixing_variant: str) -> int:
    """:func:`ablate_command`'s work, in its folders (held by the caller)."""
    from efficientfuser.demo import HELDOUT, collect_expert, collect_heldout

    t0 = time.time()
    collect_expert(base, sweep.out / "data" / "expert")
    collect_heldout(base, sweep.out / HELDOUT)
    for seed in range(seeds):
        for name in names:
            record = run_variant(sweep, name, seed)
            if mixing and name == mixing_variant and seed == 0:
                run_mixing(sweep, name, record)
            write_tables(sweep)
    print((sweep.results / "ablation.md").read_text())
    print(f"ablation tables in {sweep.results} ({time.time() - t0:.0f} s this call)")
    return 0
