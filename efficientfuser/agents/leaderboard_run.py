"""``efficientfuser carla-eval``: the CARLA leaderboard 1.0 evaluation on several CARLA servers.

The routes file is split into ``servers`` shards (round robin, so long and short routes mix;
route ids are kept, so the merged results name every route as the leaderboard does). Shard k
gets its own CARLA server and its own ``leaderboard_evaluator.py``:

* CARLA RPC port ``base_port + port_step * k`` (default 2000, 2010, ...; a 0.9.10 server also
  takes the next port for streaming, so a step of 10 leaves room), traffic manager port
  ``base_tm_port + port_step * k`` (default 8000, 8010, ...);
* results (the leaderboard's checkpoint file) ``OUT/shard_k.json``, the shard's routes
  ``OUT/shards/routes_shard_k.xml``, logs ``OUT/logs/server_k.log`` and ``evaluator_k.log``.

A shard is finished when its results file says so (``_checkpoint.progress`` = [n, n]). When
its server dies, its evaluator exits early, or nothing is written for ``stall_timeout``
seconds, both processes are stopped, the server is started again and the evaluator resumes
from the results file (``--resume``); after ``max_restarts`` failures in a row without a new
route finished, the shard is given up. When every shard is finished or given up, the shard
results are merged and scored with :mod:`efficientfuser.eval.scoring`: ``OUT/summary.json``
and a leaderboard-style ``OUT/merged_results.json``.

Running the command again with ``--resume`` (the default) continues where the shards stopped
and skips finished ones; the shard split is kept in ``OUT/plan.json`` and must match.

Note: the leaderboard's ``--resume`` is parsed with ``type=bool``, so any non-empty value
(even ``False``) turns it on; the command passes ``--resume=1`` to resume and leaves the flag
out otherwise.
"""
from __future__ import annotations

import copy
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Protocol, Sequence

from efficientfuser.atomic import write_text
from efficientfuser.errors import UserError

REPO_ROOT = Path(__file__).resolve().parents[2]
AGENT_FILE = Path(__file__).resolve().with_name("carla_leaderboard.py")
OFFSCREEN_MODES = ("opengl", "render-offscreen", "none")


class CarlaEvalError(UserError, RuntimeError):
    """A problem with the command's inputs; printed without a traceback."""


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
        self.popen = subprocess.Popen(argv, env=env, cwd=str(cwd), stdout=self._log,
                                      stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      start_new_session=True)
        self.pid = self.popen.pid

    def poll(self) -> Optional[int]:
        return self.popen.poll()

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.pid, sig)        # the group this child leads (start_new_session)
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
            self._signal(signal.SIGKILL)    # what the child left behind in its group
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


def _sleep(seconds: float) -> None:   # tests replace it
    time.sleep(seconds)


# ----------------------------------------------------------------------------------------------
# the plan

@dataclass
class Shard:
    index: int
    route_ids: list[str]
    routes_file: Path
    results_file: Path
    port: int
    tm_port: int
    server_log: Path
    evaluator_log: Path
    gpu: Optional[int] = None

    @property
    def expected(self) -> int:
        return len(self.route_ids)


def read_route_ids(routes: Path) -> tuple[ET.ElementTree, list[ET.Element]]:
    try:
        tree = ET.parse(routes)
    except (ET.ParseError, OSError) as exc:
        raise CarlaEvalError(f"{routes}: cannot read the routes file: {exc}") from exc
    root = tree.getroot()
    if root.tag != "routes":
        raise CarlaEvalError(f"{routes}: root element is <{root.tag}>, expected <routes>")
    elements = root.findall("route")
    if not elements:
        raise CarlaEvalError(f"{routes}: no <route> elements")
    ids = [r.get("id") for r in elements]
    if any(i is None for i in ids):
        raise CarlaEvalError(f"{routes}: every <route> needs an id attribute")
    if len(set(ids)) != len(ids):
        raise CarlaEvalError(f"{routes}: route ids are not unique")
    return tree, elements


