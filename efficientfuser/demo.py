"""``make demo``: collect expert drives in the training towns, train a small EfficientFuser, let
it drive under the expert's watch and fine-tune it on the expert's takeovers (training towns
too), calibrate eq. 4 in the validation town, then drive it closed loop on the test town's
``test-short`` beside the expert and the baseline (it drives blind), and print and save the scores.

Everything lands under ``--out`` (default ``outputs/demo``): ``data/expert`` and
``data/interventions`` (TCP layout), ``heldout/`` (expert drives in the validation town, never
trained on, where eq. 4's ``k_c`` and ``k_w`` are calibrated), ``val/`` (the validation suite's
drives), ``model/`` (first training run) and ``model_tuned/``
(the fine-tuned run; its ``best/`` is the checkpoint driven; round r > 1 of interventions
adds ``data/interventions_r`` and ``model_tuned_r``; with the onnx backend each driven
``best/`` also holds its ``model.onnx``), ``<policy>/results.json``
(leaderboard format), ``report.md`` and ``summary.json``.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Optional

from efficientfuser.atomic import write_text
from efficientfuser.config import Config, ConfigError, load_config
from efficientfuser.run_lock import folder_lock

DONE = ".done"  # written last into a finished collection


def demo_command(out: Path = Path("outputs/demo"), config: str = "sim_demo", set: Optional[list[str]] = None) -> int:
    """The whole loop on the embedded simulator, as the recipe's ``demo`` section says.

    Collect expert drives; train; then each intervention round: the model drives other
    training routes while the expert watches, the stretches where the expert had to take over
    join the data, and the model is fine-tuned on all of it (HG-DAgger), all in the training
    towns; then eq. 4's k_c and k_w are calibrated on expert drives in the validation town
    (calibrate-mixing; the objective chosen by driving the validation suite); last, the model,
    the expert and the baseline (it drives blind) drive the test town's suite (demo.suite),
    and the scores are printed and saved.
    --set dotted.key=value overrides the recipe, e.g. --set demo.repetitions=2 or
    --set train.epochs=1 (the first training). Run again on its --out, it goes on from what
    is there; one job at a time may use an --out (a second is refused, naming the first)."""
    cfg = load_config(config, set or [])
    with folder_lock(out):
        claim_demo_folder(cfg, Path(out))
        return run_demo(cfg, Path(out))


DEMO_RECIPE = "demo_config.yaml"  # under --out: the recipe its demo runs


def claim_demo_folder(cfg: Config, out: Path) -> None:
    """A demo goes on in ``out`` only with the recipe it started with (a rerun skips what is
    there, so another recipe would build on its data and weights): its first run writes
    :data:`DEMO_RECIPE`; a folder with other files and none is refused too."""
    from efficientfuser.run_lock import LOCK_FILE
    from efficientfuser.train.run_folder import flatten

    path = out / DEMO_RECIPE
    if path.exists():
        theirs, ours = flatten(load_config(path).to_dict()), flatten(cfg.to_dict())
        changed = [k for k in sorted(set(theirs) | set(ours)) if theirs.get(k) != ours.get(k)]
        if changed:
            shown = ", ".join(f"{k} (there: {theirs.get(k)!r}, given: {ours.get(k)!r})" for k in changed[:3])
            raise ConfigError(f"--out: {out} holds a demo of another recipe ({shown}); give another --out or delete it")
        return
    if any(p.name != LOCK_FILE for p in out.iterdir()):
        raise ConfigError(
            f"--out: {out} holds files but no {DEMO_RECIPE} (another job's, or an earlier version's "
            "demo); give another --out or delete it"
        )
    cfg.save(path)


def run_demo(cfg: Config, out: Path) -> int:
    """:func:`demo_command`'s work, in ``out`` (held by the caller)."""
    from efficientfuser.sim.driver_factory import DriverSpec, checkpoint_config
    from efficientfuser.sim.evaluation import evaluate
    from efficientfuser.sim.report import score_table, write_report

    d = cfg.demo
    check_suites(cfg)
    t0 = time.time()
    print(
        f"[1/4] collecting expert drives in the training towns into {out / 'data' / 'expert'}, "
        f"and in the validation town into {out / HELDOUT}"
    )
    collect_expert(cfg, out / "data" / "expert")
    collect_heldout(cfg, out / HELDOUT)
    print(f"[2/4] training {cfg.name} ({cfg.train.epochs} epochs)")
    checkpoint = train_and_tune(cfg, demo_tunes(cfg), out)
    print(f"[4/4] calibrating eq. 4 in the validation town and driving {d.val_suite}, then {d.suite}")
    calibration, val_model, objective_ds = choose_calibration(cfg, checkpoint, out / HELDOUT, out / "val")
    validation = {"model": val_model, **reference_drives(cfg, out / "val")}
    summaries = {}
    for driver in ("model", "expert", "baseline"):
        summaries[driver] = evaluate(
            driver,
            d.suite,
            out / driver / "results.json",
            checkpoint,
            d.workers,
            d.repetitions,
            backend=d.backend,
            cfg=cfg,
            limit=d.route_limit,
        )
    summary = {"suite": d.suite, **brief(summaries)}
    summary["model"]["checkpoint"] = str(checkpoint)
    summary["model"]["calibration"] = calibration
    summary["validation"] = {"suite": d.val_suite, "objective_driving_score": objective_ds, **brief(validation)}
    summary["wall_s"] = round(time.time() - t0, 1)
    write_text(out / "summary.json", json.dumps(summary, indent=2))
    # the GIF's model runs on its config's backend
    gif = DriverSpec("model", checkpoint_config(checkpoint), str(checkpoint))
    write_report(
        out, summaries, d.suite, gif_driver=gif, notes=f"Validation ({d.val_suite}):\n\n" + score_table(validation)
    )
    print(f"{d.val_suite} (validation town):")
    print(score_table(validation))
    print(f"{d.suite} (test town):")
    print(score_table(summaries))
    # one decimal: 89.7 % must not print as the bar's 90 %
    print(
        f"model DS on {d.suite} = {summary['model']['ds_fraction_of_expert']:.1%} of the expert's; "
        f"{out / 'summary.json'} and {out / 'report.md'} written in {summary['wall_s']:.0f} s"
    )
    return 0


