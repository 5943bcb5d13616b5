"""One run of an ``efficientfuser ablate`` sweep: a variant of the network trained on one seed
the way ``efficientfuser demo`` trains its model, then calibrated and driven; and the mixing
modes driven with one run's weights. What a sweep is made of (:data:`VARIANTS`,
:data:`MIXING_MODES`) and where it writes (:class:`Sweep`) live here too.

On a Ray cluster (:func:`spread_runs`) a run is one task: the node it lands on is sent the
sweep's shared expert drives (once a node), trains there, spreads the run's own drives over the
cluster, and sends back the run's record, the checkpoint it drove and its results file, which
the caller writes into the sweep's folders as a local run would have left them.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

from efficientfuser.atomic import write_bytes, write_text
from efficientfuser.cluster import Shipment, TaskNeeds, connect, ray_map
from efficientfuser.config import Config, ConfigError, load_config, recipe_names, recipe_overrides, recipe_summary
from efficientfuser.demo import HELDOUT
from efficientfuser.sweep_records import check_record, read_record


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
    there (a run of ``efficientfuser demo`` adopted as a sweep's run) is left as it is. The link
    is made under a name of this process's and renamed into place, so that two workers of one
    machine setting it up at once both succeed."""
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.exists() and not link.is_symlink():
        return
    if link.is_symlink() and Path(os.readlink(link)) == target.resolve():
        return
    fresh = link.with_name(f".{link.name}.{os.getpid()}.link")
    fresh.unlink(missing_ok=True)
    fresh.symlink_to(target.resolve(), target_is_directory=True)
    os.replace(fresh, link)


SHARED = ("data/expert", HELDOUT)  # what every run of a sweep reads under its out


def run_variant(sweep: Sweep, variant: str, seed: int, ray: Optional[str] = None) -> dict:
    """Train, calibrate and drive one (variant, seed), unless its record exists; its record.
    ``ray``: the run's drives as tasks of that Ray cluster."""
    import torch

    from efficientfuser.demo import check_suites, choose_calibration, demo_tunes, timed, train_and_tune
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
    stages: dict[str, float] = {}  # where the run's time went, in seconds
    checkpoint = train_and_tune(cfg, demo_tunes(cfg), folder, ray=ray, stages=stages)
    d = cfg.demo
    with timed(stages, "calibration"):
        calibration, _, _ = choose_calibration(
            cfg, checkpoint, sweep.out / HELDOUT, folder / "val", drive_val=False, ray=ray
        )
    results = folder / "model" / "results.json"
    with timed(stages, "test_drives"):
        summary = evaluate(
            "model",
            d.suite,
            results,
            checkpoint,
            d.workers,
            sweep.repetitions,
            backend=d.backend,
            limit=d.route_limit,
            ray=ray,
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
        "train_threads": torch.get_num_threads(),  # a run's weights depend on them (and the CPU)
        "stage_s": stages,
        "drives": drive_list(results),
    }
    write_text(path, json.dumps(record, indent=2))
    return record


def drive_list(results: Path) -> list[dict]:
    """Each drive of a results file as a paired comparison keys it (``eval.paired``): its route,
    repetition and traffic seed, and its ``score_composed``."""
    from efficientfuser.eval.results import read_results

    return [
        {
            "route_id": r["route_id"],
            "repetition": r["meta"].get("repetition"),
            "traffic_seed": r["meta"].get("traffic_seed"),
            "score_composed": r["scores"]["score_composed"],
        }
        for r in read_results(results)
    ]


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


def run_mixing(sweep: Sweep, variant: str, base: dict, ray: Optional[str] = None) -> None:
    """Each mixing mode without a record driven with the checkpoint of ``base`` (a run record);
    ``ray``: the drives as tasks of that Ray cluster."""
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
            calibration = calibrate_checkpoint(folder, sweep.out / HELDOUT, m.objective) if m.objective else None
            summary = evaluate(
                "model",
                cfg.demo.suite,
                folder / "results.json",
                folder,
                cfg.demo.workers,
                sweep.repetitions,
                backend=cfg.demo.backend,
                limit=cfg.demo.route_limit,
                ray=ray,
            )
            record = {**drive_record(summary), **({"calibration": calibration} if calibration else {})}
        record = {"mode": mode, "what": what, "variant": variant, **record}
        write_text(path, json.dumps(record, indent=2))