def split_routes(routes: Path, n: int, directory: Path, write: bool = True
                 ) -> list[tuple[list[str], Path]]:
    """``min(n, routes)`` shard routes files (round robin): their route ids and paths, written
    to ``directory`` unless ``write`` is false."""
    tree, elements = read_route_ids(routes)
    n = max(1, min(int(n), len(elements)))
    if write:
        directory.mkdir(parents=True, exist_ok=True)
    out = []
    for k in range(n):
        root = ET.Element("routes", tree.getroot().attrib)
        picked = elements[k::n]
        for element in picked:
            root.append(copy.deepcopy(element))
        path = directory / f"routes_shard_{k}.xml"
        if write:
            ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
        out.append(([e.get("id") for e in picked], path))
    return out


@dataclass
class EvalPlan:
    checkpoint: Path
    carla_root: Path
    leaderboard_root: Path
    scenario_runner_root: Path
    routes: Path
    scenarios: Path
    out: Path
    repetitions: int
    python: str
    carla_egg: Optional[Path]
    shards: list[Shard]
    offscreen: str = "opengl"
    server_args: list[str] = field(default_factory=list)
    client_timeout: float = 200.0
    track: str = "SENSORS"

    # --------------------------------------------------------------------------------------
    def server_command(self, shard: Shard) -> list[str]:
        argv = [str(self.carla_root / "CarlaUE4.sh"), f"-carla-rpc-port={shard.port}"]
        if self.offscreen == "opengl":
            argv.append("-opengl")
        elif self.offscreen == "render-offscreen":
            argv.append("-RenderOffScreen")
        return argv + list(self.server_args)

    def server_env(self, shard: Shard, base: Optional[dict[str, str]] = None) -> dict[str, str]:
        env = dict(os.environ if base is None else base)
        if self.offscreen == "opengl":        # CARLA 0.9.10's headless mode
            env.pop("DISPLAY", None)
            env["SDL_VIDEODRIVER"] = "offscreen"
        if shard.gpu is not None:
            env["SDL_HINT_CUDA_DEVICE"] = str(shard.gpu)
        return env

    def evaluator_command(self, shard: Shard, resume: bool) -> list[str]:
        argv = [
            self.python, str(self.leaderboard_root / "leaderboard" / "leaderboard_evaluator.py"),
            f"--routes={shard.routes_file}",
            f"--scenarios={self.scenarios}",
            f"--agent={AGENT_FILE}",
            f"--agent-config={self.checkpoint}",
            f"--checkpoint={shard.results_file}",
            f"--port={shard.port}",
            f"--trafficManagerPort={shard.tm_port}",
            f"--repetitions={self.repetitions}",
            f"--track={self.track}",
            f"--timeout={self.client_timeout}",
        ]
        if resume:
            argv.append("--resume=1")
        return argv

    def python_path(self) -> list[str]:
        paths = [self.carla_root / "PythonAPI", self.carla_root / "PythonAPI" / "carla"]
        if self.carla_egg is not None:
            paths.append(self.carla_egg)
        paths += [self.leaderboard_root, self.scenario_runner_root, REPO_ROOT]
        return [str(p) for p in paths]

    def evaluator_env(self, shard: Shard, base: Optional[dict[str, str]] = None) -> dict[str, str]:
        env = dict(os.environ if base is None else base)
        existing = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
        env["PYTHONPATH"] = os.pathsep.join(self.python_path() + existing)
        env.update(CARLA_ROOT=str(self.carla_root), LEADERBOARD_ROOT=str(self.leaderboard_root),
                   SCENARIO_RUNNER_ROOT=str(self.scenario_runner_root))
        if shard.gpu is not None:
            env["CUDA_VISIBLE_DEVICES"] = str(shard.gpu)
        return env

    def to_json(self) -> dict:
        return {"routes": str(self.routes), "repetitions": self.repetitions,
                "shards": [s.route_ids for s in self.shards]}