def reference_drives(cfg: Config, out: Path) -> dict[str, dict]:
    """The expert's and the blind baseline's summaries on ``demo.val_suite``, under ``out``."""
    from efficientfuser.sim.evaluation import evaluate

    d = cfg.demo
    return {
        driver: evaluate(
            driver,
            d.val_suite,
            out / driver / "results.json",
            None,
            d.workers,
            d.val_repetitions,
            cfg=cfg,
            limit=d.route_limit,
        )
        for driver in ("expert", "baseline")
    }


SUMMARY_KEYS = ("driving_score", "driving_score_stderr", "route_completion", "infraction_penalty", "routes")


def brief(summaries: dict[str, dict]) -> dict[str, dict]:
    """The summary.json entries of each policy's evaluation; the model's DS as a share of the
    expert's."""
    out = {
        name: {k: s[k] for k in SUMMARY_KEYS}
        | {
            "collisions_vehicle": s["infraction_counts"].get("collisions_vehicle", 0),
            "red_light_per_km": s.get("infractions_per_km_pooled", {}).get("red_light", 0.0),
        }
        for name, s in summaries.items()
    }
    if "model" in out and "expert" in out:
        out["model"]["ds_fraction_of_expert"] = round(
            summaries["model"]["driving_score"] / max(summaries["expert"]["driving_score"], 1e-6), 3
        )
    return out


def check_suites(cfg: Config) -> None:
    """``demo.suite`` and ``demo.val_suite`` are known suites, and the choices are not checked on
    a test suite (the protocol)."""
    from efficientfuser.sim.suites import SUITES

    d = cfg.demo
    for name in ("suite", "val_suite"):
        if getattr(d, name) not in SUITES:
            raise ConfigError(f"demo.{name}: unknown suite {getattr(d, name)!r} (known: {', '.join(SUITES)})")
    if SUITES[d.val_suite].split == "test":
        raise ConfigError(
            f"demo.val_suite: {d.val_suite} is a test suite; choices are made on training or validation drives"
        )


def choose_calibration(
    cfg: Config, checkpoint: Path, heldout: Path, out: Path, drive_val: bool = True, ray: Optional[str] = None
) -> tuple[Optional[dict], Optional[dict], dict]:
    """eq. 4's k_c, k_w chosen on ``heldout`` (the validation town's expert drives) by the
    recipe's objective, or with ``demo.calibration_objective: val`` by each objective in turn,
    keeping the one whose model drives ``demo.val_suite`` best (the first on a tie); returns the
    calibration, the model's summary on the validation suite under it, and each objective's DS
    there. ``drive_val`` False with a fixed objective: only the calibration (None, {}). ``ray``:
    the validation drives as tasks of that Ray cluster."""
    from efficientfuser.config.demo import CHOOSE_ON_VAL, OBJECTIVES
    from efficientfuser.sim.evaluation import evaluate

    d = cfg.demo
    objectives = OBJECTIVES if d.calibration_objective == CHOOSE_ON_VAL else (d.calibration_objective,)
    if not drive_val and len(objectives) == 1:
        return calibrate_checkpoint(checkpoint, heldout, objectives[0]), None, {}
    tried = {}
    for objective in objectives:
        calibration = calibrate_checkpoint(checkpoint, heldout, objective)
        results = out / (f"model_{objective}" if calibration else "model") / "results.json"
        summary = evaluate(
            "model",
            d.val_suite,
            results,
            checkpoint,
            d.workers,
            d.val_repetitions,
            backend=d.backend,
            limit=d.route_limit,
            ray=ray,
        )
        tried[objective] = (calibration, summary)
        if calibration is None:
            break
    best = max(tried, key=lambda o: tried[o][1]["driving_score"])
    if tried[best][0] is not None and best != list(tried)[-1]:
        calibrate_checkpoint(checkpoint, heldout, best)
    return tried[best][0], tried[best][1], {o: round(t[1]["driving_score"], 2) for o, t in tried.items()}


