"""Bad flags are one line naming the flag, exit status 2, before anything is made or written:
every count, fraction and size of every command has a declared range (efficientfuser/
cli_checks.py), and the errors of writing name the file the user asked for."""

from __future__ import annotations

import errno
import functools
import inspect
import pathlib
import typing
from pathlib import Path

import pytest

from efficientfuser import atomic, cli, cli_checks
from efficientfuser.config import Config, ConfigError, load_config
from efficientfuser.data.check import check_dataset
from efficientfuser.data.errors import DataError
from efficientfuser.data.roots import data_roots
from efficientfuser.data.synthetic import make_synthetic_dataset

# carla-eval's six paths: checkpoint, CARLA, leaderboard, routes, scenarios, output
CARLA = ["carla-eval", "c", "carla", "leaderboard", "r.xml", "s.json", "o"]
CALIBRATE = ["calibrate-mixing", "--checkpoint", "c", "--data", "DATA"]

# (command line, a fragment of its one error line); DATA stands for a small dataset
CASES = [
    (["ablate", "--repetitions", "-1"], "--repetitions: must be >= 0 (0: the recipe's demo.repetitions), got -1"),
    (["ablate", "--seeds", "0"], "--seeds: must be >= 1, got 0"),
    (["evaluate", "--repetitions", "0"], "--repetitions: must be >= 1, got 0"),
    (["evaluate", "--repetitions", "-1"], "--repetitions: must be >= 1, got -1"),
    (["evaluate", "--workers", "-1"], "--workers: must be >= 1, got -1"),
    (["evaluate", "--limit", "-1"], "--limit: must be >= 0"),
    (
        ["evaluate", "--suite", "bogus"],
        "--suite: must be one of sim-short, sim-long, val-short, test-short, test-long, got 'bogus'",
    ),
    (["evaluate", "--backend", "tensorrt"], "--backend: must be one of torch, onnx, got 'tensorrt'"),
    (["collect", "--episodes", "-1"], "--episodes: must be >= 0, got -1"),
    (["collect", "--episodes", "0", "--waiting-episodes", "0"], "--episodes + --waiting-episodes: must be >= 1"),
    (["collect", "--waiting-episodes", "-5"], "--waiting-episodes: must be >= 0, got -5"),
    (["collect", "--noise-fraction", "2"], "--noise-fraction: must be 0 to 1, got 2.0"),
    (["collect", "--noise-fraction", "nan"], "--noise-fraction: must be finite, got nan"),
    (["collect", "--noise-fraction=-inf"], "--noise-fraction: must be finite, got -inf"),
    (["collect", "--seed", "-1"], "--seed: must be >= 0, got -1"),
    (["collect", "--workers", "0"], "--workers: must be >= 1, got 0"),
    (["interventions", "--checkpoint", "c", "--episodes", "-1"], "--episodes: must be >= 0, got -1"),
    (["interventions", "--checkpoint", "c", "--episodes", "0", "--waiting-episodes", "0"], "must be >= 1 in all"),
    (["interventions", "--checkpoint", "c", "--backend", "tensorrt"], "--backend: must be one of torch, onnx"),
    (["interventions", "--checkpoint", "c", "--route-block", "-1"], "--route-block: must be >= 0, got -1"),
    (["interventions", "--checkpoint", "c", "--workers", "-1"], "--workers: must be >= 1, got -1"),
    (["data", "throughput", "DATA", "--batches", "0"], "--batches: must be >= 1, got 0"),
    (["data", "throughput", "DATA", "--batch-size", "0"], "--batch-size: must be >= 1, got 0"),
    (["data", "throughput", "DATA", "--workers", "-1"], "--workers: must be >= 0 (0: in the main process), got -1"),
    (["data", "throughput", "DATA", "--step", "--device", "bogus"], "--device: must be a device such as cpu, cuda"),
    (["data", "inspect", "DATA", "--index", "-1"], "--index: must be >= 0, got -1"),
    (["data", "inspect", "DATA", "--index", "99999"], "--index: sample index 99999 out of range"),
    (["bench", "--runs", "-1"], "--runs: must be >= 1, got -1"),
    (["bench", "--burst", "0"], "--burst: must be >= 1, got 0"),
    (["bench", "--warmup", "-1"], "--warmup: must be >= 0, got -1"),
    (["bench", "--sweep", "--batches", "1", "0"], "--batches: must be >= 1, got 0"),
    (["bench", "--sweep", "--min-seconds", "nan"], "--min-seconds: must be finite, got nan"),
    (["train", "--data", "DATA", "--devices", "0"], "--devices: must be >= 1, got 0"),
    (["train", "--data", "DATA", "--num-nodes", "0"], "--num-nodes: must be >= 1, got 0"),
    (["train", "--data", "DATA", "--accelerator", "tpu9"], "--accelerator: must be one of auto, cpu, cuda"),
    ([*CALIBRATE, "--batch-size", "0"], "--batch-size: must be >= 1, got 0"),
    ([*CALIBRATE, "--objective", "x"], "--objective: must be one of branch_choice"),
    (["attention", "--index", "-1"], "--index: must be >= 0, got -1"),
    (["attention", "--speed", "nan"], "--speed: must be finite, got nan"),
    (["attention", "--target-x", "inf"], "--target-x: must be finite, got inf"),
    (["attention", "--command", "9"], "--command: must be one of -1, 1, 2, 3, 4, 5, 6, got 9"),
    (["attention", "--layer", "-1"], "--layer: must be >= 0, got -1"),
    (["sim", "render", "--route", "-1"], "--route: must be >= 0, got -1"),
    (["sim", "render", "--every", "0"], "--every: must be >= 1, got 0"),
    (["sim", "render", "--suite", "bogus"], "--suite: must be one of sim-short, sim-long"),
    ([*CARLA, "--servers", "0"], "--servers: must be >= 1, got 0"),
    ([*CARLA, "--base-port", "70000"], "--base-port: must be 1 to 65535, got 70000"),
    ([*CARLA, "--gpus", "0", "-1"], "--gpus: must be >= 0, got -1"),
    ([*CARLA, "--server-wait", "0"], "--server-wait: must be > 0, got 0.0"),
    ([*CARLA, "--max-restarts", "-1"], "--max-restarts: must be >= 0, got -1"),
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "d"
    make_synthetic_dataset(root, 1, 12, Config())
    return root


def refused(capsys, argv: list[str]) -> str:
    """Run the CLI: exit status 2 and one line on stderr, ``error: ...``; returns the line."""
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.mark.parametrize("argv,fragment", CASES, ids=[" ".join(a[:2] + a[-2:]) for a, _ in CASES])
def test_a_bad_flag_is_one_line_and_nothing_is_written(argv, fragment, capsys, dataset, tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)  # every default output (outputs/..., runs/...) lands here
    argv = [str(dataset) if a == "DATA" else a for a in argv]
    if argv[0] in ("collect", "interventions", "evaluate", "train", "ablate", "sim"):
        argv += ["--out", str(work / "out" / ("r.json" if argv[0] == "evaluate" else ""))]
    assert fragment in refused(capsys, argv)
    assert list(work.iterdir()) == [], "a refused command wrote something"


@pytest.mark.parametrize(
    "argv,fragment",
    [
        (["collect", "--episodes", "x"], "error: efficientfuser collect: argument --episodes: invalid int value: 'x'"),
        (["collect", "--bogus"], "unrecognized arguments: --bogus"),
        (["data", "inspect"], "error: efficientfuser data inspect: the following arguments are required: path"),
    ],
)
def test_a_flag_the_parser_refuses_is_one_line_too(argv, fragment, capsys):
    with pytest.raises(SystemExit) as done:
        cli.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert done.value.code == 2 and len(err) == 1 and fragment in err[0], err


def test_an_absent_accelerator_is_refused_before_a_run_folder_is_made(capsys, dataset, tmp_path, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    argv = ["train", "--data", str(dataset), "--accelerator", "cuda", "--out", str(tmp_path / "run")]
    assert "--accelerator: no cuda device on this machine" in refused(capsys, argv)
    assert not (tmp_path / "run").exists()
    argv = ["data", "throughput", str(dataset), "--step", "--device", "cuda:1"]
    assert "--device: no cuda:1 device on this machine" in refused(capsys, argv)


def _number_parameters(name: str) -> dict[str, typing.Any]:
    """A command's int and float parameters (an options dataclass's fields included)."""
    func = cli._load(cli.COMMANDS[name])
    params = {}
    hints = typing.get_type_hints(func)
    for param in inspect.signature(func).parameters.values():
        options = cli._options_class(hints.get(param.name))
        if options is None:
            params[param.name] = (hints.get(param.name), param.default)
        else:
            field_hints = typing.get_type_hints(options)
            params.update({p.name: (field_hints[p.name], p.default) for p in cli._options_fields(options)})
    numbers = (int, float, list[int], list[float], typing.Optional[int], typing.Optional[float])
    return {k: v for k, v in params.items() if v[0] in numbers}


@pytest.mark.parametrize("name", sorted(cli.COMMANDS))
def test_every_number_flag_of_every_command_has_a_declared_range(name):
    assert name in cli_checks.FLAGS, f"{name}: no entry in cli_checks.FLAGS"
    numbers = _number_parameters(name)
    missing = sorted(set(numbers) - set(cli_checks.FLAGS[name]))
    assert not missing, f"{name}: no range declared for {missing}"
    # the table names real flags, and each default is within its range
    stale = sorted(set(cli_checks.FLAGS[name]) - _all_fields(cli._load(cli.COMMANDS[name])))
    assert not stale, f"{name}: cli_checks.FLAGS names no such flag {stale}"
    for flag, (_, default) in numbers.items():
        if default is not inspect.Parameter.empty and default is not None:
            assert cli_checks.value_problem(cli_checks.FLAGS[name][flag], default) is None, (flag, default)


def _all_fields(func) -> set[str]:
    hints = typing.get_type_hints(func)
    out = set()
    for param in inspect.signature(func).parameters.values():
        options = cli._options_class(hints.get(param.name))
        out |= {p.name for p in cli._options_fields(options)} if options else {param.name}
    return out


def test_the_flag_attention_command_reaches_its_function(monkeypatch):
    """A command's flag named like the parser's own (``--command``) is passed on, not dropped."""
    import efficientfuser.eval.attention as attention

    seen = {}
    real = attention.attention_command

    @functools.wraps(real)
    def recording(**kwargs):
        seen.update(kwargs)
        return 0

    monkeypatch.setattr(attention, "attention_command", recording)
    assert cli.main(["attention", "--command", "1"]) == 0
    assert seen["command"] == 1


# ------------------------------------------------------------------------------ write errors
def test_a_write_error_naming_no_file_names_the_commands_output(capsys, tmp_path, monkeypatch):
    import efficientfuser.sim.commands as commands

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(commands, "collect_expert_drives", full)
    line = refused(capsys, ["collect", "--out", str(tmp_path / "data")])
    assert line == f"error: {tmp_path / 'data'} (the output of collect): No space left on device"


def test_another_os_error_naming_no_file_keeps_its_traceback(tmp_path, monkeypatch):
    import efficientfuser.sim.commands as commands

    def broken(*args, **kwargs):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(commands, "collect_expert_drives", broken)
    with pytest.raises(OSError, match="Input/output"):
        cli.main(["collect", "--out", str(tmp_path / "data")])


@pytest.mark.parametrize(
    "error", [PermissionError(errno.EACCES, "Permission denied"), OSError(errno.EFBIG, "File too large")]
)
def test_an_atomic_write_error_names_the_target_not_its_temporary_file(error, tmp_path, monkeypatch):
    target = tmp_path / "results.json"

    def failing(self, data):
        error.filename = str(self) if isinstance(error, PermissionError) else None
        raise error

    monkeypatch.setattr(pathlib.Path, "write_bytes", failing)
    with pytest.raises(OSError) as caught:
        atomic.write_text(target, "{}")
    assert caught.value.filename == str(target) and ".tmp" not in str(caught.value)


def test_a_config_write_error_through_the_cli_is_one_line_naming_the_file(capsys, tmp_path, monkeypatch):
    import efficientfuser.sim.commands as commands

    target = tmp_path / "out" / "config.yaml"
    monkeypatch.setattr(commands, "collect_expert_drives", lambda *a, **k: Config().save(target))
    monkeypatch.setattr(
        pathlib.Path, "write_bytes", lambda self, data: (_ for _ in ()).throw(OSError(errno.EFBIG, "File too large"))
    )
    assert refused(capsys, ["collect", "--out", str(tmp_path / "out")]) == f"error: {target}: File too large"


# ------------------------------------------------------------------------------------ wording
@pytest.mark.parametrize(
    "overrides,blamed",
    [
        (["train.lr=abc"], "--set train.lr=abc: must be a number, got 'abc'"),
        (["data.bogus=1"], "--set data.bogus=1: unknown field"),
        (["train={lr: abc}"], "--set train={lr: abc}: train.lr: must be a number"),
        (["train.epochs.x=1"], "--set train.epochs.x=1: train.epochs.x: epochs is not a section"),
        (["demo.episodes=0", "demo.waiting_episodes=0"], "--set demo.episodes=0: the demo needs expert drives"),
    ],
)
def test_a_bad_set_value_is_blamed_on_the_set_not_the_recipe(overrides, blamed):
    with pytest.raises(ConfigError) as caught:
        load_config("cpu_tiny", overrides)
    assert str(caught.value) == blamed or str(caught.value).startswith(blamed)
    assert "cpu_tiny.yaml" not in str(caught.value)


def test_a_bad_recipe_field_is_still_blamed_on_the_recipe(tmp_path):
    recipe = tmp_path / "mine.yaml"
    recipe.write_text("train:\n  lr: abc\n")
    with pytest.raises(ConfigError, match=f"^{recipe}: train.lr: must be a number"):
        load_config(recipe, ["train.epochs=2"])


def test_a_file_given_as_a_dataset_is_called_a_file_not_missing(tmp_path, capsys):
    not_a_folder = tmp_path / "passwd"
    not_a_folder.write_text("root:x:0:0\n")
    with pytest.raises(DataError, match="is a file, not a dataset folder"):
        data_roots(not_a_folder)
    report = check_dataset(not_a_folder, Config())
    assert [str(p) for p in report.problems] == [
        f"{not_a_folder}: is a file, not a dataset folder (of route folders) or a packed_data.npy"
    ]
    assert "error: " + str(not_a_folder) + ": is a file" in refused(capsys, ["data", "inspect", str(not_a_folder)])
    missing = tmp_path / "nothing"
    assert "no such" in str(check_dataset(missing, Config()).problems[0])
