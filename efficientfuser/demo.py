"""``make demo``: collect expert drives, train a small EfficientFuser, let it drive under the
expert's watch and fine-tune it on the expert's takeovers, drive it closed loop on ``sim-short``
beside the expert and the blind baseline, and print and save the scores.

Everything lands under ``--out`` (default ``outputs/demo``): ``data/expert`` and
``data/interventions`` (TCP layout), ``model/`` (first training run) and ``model_tuned/``
(the fine-tuned run; its ``best/`` is the checkpoint driven; round r > 1 of interventions
adds ``data/interventions_r`` and ``model_tuned_r``; with the onnx backend each driven
``best/`` also holds its ``model.onnx``), ``<policy>/results.json``
(leaderboard format), ``report.md`` and ``summary.json``.
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

from efficientfuser.atomic import write_text
from efficientfuser.config import BACKENDS, IMAGE_STAGES, Config, load_config


def demo_command(out: Path = Path("outputs/demo"), config: str = "sim_demo", episodes: int = 32,
                 waiting_episodes: int = 16, workers: int = 2, repetitions: int = 4,
                 epochs: int = 0, intervention_episodes: int = 24, intervention_waiting: int = 8,
                 finetune_epochs: int = 1, intervention_rounds: int = 3, intervention_weight: float = 3.0,
                 expert_weight: float = 0.5, backend: str = "onnx", last_finetune_epochs: int = 2,
                 finetune_freeze: int = 0, rotate_routes: bool = False) -> int:
    """The whole loop on the embedded simulator; --epochs 0 keeps the recipe's.

    --backend onnx: every checkpoint the demo drives is exported beside its weights
    (model.onnx) and driven on onnxruntime, ~6 ms a step against ~35 ms in eager PyTorch;
    --backend torch drives the weights directly. --repetitions: each policy drives sim-short
    that many times, the traffic reseeded each time; the table gives DS with its standard
    error (~5 points over one repetition's 32 routes, ~2.2 over the default four: over two,
    one model's DS moved by up to 10 points with the repetitions drawn).

    After the first training the model drives other training routes while the expert watches;
    the stretches where the expert had to take over (interventions, HG-DAgger) join the data and
    the model is fine-tuned on all of it for --finetune-epochs (0: no intervention round), each
    takeover frame drawn --intervention-weight times an epoch and each expert frame
    --expert-weight times (``data.weights``); then again with the fine-tuned model,
    --intervention-rounds times in all; the last round's fine-tuning runs
    --last-finetune-epochs (0: --finetune-epochs). --finetune-freeze N holds the image path's
    first N stages fixed while fine-tuning (``train.freeze_image_stages``: both views' patch
    embedding, stages 0..N-1 and the fusion after each): with 1, the fine-tuning steps skip the
    backward pass of the costliest part at 128x128, but over five seeds the DS spread widened
    (81.9-93.8, mean 89.4) and the default stays 0. Every round drives the same training
    routes; --rotate-routes drives the next block each round (other traffic, and over three
    rounds every scenario of sim-short), which lost 3 points on the seed tried. docs/sim_demo.md
    has the runs behind each default."""
    from efficientfuser.errors import CommandError
    from efficientfuser.sim.commands import collect_command, evaluate
    from efficientfuser.sim.report import score_table, write_report

    if backend not in BACKENDS:
        raise CommandError(f"--backend: one of {BACKENDS}, got {backend!r}")
    for flag, value in (("--intervention-weight", intervention_weight), ("--expert-weight", expert_weight),
                        ("--last-finetune-epochs", last_finetune_epochs)):
        if not value >= 0:
            raise CommandError(f"{flag}: must be >= 0, got {value}")
    if not 0 <= finetune_freeze <= IMAGE_STAGES:
        raise CommandError(f"--finetune-freeze: 0 to {IMAGE_STAGES} (the image path's stages), got {finetune_freeze}")
    t0 = time.time()
    out = Path(out)
    cfg = load_config(config, [f"train.epochs={epochs}"] if epochs else [])
    data = out / "data"
    print(f"[1/4] collecting expert drives into {data / 'expert'}")
    collect_command(out=data / "expert", episodes=episodes, waiting_episodes=waiting_episodes, config=config,
                    workers=workers)
    print(f"[2/4] training {cfg.name} ({cfg.train.epochs} epochs)")
    rounds = intervention_rounds if finetune_epochs > 0 else 0
    weights = {"expert/*": expert_weight, "interventions*": intervention_weight}
    tunes = round_configs(cfg, rounds, finetune_epochs, last_finetune_epochs, weights, finetune_freeze)
    checkpoint = _train_and_tune(cfg, tunes, out, backend, workers, intervention_episodes,
                                 intervention_waiting, rotate_routes)
    print("[4/4] driving sim-short: model, expert, blind baseline")
    summaries = {}
    for driver in ("model", "expert", "baseline"):
        summaries[driver] = evaluate("blind" if driver == "baseline" else driver, "sim-short",
                                     out / driver / "results.json", checkpoint, workers, repetitions,
                                     backend=backend, cfg=cfg)
    keys = ("driving_score", "driving_score_stderr", "route_completion", "infraction_penalty", "routes")
    summary = {name: {k: s[k] for k in keys} | {"collisions_vehicle": s["infraction_counts"].get("collisions_vehicle", 0)}
               for name, s in summaries.items()}
    summary["model"]["ds_fraction_of_expert"] = round(
        summaries["model"]["driving_score"] / max(summaries["expert"]["driving_score"], 1e-6), 3)
    summary["model"]["checkpoint"] = str(checkpoint)
    summary["wall_s"] = round(time.time() - t0, 1)
    write_text(out / "summary.json", json.dumps(summary, indent=2))
    write_report(out, summaries, "sim-short", gif_driver=("model", str(checkpoint)))
    print(score_table(summaries))
    # one decimal: 89.7 % must not print as the bar's 90 %
    print(f"model DS = {summary['model']['ds_fraction_of_expert']:.1%} of the expert's; "
          f"{out / 'summary.json'} and {out / 'report.md'} written in {summary['wall_s']:.0f} s")
    return 0


def _train_and_tune(cfg: Config, tunes: list[Config], out: Path, backend: str, workers: int,
                    intervention_episodes: int, intervention_waiting: int, rotate_routes: bool = False) -> Path:
    """Train ``cfg`` on ``out/data/expert``, then one intervention round per entry of ``tunes``,
    all driving the same training routes (round r the r-th block: ``rotate_routes``),
    each fine-tuning with its config on all of ``out/data``; the checkpoint to drive."""
    from efficientfuser.sim.commands import collect_command
    from efficientfuser.train.run import fit

    data, run = out / "data", out / "model"
    if not (run / "best" / "model.safetensors").exists():
        fit(cfg, str(data / "expert"), None, run, accelerator="cpu", progress=True)
    checkpoint = run / "best"
    _prepare(checkpoint, backend)
    rounds = len(tunes)
    for r, tune in enumerate(tunes, start=1):
        suffix = "" if r == 1 else f"_{r}"
        print(f"[3/4] intervention round {r}/{rounds}: the model drives, the expert takes "
              f"over where needed; fine-tuning on all the data ({tune.train.epochs} epochs, "
              f"weights {tune.data.weights})")
        collect_command(out=data / f"interventions{suffix}", episodes=intervention_episodes,
                        waiting_episodes=intervention_waiting, workers=workers, checkpoint=checkpoint,
                        backend=backend, route_block=r - 1 if rotate_routes else 0)
        tuned = out / f"model_tuned{suffix}"
        if not (tuned / "best" / "model.safetensors").exists():
            fit(tune, str(data), None, tuned, accelerator="cpu", progress=True, init=checkpoint)
        checkpoint = tuned / "best"
        _prepare(checkpoint, backend)
    return checkpoint


def _prepare(checkpoint: Path, backend: str) -> None:
    """Make ``checkpoint`` drivable on ``backend``: for onnx, its graph beside the weights
    (written again when the weights are newer)."""
    graph, weights = Path(checkpoint) / "model.onnx", Path(checkpoint) / "model.safetensors"
    if backend == "onnx" and (not graph.exists() or graph.stat().st_mtime < weights.stat().st_mtime):
        from efficientfuser.checkpoint import load_checkpoint
        from efficientfuser.deploy.export import export_onnx

        model, cfg = load_checkpoint(checkpoint)
        export_onnx(model, cfg, graph, dynamo=False)


def round_configs(cfg: Config, rounds: int, epochs: int, last_epochs: int,
                  weights: dict[str, float], freeze: int = 0) -> list[Config]:
    """The fine-tuning recipe of each intervention round (:func:`finetune_config`): ``epochs``
    epochs each, the last round ``last_epochs`` where that is > 0."""
    per_round = [epochs] * rounds
    if rounds and last_epochs > 0:
        per_round[-1] = last_epochs
    return [finetune_config(cfg, n, weights, freeze) for n in per_round]


def finetune_config(cfg: Config, epochs: int, weights: dict[str, float] | None = None,
                    freeze: int = 0) -> Config:
    """The recipe for the intervention round: ``epochs`` epochs from the trained weights, the
    first at half the recipe's learning rate, the rest at its second-phase rate; ``weights``
    (``data.weights``) replace the recipe's sampling weights when given; the image path's
    first ``freeze`` stages held fixed (``train.freeze_image_stages``)."""
    t = cfg.train
    data = cfg.data if weights is None else replace(cfg.data, weights=dict(weights))
    return replace(cfg, data=data, train=replace(t, epochs=epochs, lr=t.lr / 2, second_phase_epoch=1,
                                                 halve_every=max(epochs, 1), freeze_image_stages=freeze))