def find_carla_egg(carla_root: Path) -> Optional[Path]:
    """The PythonAPI egg of the CARLA installation, preferring this interpreter's version."""
    eggs = sorted((carla_root / "PythonAPI" / "carla" / "dist").glob("carla-*.egg"))
    tag = f"py{sys.version_info.major}.{sys.version_info.minor}"
    matching = [e for e in eggs if tag in e.name]
    return (matching or eggs or [None])[-1]


def _checkpoint_ok(path: Path) -> bool:
    weights = path / "model.safetensors" if path.is_dir() else path
    return weights.is_file() and (weights.parent / "config.yaml").is_file()


def make_plan(checkpoint: Path, carla_root: Path, leaderboard_root: Path, routes: Path,
              scenarios: Path, out: Path, servers: int = 1, base_port: int = 2000,
              port_step: int = 10, base_tm_port: int = 8000, repetitions: int = 1,
              scenario_runner_root: Optional[Path] = None, python: str = sys.executable,
              carla_egg: Optional[Path] = None, gpus: Sequence[int] = (), offscreen: str = "opengl",
              server_args: Sequence[str] = (), client_timeout: float = 200.0,
              write: bool = True) -> EvalPlan:
    """Check the inputs, split the routes (writing the shard files unless ``write`` is false)
    and lay out ports and files."""
    if servers < 1:
        raise CarlaEvalError(f"--servers must be >= 1, got {servers}")
    if repetitions < 1:
        raise CarlaEvalError(f"--repetitions must be >= 1, got {repetitions}")
    if port_step < 3:
        raise CarlaEvalError(f"--port-step must be >= 3 (a server uses its port and the next), got {port_step}")
    if offscreen not in OFFSCREEN_MODES:
        raise CarlaEvalError(f"--offscreen must be one of {', '.join(OFFSCREEN_MODES)}, got {offscreen!r}")
    checkpoint = Path(checkpoint).resolve()
    if not _checkpoint_ok(checkpoint):
        raise CarlaEvalError(f"{checkpoint}: not a checkpoint (a folder with model.safetensors and "
                             f"config.yaml, or the weights file in one)")
    routes, scenarios, out = Path(routes).resolve(), Path(scenarios).resolve(), Path(out).resolve()
    if not scenarios.is_file():
        raise CarlaEvalError(f"{scenarios}: no such scenarios file")
    carla_root, leaderboard_root = Path(carla_root).resolve(), Path(leaderboard_root).resolve()
    if scenario_runner_root is None:
        env_root = os.environ.get("SCENARIO_RUNNER_ROOT")
        scenario_runner_root = Path(env_root) if env_root else leaderboard_root.parent / "scenario_runner"
    scenario_runner_root = Path(scenario_runner_root).resolve()
    egg = Path(carla_egg).resolve() if carla_egg is not None else find_carla_egg(carla_root)

    shards = []
    for k, (ids, path) in enumerate(split_routes(routes, servers, out / "shards", write)):
        shards.append(Shard(index=k, route_ids=ids, routes_file=path,
                            results_file=out / f"shard_{k}.json",
                            port=base_port + port_step * k, tm_port=base_tm_port + port_step * k,
                            server_log=out / "logs" / f"server_{k}.log",
                            evaluator_log=out / "logs" / f"evaluator_{k}.log",
                            gpu=gpus[k % len(gpus)] if gpus else None))
    return EvalPlan(checkpoint=checkpoint, carla_root=carla_root, leaderboard_root=leaderboard_root,
                    scenario_runner_root=scenario_runner_root, routes=routes, scenarios=scenarios,
                    out=out, repetitions=repetitions, python=python, carla_egg=egg, shards=shards,
                    offscreen=offscreen, server_args=list(server_args), client_timeout=client_timeout)