HELDOUT = "heldout"  # under --out: the calibration drives, outside data/


def collect_expert(cfg: Config, out: Path, ray: Optional[str] = None) -> None:
    """The recipe's expert drives (``demo.episodes`` + ``demo.waiting_episodes``) into ``out``,
    unless a finished collection is there (``ray``: as tasks of that Ray cluster)."""
    from efficientfuser.sim.collect_routes import collect_expert_drives

    if (out / DONE).exists():
        print(f"  {out}: collected before")
        return
    d = cfg.demo
    stats = collect_expert_drives("expert", cfg, out, d.episodes, d.waiting_episodes, workers=d.workers, ray=ray)
    print(
        f"  expert drives: {stats.kept}/{stats.episodes} kept ({stats.crashed} crashed, dropped), "
        f"{stats.frames} frames, {stats.waiting_frames} of them yielding, in {out}"
    )
    write_text(out / DONE, "")


def collect_heldout(cfg: Config, out: Path, ray: Optional[str] = None) -> None:
    """Expert drives of training routes on seeds no training run uses (``demo.calibration_episodes``
    and ``demo.calibration_waiting``), for :func:`calibrate_checkpoint` (``ray``: as tasks of that
    Ray cluster)."""
    from efficientfuser.sim.collect_routes import collect_expert_drives

    d = cfg.demo
    if d.calibration_episodes + d.calibration_waiting == 0 or (out / DONE).exists():
        return
    stats = collect_expert_drives(
        "heldout", cfg, out, d.calibration_episodes, d.calibration_waiting, workers=d.workers, ray=ray
    )
    print(f"  held-out drives: {stats.kept}/{stats.episodes} kept, {stats.frames} frames in {out}")
    write_text(out / DONE, "")


def calibrate_checkpoint(checkpoint: Path, heldout: Path, objective: str) -> Optional[dict]:
    """eq. 4's ``k_c``, ``k_w`` chosen on ``heldout`` by ``objective`` and written into the
    checkpoint's config (``calibrate-mixing``); its report, or None without held-out drives."""
    from efficientfuser.eval.calibrate import calibrate_mixing_command, calibration_of

    if not (heldout / DONE).exists():
        return None
    calibrate_mixing_command(checkpoint=checkpoint, data=[str(heldout)], objective=objective)
    return calibration_of(checkpoint)


def demo_tunes(cfg: Config) -> list[Config]:
    """The fine-tuning recipe of each of ``cfg.demo``'s intervention rounds."""
    d = cfg.demo
    rounds = d.intervention_rounds if d.finetune_epochs > 0 else 0
    weights = {"expert/*": d.expert_weight, "interventions*": d.intervention_weight}
    return round_configs(cfg, rounds, d.finetune_epochs, d.last_finetune_epochs, weights, d.finetune_freeze)


@contextlib.contextmanager
def timed(stages: Optional[dict[str, float]], name: str) -> Iterator[None]:
    """Add the block's wall time, in seconds, to ``stages[name]`` (nothing without ``stages``)."""
    t0 = time.time()
    try:
        yield
    finally:
        if stages is not None:
            stages[name] = round(stages.get(name, 0.0) + time.time() - t0, 1)