# ----------------------------------------------------------------------------------------------
# the runs as tasks of a Ray cluster


@dataclass(frozen=True)
class RunJob:
    """What a node needs for a sweep's runs: the sweep (as the caller sees it), the cluster's
    address for the runs' own drives, and where the shared drives were unpacked on this node."""

    sweep: Sweep
    ray: str
    origin: str  # the caller's host and --out: one sweep's runs share a node's folder, no other's
    shipped: str = ""


def _shipped_at(job: RunJob, folder: str) -> RunJob:
    return replace(job, shipped=folder)


_node: dict = {}  # a cluster worker's sweep, in a folder of the node's own


def _init_run_node(job: RunJob) -> None:
    """This node's copy of the sweep: a folder named by the sweep (where it came from, its
    recipe, overrides and shared drives), the shared drives linked in from where they were
    unpacked. A run sent here again (its worker lost) goes on from the stages it finished."""
    sweep = job.sweep
    key = hashlib.sha256(repr((job.origin, sweep.recipe, sweep.overrides, job.shipped)).encode()).hexdigest()[:16]
    out = Path(tempfile.gettempdir()) / "efficientfuser-sweeps" / key
    for part in SHARED:
        if (Path(job.shipped) / part).exists():
            link_shared(out / part, Path(job.shipped) / part)
    _node["job"] = job
    _node["sweep"] = replace(job.sweep, out=out, results=out / "results")


def _run_on_node(item: tuple[str, int]) -> tuple[dict, str, dict[str, bytes]]:
    """One (variant, seed) run on this node: its record, the checkpoint it drove (a path inside
    the run's folder) and the files to send back (by their path inside the run's folder)."""
    sweep: Sweep = _node["sweep"]
    variant, seed = item
    record = run_variant(sweep, variant, seed, ray=_node["job"].ray)
    folder = sweep.run_folder(variant, seed)
    checkpoint = Path(record["checkpoint"])
    sent = [p for p in sorted(checkpoint.iterdir()) if p.is_file()]
    sent.append(folder / "model" / "results.json")
    files = {p.relative_to(folder).as_posix(): p.read_bytes() for p in sent if p.exists()}
    return record, checkpoint.relative_to(folder).as_posix(), files


def spread_runs(sweep: Sweep, runs: list[tuple[str, int]], ray: str, cpus: float) -> Iterator[dict]:
    """The records of ``runs`` ((variant, seed) pairs): those recorded before first, then the
    others as their tasks on the Ray cluster at ``ray`` finish (each asking ``cpus`` CPUs for
    its training), each written into the sweep's folders as a local run writes it. The shared
    drives (``data/expert``, ``heldout``) must be collected already."""
    todo = []
    for variant, seed in runs:
        path = sweep.run_record(variant, seed)
        if (done := read_record(path)) is not None:
            yield check_record(path, done, (variant, seed), VARIANTS)
        else:
            todo.append((variant, seed))
    if not todo:
        return
    connect(ray)
    shipment = Shipment.of_folder(sweep.out, _shipped_at, only=tuple(p for p in SHARED if (sweep.out / p).exists()))
    print(f"== ablate: {len(todo)} runs as tasks of the Ray cluster at {ray} ({cpus:g} CPUs each)")
    job = RunJob(sweep, ray, f"{socket.gethostname()}:{sweep.out.resolve()}")
    results = ray_map(_run_on_node, todo, _init_run_node, job, shipment, False, None, TaskNeeds(cpus))
    for record, checkpoint, files in results:
        folder = sweep.run_folder(record["variant"], record["seed"])
        for name, data in files.items():
            write_bytes(folder / name, data)
        record = {**record, "checkpoint": str(folder / checkpoint)}
        write_text(sweep.run_record(record["variant"], record["seed"]), json.dumps(record, indent=2))
        yield record