def missing_paths(plan: EvalPlan) -> list[str]:
    """What a real run needs and cannot find."""
    problems = []
    if not (plan.carla_root / "CarlaUE4.sh").is_file():
        problems.append(f"{plan.carla_root / 'CarlaUE4.sh'}: no CARLA server (--carla-root)")
    evaluator = plan.leaderboard_root / "leaderboard" / "leaderboard_evaluator.py"
    if not evaluator.is_file():
        problems.append(f"{evaluator}: no leaderboard (--leaderboard-root)")
    if not (plan.scenario_runner_root / "srunner").is_dir():
        problems.append(f"{plan.scenario_runner_root / 'srunner'}: no scenario_runner "
                        f"(--scenario-runner-root or SCENARIO_RUNNER_ROOT)")
    if plan.carla_egg is None:
        problems.append(f"{plan.carla_root / 'PythonAPI/carla/dist'}: no carla-*.egg (--carla-egg), "
                        f"unless carla is installed for {plan.python}")
    return problems


# ----------------------------------------------------------------------------------------------
# results files

def read_progress(path: Path) -> Optional[tuple[int, int]]:
    """``_checkpoint.progress`` of a leaderboard results file, or None (missing, unreadable,
    being written, or no progress yet)."""
    try:
        data = json.loads(path.read_text())
        done, total = data["_checkpoint"]["progress"]
        return int(done), int(total)
    except (OSError, ValueError, KeyError, TypeError):
        return None


def shard_finished(shard: Shard, repetitions: int) -> bool:
    progress = read_progress(shard.results_file)
    expected = shard.expected * repetitions
    return progress is not None and progress[1] == expected and progress[0] >= expected


def _done_count(shard: Shard) -> int:
    progress = read_progress(shard.results_file)
    return progress[0] if progress else 0


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


# ----------------------------------------------------------------------------------------------
# running

@dataclass
class ShardState:
    shard: Shard
    status: str = "pending"          # pending | starting | running | done | failed
    server: Optional[Process] = None
    evaluator: Optional[Process] = None
    since: float = 0.0               # when the current phase began (monotonic clock)
    resume: bool = False
    failures: int = 0                # failures in a row without a new finished route
    done_at_start: int = 0
    last_change: float = 0.0
    last_mtime: float = 0.0
    server_starts: int = 0
    evaluator_starts: int = 0
    messages: list[str] = field(default_factory=list)


