"""A stopped ``evaluate`` keeps the drives it finished, and a rerun goes on from them to the
results file an uninterrupted run writes; a stopped command stops its worker processes, and
the workers die with their parent. The stops are made deterministic: the command signals
itself right after its k-th drive is recorded."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import efficientfuser.sim.evaluation as evaluation
from efficientfuser.eval.records import without_fields
from efficientfuser.sim.drives import DriveLog, drives_folder
from efficientfuser.sim.evaluation import evaluate

ROUTES = 4  # sim-short's first routes, driven blind by the baseline: a fraction of a second each
WALL_CLOCK = ("duration_system",)
ROOT = Path(__file__).resolve().parents[1]
RUN_ROUTE = evaluation._run_route


def _strip(value):
    return without_fields(value, WALL_CLOCK)


def _results(path: Path) -> dict:
    return _strip(json.loads(path.read_text()))


def _evaluate(out: Path, workers: int = 1) -> dict:
    return evaluate("baseline", "sim-short", out, workers=workers, progress=False, limit=ROUTES)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("whole") / "results.json"
    _evaluate(out)
    assert not drives_folder(out).exists()  # nothing left once the results file is written
    return _results(out)


def _counting_routes(monkeypatch, stop_after: int | None = None) -> list[str]:
    driven: list[str] = []

    def counted(route):
        if stop_after is not None and len(driven) == stop_after:
            raise KeyboardInterrupt
        driven.append(route.route_id)
        return RUN_ROUTE(route)

    monkeypatch.setattr(evaluation, "_run_route", counted)
    return driven


def test_a_stopped_evaluate_keeps_its_drives_and_a_rerun_ends_as_an_uninterrupted_run(
    tmp_path, monkeypatch, uninterrupted
):
    out = tmp_path / "results.json"
    first = _counting_routes(monkeypatch, stop_after=2)
    with pytest.raises(KeyboardInterrupt):
        _evaluate(out)
    assert not out.exists() and len(first) == 2
    assert sorted(p.name for p in drives_folder(out).glob("0*.json")) == ["00000.json", "00001.json"]
    again = _counting_routes(monkeypatch)
    summary = _evaluate(out)
    assert again == [r["route_id"] for r in uninterrupted["_checkpoint"]["records"][2:]]  # only the rest
    assert _results(out) == uninterrupted and summary["routes"] == ROUTES
    assert not drives_folder(out).exists()


def test_drives_of_another_evaluation_are_discarded_with_a_warning(tmp_path, monkeypatch, capsys):
    out = tmp_path / "results.json"
    _counting_routes(monkeypatch, stop_after=1)
    with pytest.raises(KeyboardInterrupt):
        evaluate("baseline", "sim-short", out, progress=False, limit=2)
    driven = _counting_routes(monkeypatch)
    _evaluate(out)  # other routes: another evaluation
    assert len(driven) == ROUTES
    assert "drives of another evaluation; discarded" in capsys.readouterr().err


def test_sigterm_stops_evaluate_keeping_its_drives_and_the_rerun_goes_on(tmp_path, monkeypatch, uninterrupted):
    if signal.getsignal(signal.SIGTERM) != signal.SIG_DFL:
        pytest.skip("SIGTERM is handled here by someone else")
    out, keep = tmp_path / "results.json", DriveLog.keep

    def keep_then_stop(self, position, record):
        keep(self, position, record)
        if position == 1:
            os.kill(os.getpid(), signal.SIGTERM)  # as `kill` would, right after the second drive

    monkeypatch.setattr(DriveLog, "keep", keep_then_stop)
    with pytest.raises(SystemExit) as stopped:
        _evaluate(out)
    assert stopped.value.code == 128 + signal.SIGTERM and not out.exists()
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the handler was the command's only
    monkeypatch.setattr(DriveLog, "keep", keep)
    _evaluate(out)
    assert _results(out) == uninterrupted


# a command on two workers, each of which blocks for ever in its second route (only a signal
# ends it); it signals itself (sys.argv[2]) once both workers have answered their first route
POOL_CHILD = """
import json, multiprocessing, os, signal, sys, threading
from pathlib import Path
from efficientfuser.sim.pool import map_routes

START = []

def setup(barrier):
    START.append(barrier)

def pid(route):
    if not START:
        threading.Event().wait()
    START.pop().wait()  # a worker's first route: both workers are up before either answers
    return os.getpid()

if __name__ == "__main__":  # the workers, spawned, import this file too
    pids, both = set(), multiprocessing.get_context("spawn").Barrier(2)
    for worker in map_routes(pid, list(range(100)), setup, both, 2, "test", False, ordered=False):
        pids.add(worker)
        if len(pids) == 2:
            Path(sys.argv[1]).write_text(json.dumps(sorted(pids)))
            os.kill(os.getpid(), getattr(signal, sys.argv[2]))
"""


def _run_pool(tmp_path: Path, how: str) -> tuple[int, list[int]]:
    """The exit status of :data:`POOL_CHILD` stopped by signal ``how``, and its workers' ids."""
    script, pids = tmp_path / "pool_child.py", tmp_path / "pids.json"
    script.write_text(textwrap.dedent(POOL_CHILD))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    with (tmp_path / "child.log").open("w") as log:  # not a pipe: an orphan would hold it open
        argv = [sys.executable, str(script), str(pids), how]
        done = subprocess.run(argv, env=env, stdout=log, stderr=log, timeout=60)
    return done.returncode, json.loads(pids.read_text())


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped by its new parent, does not)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: ask the kernel
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True
    return "\nState:\tZ" not in status


def _orphans(workers: list[int], wait_s: float = 0.0) -> list[int]:
    """The workers still running (after up to ``wait_s`` for them to go); each is ended here."""
    deadline = time.monotonic() + wait_s
    while any(map(_alive, workers)) and time.monotonic() < deadline:
        time.sleep(0.05)
    alive = list(filter(_alive, workers))
    for pid in alive:
        os.kill(pid, signal.SIGKILL)
    return alive


def test_sigterm_stops_the_workers_before_the_command_ends(tmp_path):
    status, workers = _run_pool(tmp_path, "SIGTERM")
    assert status == 128 + signal.SIGTERM and len(workers) == 2, (tmp_path / "child.log").read_text()
    assert _orphans(workers) == []  # terminated and joined before the command exited


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the kernel's parent-death signal is Linux's")
def test_workers_die_with_a_parent_killed_outright(tmp_path):
    status, workers = _run_pool(tmp_path, "SIGKILL")  # no clean-up there: the kernel's signal stops them
    assert status == -signal.SIGKILL and len(workers) == 2
    assert _orphans(workers, wait_s=10.0) == []  # signalled as the parent dies, they exit at once
