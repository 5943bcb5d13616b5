"""The watcher of ``carla-eval``'s shards: each shard's CARLA server and leaderboard evaluator
started, watched, stopped and restarted (:class:`Runner`), over processes a launcher starts (so
that tests run without CARLA). Used by the local command (:mod:`.leaderboard_run`) and by each
shard's task on a Ray cluster (:mod:`.leaderboard_cluster`)."""

from __future__ import annotations

import os
import shlex
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Protocol

from efficientfuser.agents.carla_plan import (
    CarlaEvalOptions,
    EvalPlan,
    Shard,
    done_count,
    mtime,
    read_progress,
    shard_finished,
)

# ----------------------------------------------------------------------------------------------
# processes (injectable, so that tests run without CARLA)


class Process(Protocol):
    pid: int

    def poll(self) -> Optional[int]: ...

    def stop(self, timeout: float = 10.0) -> None: ...


class Launcher(Protocol):
    def __call__(self, argv: list[str], env: dict[str, str], log: Path, cwd: Path) -> Process: ...


class PopenProcess:
    """A child started in its own session, so that stopping it stops what it started (the
    CarlaUE4.sh script runs the engine binary as a child)."""

    def __init__(self, argv: list[str], env: dict[str, str], log: Path, cwd: Path):
        log.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(log, "ab")
        self._log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} $ {shlex.join(argv)}\n".encode())
        self._log.flush()
        self.popen = subprocess.Popen(
            argv,
            env=env,
            cwd=str(cwd),
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.pid = self.popen.pid

    def poll(self) -> Optional[int]:
        return self.popen.poll()

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.pid, sig)  # the group this child leads (start_new_session)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self, timeout: float = 10.0) -> None:
        if self.popen.poll() is None:
            self._signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                self.popen.wait()
        else:
            self._signal(signal.SIGKILL)  # what the child left behind in its group
        self._log.close()