class Runner:
    """Runs every shard to the end: start the server, wait for its port, start the evaluator,
    watch both, restart and resume on failure."""

    def __init__(self, plan: EvalPlan, launcher: Optional[Launcher] = None,
                 ready: Optional[Callable[[int], bool]] = None,
                 sleep: Optional[Callable[[float], None]] = None,
                 clock: Optional[Callable[[], float]] = None, server_wait: float = 120.0,
                 settle: float = 10.0, poll_interval: float = 5.0, stall_timeout: float = 7200.0,
                 max_restarts: int = 3, log: Callable[[str], None] = print):
        self.plan = plan
        # looked up now, not at definition, so that tests can replace the module's functions
        self.launcher = launcher or popen_launcher
        self.ready = ready or port_open
        self.sleep = sleep or _sleep
        self.clock = clock or time.monotonic
        self.server_wait, self.settle, self.poll_interval = server_wait, settle, poll_interval
        self.stall_timeout, self.max_restarts = stall_timeout, max_restarts
        self.log = log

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
        argv = self.plan.server_command(shard)
        self.log(f"[shard {shard.index}] server on port {shard.port}: {shlex.join(argv)}")
        st.server = self.launcher(argv, self.plan.server_env(shard), shard.server_log, self.plan.carla_root)
        st.server_starts += 1
        st.status, st.since = "starting", self.clock()

    def _start_evaluator(self, st: ShardState) -> None:
        shard = st.shard
        argv = self.plan.evaluator_command(shard, st.resume)
        self.log(f"[shard {shard.index}] evaluator ({shard.expected} routes x {self.plan.repetitions}"
                 f"{', resuming' if st.resume else ''}): {shlex.join(argv)}")
        st.evaluator = self.launcher(argv, self.plan.evaluator_env(shard), shard.evaluator_log,
                                     self.plan.leaderboard_root)
        st.evaluator_starts += 1
        st.status = "running"
        st.since = st.last_change = self.clock()
        st.last_mtime = _mtime(shard.results_file)
        st.done_at_start = _done_count(shard)

    def _watch(self, st: ShardState) -> None:
        now = self.clock()
        if st.status == "starting":
            code = st.server.poll()
            if code is not None:
                self._failed(st, f"server exited with {code} while starting")
            elif self.ready(st.shard.port):
                if self.settle > 0:
                    self.sleep(self.settle)        # the RPC port opens before the world is loaded
                self._start_evaluator(st)
            elif now - st.since > self.server_wait:
                self._failed(st, f"server port {st.shard.port} not open after {self.server_wait:.0f} s")
            return
        if st.status != "running":
            return
        mtime = _mtime(st.shard.results_file)
        if mtime != st.last_mtime:
            st.last_mtime, st.last_change = mtime, now
        code = st.evaluator.poll()
        if code is not None:
            if shard_finished(st.shard, self.plan.repetitions):
                self.log(f"[shard {st.shard.index}] finished")
                self._stop(st)
                st.status = "done"
            else:
                self._failed(st, f"evaluator exited with {code} before the end "
                                 f"(progress {read_progress(st.shard.results_file)})")
        elif st.server.poll() is not None:
            self._failed(st, f"server crashed (exit {st.server.poll()})")
        elif now - st.last_change > self.stall_timeout:
            self._failed(st, f"nothing written to {st.shard.results_file.name} for "
                             f"{self.stall_timeout:.0f} s")

    def _failed(self, st: ShardState, reason: str) -> None:
        shard = st.shard
        self._stop(st)
        progressed = _done_count(shard) > st.done_at_start and st.evaluator_starts > 0
        st.failures = 1 if progressed else st.failures + 1
        st.messages.append(reason)
        if st.failures > self.max_restarts:
            st.status = "failed"
            self.log(f"[shard {shard.index}] {reason}; giving up after {st.failures} failures in a "
                     f"row without progress (see {shard.server_log} and {shard.evaluator_log})")
            return
        self.log(f"[shard {shard.index}] {reason}; restarting the server and resuming "
                 f"({st.failures}/{self.max_restarts})")
        st.resume = shard.results_file.exists()
        st.done_at_start = _done_count(shard)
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


# ----------------------------------------------------------------------------------------------
# scoring

def score_shards(plan: EvalPlan, states: Sequence[ShardState]) -> dict:
    """Merge and score the shard results; writes ``summary.json`` and ``merged_results.json``."""
    from efficientfuser.eval.records import write_results
    from efficientfuser.eval.scoring import merge_results, summarize

    files = [st.shard.results_file for st in states if st.shard.results_file.exists()]
    expected = sum(s.expected for s in plan.shards) * plan.repetitions
    if not files:
        raise CarlaEvalError("no shard produced a results file; see the logs in "
                             f"{plan.out / 'logs'}")
    records = merge_results(files)
    summary = summarize(records)
    summary.update(files=[str(f) for f in files], expected_routes=expected,
                   complete=len(records) == expected and all(st.status == "done" for st in states),
                   shards=[{"index": st.shard.index, "status": st.status, "routes": st.shard.route_ids,
                            "port": st.shard.port, "server_starts": st.server_starts,
                            "problems": st.messages} for st in states])
    write_results(plan.out / "merged_results.json", records, total_routes=max(expected, len(records)))
    write_text(plan.out / "summary.json", json.dumps(summary, indent=2, sort_keys=True))
    return summary


