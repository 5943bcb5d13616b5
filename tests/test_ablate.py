"""efficientfuser ablate: the sweep's order, its records, resuming, and the tables (the training,
the collection and the drives replaced by fakes: each is tested where it lives)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

import efficientfuser.demo as demo
import efficientfuser.deploy.profile as profile
import efficientfuser.sim.evaluation as sim_evaluation
from efficientfuser.ablate import (
    MIXING_MODES,
    VARIANTS,
    Sweep,
    ablate_command,
    finished_mixing,
    finished_records,
    mean_and_stderr,
    mixing_checkpoint,
    variant_rows,
)
from efficientfuser.config import ConfigError, load_config
from efficientfuser.eval.records import make_record
from efficientfuser.eval.results import write_results
from efficientfuser.machine import machine_name


def fake_summary(ds: float) -> dict:
    return {
        "driving_score": ds,
        "driving_score_stderr": 1.0,
        "route_completion": 90.0,
        "infraction_penalty": 0.9,
        "routes": 32,
        "statuses": {"Completed": 30},
        "infractions_per_km_pooled": {"collisions_vehicle": 0.5},
    }


@pytest.fixture
def fakes(monkeypatch, tmp_path):
    calls = {"train": [], "evaluate": [], "collect": 0, "calibrate": []}

    def train_and_tune(cfg, tunes, folder, ray=None, stages=None):
        calls["train"].append((folder.parent.name, cfg.train.seed, cfg.model.focus_view, len(tunes)))
        best = folder / "model_tuned_3" / "best"
        best.mkdir(parents=True, exist_ok=True)
        (best / "model.safetensors").write_bytes(b"weights")
        cfg.save(best / "config.yaml")
        return best

    def evaluate(driver, suite, out, checkpoint, workers, repetitions, backend=None, **_):
        cfg = load_config(Path(checkpoint) / "config.yaml")
        calls["evaluate"].append((Path(checkpoint), cfg.control.mixing, repetitions))
        ds = 80.0 + cfg.train.seed + (5.0 if cfg.control.mixing == "dynamic" else 0.0)
        records = [make_record(f"RouteScenario_{i}", i, {}, ds, 100.0, 10.0, 1.0) for i in range(2)]
        for i, record in enumerate(records):
            record["meta"].update(repetition=i, traffic_seed=4000 + i)
        write_results(out, records)
        return fake_summary(ds)

    def collect(*args, **kwargs):
        calls["collect"] += 1

    monkeypatch.setattr(demo, "train_and_tune", train_and_tune)

    def calibrate_checkpoint(checkpoint, heldout, objective):
        calls["calibrate"].append((Path(checkpoint).parent.name, objective))
        return {"k_c": 2.0, "k_w": 1.0, "objective": objective}

    monkeypatch.setattr(demo, "calibrate_checkpoint", calibrate_checkpoint)
    monkeypatch.setattr(demo, "collect_expert", collect)
    monkeypatch.setattr(demo, "collect_heldout", collect)
    monkeypatch.setattr(sim_evaluation, "evaluate", evaluate)
    monkeypatch.setattr(profile, "profile_config", lambda cfg: profile.ProfileRow(cfg.name, 7.2, 0.12, None, None, 0.0))
    return calls


def sweep(tmp_path, **kw) -> int:
    return ablate_command(
        variants=["full", "no_focus"], seeds=2, out=tmp_path / "out", results=tmp_path / "res", repetitions=1, **kw
    )


def test_a_sweep_runs_seeds_outermost_and_writes_every_record(fakes, tmp_path):
    assert sweep(tmp_path) == 0
    assert [(v, s, focus) for v, s, focus, _ in fakes["train"]] == [
        ("full", 0, True),
        ("no_focus", 0, False),
        ("full", 1, True),
        ("no_focus", 1, False),
    ]
    assert {n for *_, n in fakes["train"]} == {3}  # the demo's three rounds
    runs = sorted(p.name for p in (tmp_path / "res" / "runs").iterdir())
    assert runs == ["full_seed0.json", "full_seed1.json", "no_focus_seed0.json", "no_focus_seed1.json"]
    record = json.loads((tmp_path / "res" / "runs" / "full_seed1.json").read_text())
    assert record["driving_score"] == 86.0
    assert record["calibration"] == {"k_c": 2.0, "k_w": 1.0, "objective": "branch_choice"}
    assert record["collisions_vehicle_per_km"] == 0.5 and record["params_m"] == 7.2
    assert record["machine"] == machine_name()
    # the drives for a paired comparison, and where the run's time went
    assert record["drives"] == [
        {"route_id": f"RouteScenario_{i}", "repetition": i, "traffic_seed": 4000 + i, "score_composed": 86.0}
        for i in range(2)
    ]
    assert set(record["stage_s"]) == {"calibration", "test_drives"}  # the fake training adds no stages
    modes = {
        json.loads(p.read_text())["mode"]: json.loads(p.read_text())["driving_score"]
        for p in (tmp_path / "res" / "mixing").iterdir()
    }
    assert modes == {
        "dynamic_calibrated": 85.0,
        "dynamic_mix_error": 85.0,
        "dynamic_k1": 85.0,
        "tcp": 80.0,
        "control": 80.0,
        "trajectory": 80.0,
    }
    # the mixing copies drive the full model's seed-0 weights with only the mixing changed
    copies = {ckpt.name: (ckpt, mixing) for ckpt, mixing, _ in fakes["evaluate"] if "mixing" in ckpt.parts}
    assert {name: mixing for name, (_, mixing) in copies.items()} == {
        "dynamic_mix_error": "dynamic",
        "dynamic_k1": "dynamic",
        "tcp": "tcp",
        "control": "control",
        "trajectory": "trajectory",
    }
    assert (copies["tcp"][0] / "model.safetensors").read_bytes() == b"weights"
    k1 = load_config(copies["dynamic_k1"][0] / "config.yaml")
    assert (k1.model.k_c, k1.model.k_w) == (1.0, 1.0)
    # every run calibrated by the recipe's objective, the mix_error copy by its own
    assert ("mixing", "mix_error") in fakes["calibrate"]
    assert sum(1 for _, o in fakes["calibrate"] if o == "branch_choice") == 4
    table = (tmp_path / "res" / "ablation.md").read_text()
    assert "| full (the full model) | 2 | 85.5 ± 0.5 | 85.0 / 86.0 |" in table
    assert (tmp_path / "res" / "ablation.png").stat().st_size > 1000
    assert json.loads((tmp_path / "res" / "ablation.json").read_text())["meta"]["repetitions"] == 1
    assert table.startswith(f"Machine: {machine_name()}. ")


def test_an_interrupted_sweep_runs_only_what_has_no_record(fakes, tmp_path):
    sweep(tmp_path)
    (tmp_path / "res" / "runs" / "no_focus_seed1.json").unlink()
    (tmp_path / "res" / "mixing" / "tcp.json").unlink()
    fakes["train"].clear()
    fakes["evaluate"].clear()
    sweep(tmp_path)
    assert [(v, s) for v, s, *_ in fakes["train"]] == [("no_focus", 1)]
    assert [c.name for c, _, _ in fakes["evaluate"]] == ["tcp", "best"]  # a copy, then the run's checkpoint


def test_a_call_with_fewer_variants_or_seeds_keeps_every_row_already_driven(fakes, tmp_path):
    sweep(tmp_path)
    fakes["train"].clear()
    ablate_command(
        variants=["depth1"], seeds=1, out=tmp_path / "out", results=tmp_path / "res", repetitions=1, mixing=False
    )
    assert [(v, s) for v, s, *_ in fakes["train"]] == [("depth1", 0)]
    table = (tmp_path / "res" / "ablation.md").read_text()
    assert "| full (the full model) | 2 | 85.5 ± 0.5 | 85.0 / 86.0 |" in table
    assert "| no_focus (" in table and "| depth1 (decoder depth 1) | 1 | 85.0 | 85.0 |" in table
    assert "| tcp (TCP's fixed mix" in table  # the mixing table kept too
    rows = json.loads((tmp_path / "res" / "ablation.json").read_text())["variants"]
    assert [r["variant"] for r in rows] == ["full", "no_focus", "depth1"]
    (tmp_path / "res" / "runs" / "bigger_seed0.json").write_text(json.dumps({"variant": "bigger", "seed": 0}))
    with pytest.raises(ConfigError, match="bigger_seed0.json: variant 'bigger'"):
        ablate_command(
            variants=["depth1"], seeds=1, out=tmp_path / "out", results=tmp_path / "res", repetitions=1, mixing=False
        )
    (tmp_path / "res" / "runs" / "bigger_seed0.json").write_text('{"variant": "dep')  # cut short
    with pytest.raises(ConfigError, match="bigger_seed0.json: not a JSON record"):
        ablate_command(
            variants=["depth1"], seeds=1, out=tmp_path / "out", results=tmp_path / "res", repetitions=1, mixing=False
        )


def test_bad_arguments_are_named(fakes, tmp_path):
    with pytest.raises(ConfigError, match="--variants: unknown"):
        ablate_command(variants=["full", "bigger"], out=tmp_path, results=tmp_path)
    with pytest.raises(ConfigError, match="--mixing-variant"):
        ablate_command(variants=["no_focus"], out=tmp_path, results=tmp_path)
    with pytest.raises(ConfigError, match="--seeds"):
        ablate_command(seeds=0, out=tmp_path, results=tmp_path)


def test_rows_average_the_seeds_with_their_standard_error():
    records = [
        {
            "variant": "full",
            "seed": s,
            "driving_score": ds,
            "route_completion": 90.0,
            "infraction_penalty": 0.9,
            "collisions_vehicle_per_km": 1.0,
            "red_light_per_km": 0.0,
            "params_m": 7.2,
            "gmacs": 0.1,
            "wall_s": 600.0,
        }
        for s, ds in enumerate([80.0, 84.0, 88.0])
    ]
    (row,) = variant_rows(records)
    assert row["driving_score"] == 84.0 and row["driving_score_se"] == pytest.approx(4.0 / 3**0.5)
    assert row["wall_s"] == 1800.0 and row["seed_scores"] == [80.0, 84.0, 88.0]
    assert mean_and_stderr([5.0]) == (5.0, None)


def test_every_variant_is_a_valid_recipe_change():
    """Variant X is recipe ablation_X: its difference from the paper's recipe, applied over
    another recipe, gives over the paper's recipe the ablation recipe itself."""
    from efficientfuser.config import recipe_names

    assert {f"ablation_{name}" for name in VARIANTS} == {n for n in recipe_names() if n.startswith("ablation_")}
    assert list(VARIANTS)[:4] == ["full", "no_focus", "no_cross_attention", "no_tokens"]
    assert VARIANTS["no_focus"].overrides == ("model.focus_view=false", "agent.focus_camera=false")
    for name, variant in VARIANTS.items():
        load_config("sim_demo", list(variant.overrides))
        over_paper = load_config("paper", [*variant.overrides, f"name=ablation_{name}"])
        assert over_paper == load_config(f"ablation_{name}")