def popen_launcher(argv: list[str], env: dict[str, str], log: Path, cwd: Path) -> Process:
    return PopenProcess(argv, env, log, cwd)


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something listens on ``host:port`` (a started CARLA server does)."""
    try:
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except OSError:
        return False


def _sleep(seconds: float) -> None:  # tests replace it
    time.sleep(seconds)


# ----------------------------------------------------------------------------------------------
# running


@dataclass
class ShardState:
    shard: Shard
    status: str = "pending"  # pending | starting | running | done | failed
    server: Optional[Process] = None
    evaluator: Optional[Process] = None
    since: float = 0.0  # when the current phase began (monotonic clock)
    resume: bool = False
    failures: int = 0  # failures in a row without a new finished route
    done_at_start: int = 0
    last_change: float = 0.0
    last_mtime: float = 0.0
    server_starts: int = 0
    evaluator_starts: int = 0
    messages: list[str] = field(default_factory=list)


class Runner:
    """Runs every shard to the end: start the server, wait for its port, start the evaluator,
    watch both, restart and resume on failure."""

    def __init__(
        self,
        plan: EvalPlan,
        launcher: Optional[Launcher] = None,
        ready: Optional[Callable[[int], bool]] = None,
        sleep: Optional[Callable[[float], None]] = None,
        clock: Optional[Callable[[], float]] = None,
        server_wait: float = 120.0,
        settle: float = 10.0,
        poll_interval: float = 5.0,
        stall_timeout: float = 7200.0,
        max_restarts: int = 3,
        log: Callable[[str], None] = print,
    ):
        self.plan = plan
        # looked up now, not at definition, so that tests can replace the module's functions
        self.launcher = launcher or popen_launcher
        self.ready = ready or port_open
        self.sleep = sleep or _sleep
        self.clock = clock or time.monotonic
        self.server_wait, self.settle, self.poll_interval = server_wait, settle, poll_interval
        self.stall_timeout, self.max_restarts = stall_timeout, max_restarts
        self.log = log

    @classmethod
    def from_options(cls, plan: EvalPlan, o: CarlaEvalOptions, log: Callable[[str], None] = print) -> Runner:
        """A runner with the waits, limits and restarts of ``o``."""
        return cls(
            plan,
            server_wait=o.server_wait,
            settle=o.settle,
            poll_interval=o.poll_interval,
            stall_timeout=o.stall_timeout,
            max_restarts=o.max_restarts,
            log=log,
        )

    def run(self, resume: bool) -> list[ShardState]:
        states = [ShardState(s) for s in self.plan.shards]
        try:
            for st in states:
                if resume and shard_finished(st.shard, self.plan.repetitions):
                    st.status = "done"
                    self.log(f"[shard {st.shard.index}] already finished ({st.shard.results_file.name})")
                    continue
                st.resume = resume and st.shard.results_file.exists()
                self._start_server(st)
            while any(st.status in ("starting", "running") for st in states):
                for st in states:
                    self._watch(st)
                if any(st.status in ("starting", "running") for st in states):
                    self.sleep(self.poll_interval)
        finally:
            for st in states:
                self._stop(st)
        return states

    # --------------------------------------------------------------------------------------
    def _start_server(self, st: ShardState) -> None:
        shard = st.shard
        if self.plan.evaluator_starts_server:  # Bench2Drive's evaluator runs its own
            self._start_evaluator(st)
            return
        argv = self.plan.server_command(shard)
        self.log(f"[shard {shard.index}] server on port {shard.port}: {shlex.join(argv)}")
        st.server = self.launcher(argv, self.plan.server_env(shard), shard.server_log, self.plan.carla_root)
        st.server_starts += 1
        st.status, st.since = "starting", self.clock()

    def _start_evaluator(self, st: ShardState) -> None:
        shard = st.shard
        argv = self.plan.evaluator_command(shard, st.resume)
        self.log(
            f"[shard {shard.index}] evaluator ({shard.expected} routes x {self.plan.repetitions}"
            f"{', resuming' if st.resume else ''}): {shlex.join(argv)}"
        )
        st.evaluator = self.launcher(argv, self.plan.evaluator_env(shard), shard.evaluator_log, self.plan.evaluator_cwd)
        st.evaluator_starts += 1
        st.status = "running"
        st.since = st.last_change = self.clock()
        st.last_mtime = mtime(shard.results_file)
        st.done_at_start = done_count(shard)

    def _watch(self, st: ShardState) -> None:
        now = self.clock()
        if st.status == "starting":
            code = st.server.poll()
            if code is not None:
                self._failed(st, f"server exited with {code} while starting")
            elif self.ready(st.shard.port):
                if self.settle > 0:
                    self.sleep(self.settle)  # the RPC port opens before the world is loaded
                self._start_evaluator(st)
            elif now - st.since > self.server_wait:
                self._failed(st, f"server port {st.shard.port} not open after {self.server_wait:.0f} s")
            return
        if st.status != "running":
            return
        written = mtime(st.shard.results_file)
        if written != st.last_mtime:
            st.last_mtime, st.last_change = written, now
        code = st.evaluator.poll()
        if code is not None:
            if shard_finished(st.shard, self.plan.repetitions):
                self.log(f"[shard {st.shard.index}] finished")
                self._stop(st)
                st.status = "done"
            else:
                self._failed(
                    st, f"evaluator exited with {code} before the end (progress {read_progress(st.shard.results_file)})"
                )
        elif st.server is not None and st.server.poll() is not None:
            self._failed(st, f"server crashed (exit {st.server.poll()})")
        elif now - st.last_change > self.stall_timeout:
            self._failed(st, f"nothing written to {st.shard.results_file.name} for {self.stall_timeout:.0f} s")

    def _failed(self, st: ShardState, reason: str) -> None:
        shard = st.shard
        driving = st.status == "running"  # the evaluator was driving a route (not a server start)
        self._stop(st)
        progressed = done_count(shard) > st.done_at_start and st.evaluator_starts > 0
        st.failures = 1 if progressed else st.failures + 1
        st.messages.append(reason)
        if st.failures > self.max_restarts:
            if not driving:  # no server comes up: nothing a route did, and no route can run
                st.status = "failed"
                self.log(
                    f"[shard {shard.index}] {reason}; giving up after {st.failures} failures in a "
                    f"row without progress (see {shard.server_log} and {shard.evaluator_log})"
                )
                return
            route = self.plan.record_failed_route(st.shard, reason, st.failures)
            self.log(f"[shard {shard.index}] {reason}; route {route} recorded as failed after {st.failures} tries")
            st.failures = 0
            if shard_finished(shard, self.plan.repetitions):
                st.status = "done"
                return
        else:
            self.log(
                f"[shard {shard.index}] {reason}; restarting the server and resuming "
                f"({st.failures}/{self.max_restarts})"
            )
        st.resume = shard.results_file.exists()
        st.done_at_start = done_count(shard)
        self._start_server(st)

    def _stop(self, st: ShardState) -> None:
        for name in ("evaluator", "server"):
            process = getattr(st, name)
            if process is not None:
                try:
                    process.stop()
                except Exception as exc:  # pragma: no cover - best effort
                    self.log(f"[shard {st.shard.index}] could not stop the {name}: {exc}")
                setattr(st, name, None)
        for stray in self.plan.stop_own_servers(st.shard):
            self.log(f"[shard {st.shard.index}] stopped the CARLA server its evaluator left: {stray}")
