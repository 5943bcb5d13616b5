"""Output folders of ``train``, ``ablate`` and ``demo``: a run is never replaced unasked, one
job at a time writes a folder, a resume keeps its run's recipe, a stopped run says so in its
exit status, and a failed write is named and never leaves the exported weights ahead of the
resume point. docs/reliability.md lists these promises."""

from __future__ import annotations

import errno
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from efficientfuser.cli import main
from efficientfuser.run_lock import LOCK_FILE, folder_lock
from tests.test_faults import data, refused, train_args  # noqa: F401 (data: the fixture, shared)

ROOT = Path(__file__).resolve().parents[1]
ONE_STEP = ["train.epochs=1", "train.batch_size=8"]  # 8 samples: one step an epoch


@pytest.fixture(scope="module")
def finished(tmp_path_factory, data) -> Path:
    """A finished one-epoch run (copied by each test that changes it)."""
    out = tmp_path_factory.mktemp("runs") / "run"
    assert main([str(a) for a in train_args(data, out, *ONE_STEP)]) == 0
    return out


def _copy(run: Path, to: Path) -> Path:
    import shutil

    return Path(shutil.copytree(run, to))


def test_a_finished_run_is_refused_unless_resumed_or_overwritten(tmp_path, capsys, data, finished):
    out = _copy(finished, tmp_path / "run")
    weights = (out / "last" / "model.safetensors").read_bytes()
    point = (out / "checkpoints" / "last.ckpt").read_bytes()
    line = refused(capsys, train_args(data, out, *ONE_STEP), f"--out {out}", "--resume", "--overwrite")
    assert "holds a run already" in line
    assert (out / "last" / "model.safetensors").read_bytes() == weights
    assert (out / "checkpoints" / "last.ckpt").read_bytes() == point
    refused(capsys, [*train_args(data, out, *ONE_STEP), "--overwrite", "--resume", out / "x.ckpt"], "--overwrite")
    assert main([str(a) for a in train_args(data, out, *ONE_STEP, "train.lr=1e-3", "--overwrite")]) == 0
    assert yaml.safe_load((out / "config.yaml").read_text())["train"]["lr"] == 1e-3


def _holder(folder: Path) -> subprocess.Popen:
    """Another process holding ``folder``'s lock until its stdin closes (it says when it holds)."""
    code = (
        "import sys\nfrom efficientfuser.run_lock import folder_lock\n"
        f"with folder_lock({str(folder)!r}):\n    print('held', flush=True)\n    sys.stdin.read()\n"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert child.stdout.readline().strip() == "held"
    return child


def test_a_folder_another_job_writes_is_refused_naming_it(tmp_path, capsys, data):
    out = tmp_path / "busy"
    child = _holder(out)
    try:
        line = refused(capsys, train_args(data, out, *ONE_STEP), str(out), f"pid {child.pid}")
        assert "in use by another job" in line
        assert not (out / "config.yaml").exists()
        refused(capsys, ["ablate", "--out", out, "--results", tmp_path / "results"], str(out), f"pid {child.pid}")
        refused(capsys, ["demo", "--out", out], str(out), f"pid {child.pid}")
    finally:
        child.stdin.close()
        child.wait()
    # released with its holder (here by its exit), and re-entrant within one process
    with folder_lock(out), folder_lock(out):
        assert (out / LOCK_FILE).exists()


def test_a_resume_keeps_the_runs_recipe_and_refuses_other_settings(tmp_path, capsys, data, finished):
    out = _copy(finished, tmp_path / "run")
    point = out / "checkpoints" / "last.ckpt"
    recipe = (out / "config.yaml").read_text()
    line = refused(
        capsys,
        train_args(data, out, "train.epochs=2", "train.batch_size=4", "train.lr=1e-3", "--resume", point),
        "train.batch_size",
        "train.lr",
        "train.epochs",
    )
    assert "may change only" in line and (out / "config.yaml").read_text() == recipe
    assert main([str(a) for a in train_args(data, out, "train.epochs=2", "train.batch_size=8", "--resume", point)]) == 0
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["train"]["epochs"] == 2 and saved["train"]["batch_size"] == 8
    assert torch.load(point, weights_only=True)["epoch"] == 1  # the second epoch ran


@pytest.mark.slow
@pytest.mark.parametrize("signal_name, status", [("SIGTERM", 143), ("SIGINT", 130)])
def test_a_stopped_training_exits_with_its_signals_status(tmp_path, data, signal_name, status):
    out = tmp_path / "run"
    # 2 steps an epoch, a resume point every step; the signal comes after step 3 (mid-epoch)
    settings = ["train.epochs=3", "train.batch_size=4", "train.checkpoint_every_steps=1"]
    args = [str(a) for a in train_args(data, out, *settings)]
    child = subprocess.run(
        [sys.executable, "-m", "tests.fakes.signalled_training", signal_name, "3", *args],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert child.returncode == status, child.stderr[-2000:]
    assert f"continue with --resume {out / 'checkpoints' / 'last.ckpt'}" in child.stderr
    assert torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)["global_step"] == 3


def test_a_failed_resume_point_is_named_and_keeps_the_weights_behind_it(tmp_path, capsys, data, monkeypatch):
    import efficientfuser.train.resume as resume

    saves = []

    def save_once(obj, path):  # the second resume point hits a file-size limit
        saves.append(path)
        if len(saves) == 2:
            raise OSError(errno.EFBIG, "File too large")
        return torch.serialization.save(obj, path)

    monkeypatch.setattr(resume.torch, "save", save_once)
    out = tmp_path / "run"
    point = out / "checkpoints" / "last.ckpt"
    line = refused(capsys, train_args(data, out, "train.epochs=2", "train.batch_size=8"), str(point), "File too large")
    assert "last/ and best/ were not updated" in line
    state = torch.load(point, weights_only=True)
    assert state["epoch"] == 0  # the first epoch's point
    from safetensors.torch import load_file

    for name in ("last", "best"):
        exported = load_file(out / name / "model.safetensors")
        for key, value in exported.items():
            assert torch.equal(value, state["state_dict"][f"model.{key}"]), (name, key)