def test_a_mixing_copy_changes_only_its_settings(tmp_path):
    cfg = load_config("sim_demo")
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "model.safetensors").write_bytes(b"w")
    cfg.save(tmp_path / "ckpt" / "config.yaml")
    copy = mixing_checkpoint(tmp_path / "ckpt", tmp_path / "tcp", {"control.mixing": "tcp"})
    changed = load_config(copy / "config.yaml")
    assert changed.control.mixing == "tcp"
    changed.control.mixing = cfg.control.mixing
    assert changed.to_dict() == cfg.to_dict()


def run_record(variant: str = "full", seed: int = 0, **change) -> dict:
    record = {
        "variant": variant,
        "seed": seed,
        **{k: v for k, v in fake_summary(85.0).items() if k != "infractions_per_km_pooled"},
        "collisions_vehicle_per_km": 0.5,
        "red_light_per_km": 0.0,
        "params_m": 7.2,
        "gmacs": 0.1,
        "checkpoint": f"runs/{variant}/seed{seed}/best",
        "wall_s": 60.0,
        "machine": "a test",
    }
    return {**record, **change}


def results_with(tmp_path: Path, runs: dict[str, object], mixing: dict[str, object] = {}) -> Sweep:  # noqa: B006
    for folder, records in (("runs", runs), ("mixing", mixing)):
        (tmp_path / folder).mkdir(parents=True, exist_ok=True)
        for name, record in records.items():
            (tmp_path / folder / f"{name}.json").write_text(json.dumps(record))
    return Sweep("sim_demo", [], tmp_path, tmp_path, 1)