def train_and_tune(
    cfg: Config,
    tunes: list[Config],
    out: Path,
    ray: Optional[str] = None,
    stages: Optional[dict[str, float]] = None,
) -> Path:
    """Train ``cfg`` on ``out/data/expert``, then one intervention round per entry of ``tunes``,
    all driving the same training routes (round r the r-th block: ``demo.rotate_routes``),
    each fine-tuning with its config on all of ``out/data``; the checkpoint to drive. ``ray``:
    the takeover drives as tasks of that Ray cluster. ``stages``: the seconds spent training,
    exporting, driving the takeovers and fine-tuning are added to it (:func:`timed`)."""
    from efficientfuser.sim.collect import describe
    from efficientfuser.sim.collect_routes import intervention_block
    from efficientfuser.train.run import fit

    d = cfg.demo
    data, run = out / "data", out / "model"
    if not (run / "best" / "model.safetensors").exists():
        # overwrite: a run cut short before its first best/ is trained again from the start
        with timed(stages, "train"):
            fit(cfg, str(data / "expert"), None, run, accelerator="cpu", progress=True, overwrite=True)
    checkpoint = run / "best"
    with timed(stages, "export"):
        prepare_checkpoint(checkpoint, d.backend)
    rounds = len(tunes)
    for r, tune in enumerate(tunes, start=1):
        suffix = "" if r == 1 else f"_{r}"
        tuned = out / f"model_tuned{suffix}"
        if not (tuned / "best" / "model.safetensors").exists():  # else its round ran before
            print(
                f"[3/4] intervention round {r}/{rounds}: the model drives, the expert takes "
                f"over where needed; fine-tuning on all the data ({tune.train.epochs} epochs, "
                f"weights {tune.data.weights})"
            )
            with timed(stages, "takeovers"):
                stats = intervention_block(
                    checkpoint=checkpoint,
                    out=data / f"interventions{suffix}",
                    episodes=d.intervention_episodes,
                    waiting_episodes=d.intervention_waiting,
                    block=r - 1 if d.rotate_routes else 0,
                    workers=d.workers,
                    backend=d.backend,
                    ray=ray,
                )
            print(f"  {describe(stats)}; in {data / f'interventions{suffix}'}")
            with timed(stages, "finetune"):
                fit(tune, str(data), None, tuned, accelerator="cpu", progress=True, init=checkpoint, overwrite=True)
        checkpoint = tuned / "best"
        with timed(stages, "export"):
            prepare_checkpoint(checkpoint, d.backend)
    return checkpoint


def prepare_checkpoint(checkpoint: Path, backend: str) -> None:
    """Make ``checkpoint`` drivable on ``backend``: for onnx, its graph beside the weights
    (written again when the weights are newer)."""
    graph, weights = Path(checkpoint) / "model.onnx", Path(checkpoint) / "model.safetensors"
    if backend == "onnx" and not _graph_is_current(graph, weights):
        from efficientfuser.checkpoint import load_checkpoint
        from efficientfuser.deploy.export import export_onnx

        model, cfg = load_checkpoint(checkpoint)
        export_onnx(model, cfg, graph, dynamo=False)


def _graph_is_current(graph: Path, weights: Path) -> bool:
    """Whether ``graph`` exists, is not older than ``weights`` and carries their fingerprints (a
    graph from an earlier export of other weights, or one with no fingerprint, is written anew)."""
    if not graph.exists() or graph.stat().st_mtime < weights.stat().st_mtime:
        return False
    import onnx
    from google.protobuf.message import DecodeError

    from efficientfuser.deploy.fingerprint import GraphError, check_graph

    try:  # a graph that does not parse is written anew too
        meta = {p.key: p.value for p in onnx.load(str(graph), load_external_data=False).metadata_props}
        check_graph(meta, graph, weights, load_config(weights.parent / "config.yaml"), "--onnx")
    except (GraphError, DecodeError, OSError):
        return False
    return True


def round_configs(
    cfg: Config, rounds: int, epochs: int, last_epochs: int, weights: dict[str, float], freeze: int = 0
) -> list[Config]:
    """The fine-tuning recipe of each intervention round (:func:`finetune_config`): ``epochs``
    epochs each, the last round ``last_epochs`` where that is > 0."""
    per_round = [epochs] * rounds
    if rounds and last_epochs > 0:
        per_round[-1] = last_epochs
    return [finetune_config(cfg, n, weights, freeze) for n in per_round]


def finetune_config(cfg: Config, epochs: int, weights: dict[str, float] | None = None, freeze: int = 0) -> Config:
    """The recipe for the intervention round: ``epochs`` epochs from the trained weights, the
    first at half the recipe's learning rate, the rest at its second-phase rate; ``weights``
    (``data.weights``) replace the recipe's sampling weights when given; the image path's
    first ``freeze`` stages held fixed (``train.freeze_image_stages``)."""
    t = cfg.train
    data = cfg.data if weights is None else replace(cfg.data, weights=dict(weights))
    return replace(
        cfg,
        data=data,
        train=replace(
            t, epochs=epochs, lr=t.lr / 2, second_phase_epoch=1, halve_every=max(epochs, 1), freeze_image_stages=freeze
        ),
    )