def _print_summary(summary: dict) -> None:
    print(f"driving score {summary['driving_score']:.2f}  route completion "
          f"{summary['route_completion']:.2f}  infraction penalty {summary['infraction_penalty']:.3f}  "
          f"({summary['routes']}/{summary['expected_routes']} routes, {summary['completed']} completed)")
    if not summary["complete"]:
        print("warning: the evaluation is incomplete; run the command again to resume")


def _check_plan_file(plan: EvalPlan, resume: bool) -> None:
    path = plan.out / "plan.json"
    if resume and path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = None
        if old is not None and old != plan.to_json():
            raise CarlaEvalError(f"{path}: this output folder was run with another shard split "
                                 f"(routes, --servers or --repetitions differ); use the same "
                                 f"settings, another --out, or --no-resume to start over")
    if not resume:
        for shard in plan.shards:
            shard.results_file.unlink(missing_ok=True)
    write_text(path, json.dumps(plan.to_json(), indent=2))


# ----------------------------------------------------------------------------------------------
# the command

def carla_eval_command(checkpoint: Path, carla_root: Path, leaderboard_root: Path, routes: Path,
                       scenarios: Path, out: Path, servers: int = 1, base_port: int = 2000,
                       port_step: int = 10, base_tm_port: int = 8000, repetitions: int = 1,
                       resume: bool = True, dry_run: bool = False,
                       scenario_runner_root: Optional[Path] = None, python: str = sys.executable,
                       carla_egg: Optional[Path] = None, gpus: list[int] = [],  # noqa: B006
                       offscreen: str = "opengl", server_args: list[str] = [],  # noqa: B006
                       server_wait: float = 120.0, stall_timeout: float = 7200.0,
                       max_restarts: int = 3, client_timeout: float = 200.0) -> int:
    """Evaluate a checkpoint on the CARLA leaderboard 1.0 (e.g. Town05 Short/Long) with several servers.

    Splits ROUTES into one shard per server (ports BASE_PORT + PORT_STEP*k, traffic manager
    BASE_TM_PORT + PORT_STEP*k), runs leaderboard_evaluator.py with this project's agent for
    each, restarts crashed servers and resumes from the leaderboard's checkpoint file, then
    scores the merged results (OUT/summary.json). --dry-run prints the commands only.
    --offscreen: opengl (CARLA 0.9.10: SDL_VIDEODRIVER=offscreen, -opengl), render-offscreen
    (-RenderOffScreen, CARLA 0.9.12+) or none. Exit status 0 when every route was run.
    """
    plan = make_plan(checkpoint, carla_root, leaderboard_root, routes, scenarios, out,
                     servers=servers, base_port=base_port, port_step=port_step,
                     base_tm_port=base_tm_port, repetitions=repetitions,
                     scenario_runner_root=scenario_runner_root, python=python, carla_egg=carla_egg,
                     gpus=gpus, offscreen=offscreen, server_args=server_args,
                     client_timeout=client_timeout, write=not dry_run)
    problems = missing_paths(plan)
    if dry_run:
        for shard in plan.shards:
            env = plan.server_env(shard, base={})
            prefix = " ".join(f"{k}={v}" for k, v in env.items())
            print(f"# shard {shard.index}: routes {', '.join(shard.route_ids)}")
            print(f"{prefix + ' ' if prefix else ''}{shlex.join(plan.server_command(shard))} &")
            resume_now = resume and shard.results_file.exists()
            print(f"PYTHONPATH={shlex.quote(os.pathsep.join(plan.python_path()))} "
                  f"{shlex.join(plan.evaluator_command(shard, resume_now))}")
        for problem in problems:
            print(f"# warning: {problem}")
        return 0
    if problems:
        raise CarlaEvalError("; ".join(problems))
    plan.out.mkdir(parents=True, exist_ok=True)
    _check_plan_file(plan, resume)
    states = Runner(plan, server_wait=server_wait, stall_timeout=stall_timeout,
                    max_restarts=max_restarts).run(resume)
    summary = score_shards(plan, states)
    _print_summary(summary)
    return 0 if summary["complete"] else 1