def test_valid_records_make_the_tables_and_a_stray_name_is_left_out_with_a_warning(tmp_path, capsys):
    sweep = results_with(tmp_path, {"full_seed0": run_record(), "full_seed0 copy": run_record()})
    assert [(r["variant"], r["seed"]) for r in finished_records(sweep)] == [("full", 0)]
    assert "full_seed0 copy.json: not named <variant>_seed<k>.json" in capsys.readouterr().err


@pytest.mark.parametrize(
    "name, record, message",
    [
        ("full_seed0", None, "full_seed0.json: not a record (a JSON object), got NoneType"),
        ("full_seed0", [run_record()], "full_seed0.json: not a record (a JSON object), got list"),
        ("full_seed0", {k: v for k, v in run_record().items() if k != "seed"}, "full_seed0.json: no 'seed'"),
        ("full_seed0", run_record(driving_score="85"), "full_seed0.json: driving_score must be a number"),
        ("full_seed0", run_record(variant=["full"]), "full_seed0.json: variant ['full'] is not one of"),
        ("full_seed1", run_record(seed=0), "full_seed1.json: seed 0 is not the 1 its file name says"),
        ("full_seed0", run_record("no_focus"), "full_seed0.json: variant 'no_focus' is not the 'full'"),
        ("full_seed0", run_record(seed=False), "full_seed0.json: seed False is not the 0"),
        ("full_seed0", run_record(driving_score=float("nan")), "driving_score must be a number in [0.0, 100.0]"),
        ("full_seed0", run_record(route_completion=-1e9), "route_completion must be a number in [0.0, 100.0]"),
        ("full_seed0", run_record(routes=0), "full_seed0.json: routes must be a whole number >= 1"),
        ("full_seed0", run_record(checkpoint=None), "full_seed0.json: checkpoint must be a string"),
    ],
)
def test_a_malformed_run_record_is_refused_naming_its_file_and_field(tmp_path, name, record, message):
    sweep = results_with(tmp_path, {name: record})
    with pytest.raises(ConfigError, match=re.escape(message)):
        finished_records(sweep)


def test_a_copied_record_is_not_a_second_seed(tmp_path):
    copy = run_record(seed=1, checkpoint=run_record()["checkpoint"])  # copied, its seed edited
    sweep = results_with(tmp_path, {"full_seed0": run_record(), "full_seed1": copy})
    with pytest.raises(ConfigError, match=r"full_seed1.json: checkpoint .* is also full_seed0.json's"):
        finished_records(sweep)


def mixing_record(mode: str, **change) -> dict:
    return {"mode": mode, "what": MIXING_MODES[mode].what, "variant": "full", **run_record(), **change}


@pytest.mark.parametrize(
    "records, message",
    [
        ({"tcp": {k: v for k, v in mixing_record("tcp").items() if k != "variant"}}, "tcp.json: variant None"),
        ({"tcp": mixing_record("control")}, "tcp.json: mode 'control' is not the 'tcp' its file name says"),
        ({"tcp": mixing_record("tcp", what=3)}, "tcp.json: what must be a string"),
        ({"tcp": mixing_record("tcp", driving_score_stderr=-1)}, "tcp.json: driving_score_stderr must be"),
        (
            {"tcp": mixing_record("tcp"), "control": mixing_record("control", variant="depth1")},
            "control.json: variant 'depth1' is not the 'full' of the other modes",
        ),
    ],
)
def test_a_malformed_mixing_record_is_refused_naming_its_file_and_field(tmp_path, records, message):
    sweep = results_with(tmp_path, {}, records)
    with pytest.raises(ConfigError, match=re.escape(message)):
        finished_mixing(sweep)
    assert finished_mixing(results_with(tmp_path / "ok", {}, {"tcp": mixing_record("tcp")})).keys() == {"tcp"}


def test_a_resumed_sweep_refuses_a_record_that_is_not_its_own(fakes, tmp_path):
    runs = tmp_path / "res" / "runs"
    runs.mkdir(parents=True)
    (runs / "full_seed0.json").write_text(json.dumps(run_record("full", 1)))
    with pytest.raises(ConfigError, match=re.escape("full_seed0.json: seed 1 is not the 0")):
        sweep(tmp_path)
    assert fakes["train"] == []


def test_the_shared_drives_link_is_renamed_into_place(tmp_path, monkeypatch):
    from efficientfuser import ablate_runs

    target, other = tmp_path / "expert", tmp_path / "other"
    target.mkdir()
    other.mkdir()
    link = tmp_path / "run" / "data" / "expert"
    ablate_runs.link_shared(link, target)
    assert link.is_symlink() and link.resolve() == target.resolve()
    # a link that is there already is replaced by a rename, never removed first: a worker of the
    # same machine setting it up at the same moment neither misses it nor finds it in its way
    link.unlink()
    link.symlink_to(other, target_is_directory=True)
    ablate_runs.link_shared(link, target)
    assert link.resolve() == target.resolve() and sorted(p.name for p in link.parent.iterdir()) == ["expert"]
    real = tmp_path / "adopted" / "data" / "expert"
    real.mkdir(parents=True)
    ablate_runs.link_shared(real, target)  # a real folder (a demo run adopted) stays
    assert real.is_dir() and not real.is_symlink()
