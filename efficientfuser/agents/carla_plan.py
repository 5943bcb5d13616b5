"""The plan of a ``carla-eval`` run: its options, the shards of the routes file (one a CARLA
server), their ports, files and commands, and what their results files say of their progress."""

from __future__ import annotations

import copy
import os
import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from efficientfuser import safe_json
from efficientfuser.errors import UserError

REPO_ROOT = Path(__file__).resolve().parents[2]
AGENT_FILE = Path(__file__).resolve().with_name("carla_leaderboard.py")
OFFSCREEN_MODES = ("opengl", "render-offscreen", "none")


class CarlaEvalError(UserError, RuntimeError):
    """A problem with the command's inputs; printed without a traceback."""


@dataclass
class CarlaEvalOptions:
    """How ``carla-eval`` runs, beside its six paths; each field is the flag of its name."""

    servers: int = 1  # CARLA servers, one shard of the routes each
    base_port: int = 2000  # shard k's RPC port: base_port + port_step * k
    port_step: int = 10
    base_tm_port: int = 8000  # shard k's traffic manager port: base_tm_port + port_step * k
    repetitions: int = 1
    resume: bool = True  # continue the shards where they stopped, skip finished ones
    dry_run: bool = False  # print the commands only
    scenario_runner_root: Optional[Path] = None  # default: $SCENARIO_RUNNER_ROOT or beside the leaderboard
    python: str = sys.executable  # the evaluator's interpreter
    carla_egg: Optional[Path] = None  # default: the CARLA root's PythonAPI egg
    gpus: list[int] = field(default_factory=list)  # shard k on gpus[k % len(gpus)]
    offscreen: str = "opengl"  # opengl (CARLA 0.9.10) | render-offscreen (0.9.12+) | none
    server_args: list[str] = field(default_factory=list)
    server_wait: float = 120.0  # s for a server's port to open
    settle: float = 10.0  # s between the port opening and the evaluator's start (the world loads)
    poll_interval: float = 5.0  # s between looks at the processes and the results files
    stall_timeout: float = 7200.0  # s without a results write: restart the shard
    max_restarts: int = 3  # restarts of a route that fails (a crash, a hang) before it is
    # recorded as failed; a server that never comes up this often gives its shard up
    client_timeout: float = 200.0  # the evaluator's --timeout
    ray: Optional[str] = None  # each shard a task of this Ray cluster (auto, host:port, local)
    server_cpus: float = 2.0  # what a shard's task asks of its node on Ray, beside one of the
    server_gpus: float = 1.0  # node's "carla" resources (0.5 GPU: two servers share one)

    def __post_init__(self) -> None:
        for flag, ok, what in (
            ("--servers", self.servers >= 1, "must be >= 1"),
            ("--repetitions", self.repetitions >= 1, "must be >= 1"),
            ("--port-step", self.port_step >= 3, "must be >= 3 (a server uses its port and the next)"),
            ("--offscreen", self.offscreen in OFFSCREEN_MODES, f"must be one of {', '.join(OFFSCREEN_MODES)}"),
        ):
            if not ok:
                raise CarlaEvalError(f"{flag} {what}, got {getattr(self, flag[2:].replace('-', '_'))!r}")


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


def split_routes(routes: Path, n: int, directory: Path, write: bool = True) -> list[tuple[list[str], Path]]:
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
    scenarios: Optional[Path]
    out: Path
    repetitions: int
    python: str
    carla_egg: Optional[Path]
    shards: list[Shard]
    offscreen: str = "opengl"
    server_args: list[str] = field(default_factory=list)
    client_timeout: float = 200.0
    track: str = "SENSORS"
    evaluator_starts_server: bool = False  # True: the evaluator runs its own CARLA server

    @property
    def evaluator_cwd(self) -> Path:
        """Where the evaluator runs."""
        return self.leaderboard_root

    def stop_own_servers(self, shard: Shard) -> list[str]:
        """Stop what the shard's evaluator started itself and left running; what was stopped."""
        return []

    @property
    def shard_folders(self) -> tuple[str, ...]:
        """Folders under ``out`` a shard's evaluator writes besides its results file (a cluster
        task sends them back)."""
        return ()

    def missing(self) -> list[str]:
        """What a real run needs and cannot find (:func:`missing_paths`)."""
        return missing_paths(self)

    def record_failed_route(self, shard: Shard, reason: str, tries: int) -> str:
        """The shard's next route, the one that failed every try, written to its results file as
        failed (scored 0, ``Failed - Simulation crashed``, the reason in ``meta.failure``), so
        that the evaluator resumes after it; its id."""
        from efficientfuser.eval.records import STATUS_SIMULATION_CRASHED, make_record
        from efficientfuser.eval.results import read_results, write_results

        done, reps = done_count(shard), self.repetitions
        records = read_results(shard.results_file)[:done] if shard.results_file.exists() else []
        route_id = shard.route_ids[done // reps]
        record = make_record(
            f"RouteScenario_{route_id}", done, {}, 0.0, 0.0, 0.0, 0.0, status=STATUS_SIMULATION_CRASHED
        )
        record["meta"].update(failure=reason, tries=tries, repetition=done % reps)
        write_results(shard.results_file, [*records, record], total_routes=shard.expected * reps)
        return route_id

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
        if self.offscreen == "opengl":  # CARLA 0.9.10's headless mode
            env.pop("DISPLAY", None)
            env["SDL_VIDEODRIVER"] = "offscreen"
        if shard.gpu is not None:
            env["SDL_HINT_CUDA_DEVICE"] = str(shard.gpu)
        return env

    def evaluator_command(self, shard: Shard, resume: bool) -> list[str]:
        argv = [
            self.python,
            str(self.leaderboard_root / "leaderboard" / "leaderboard_evaluator.py"),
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
        env.update(
            CARLA_ROOT=str(self.carla_root),
            LEADERBOARD_ROOT=str(self.leaderboard_root),
            SCENARIO_RUNNER_ROOT=str(self.scenario_runner_root),
        )
        if shard.gpu is not None:
            env["CUDA_VISIBLE_DEVICES"] = str(shard.gpu)
        return env

    def to_json(self) -> dict:
        return {
            "routes": str(self.routes),
            "repetitions": self.repetitions,
            "shards": [s.route_ids for s in self.shards],
        }


def find_carla_egg(carla_root: Path) -> Optional[Path]:
    """The PythonAPI egg of the CARLA installation, preferring this interpreter's version."""
    eggs = sorted((carla_root / "PythonAPI" / "carla" / "dist").glob("carla-*.egg"))
    tag = f"py{sys.version_info.major}.{sys.version_info.minor}"
    matching = [e for e in eggs if tag in e.name]
    return (matching or eggs or [None])[-1]


def _checkpoint_ok(path: Path) -> bool:
    weights = path / "model.safetensors" if path.is_dir() else path
    return weights.is_file() and (weights.parent / "config.yaml").is_file()


def plan_shards(routes: Path, out: Path, o: CarlaEvalOptions) -> list[Shard]:
    """The shards of ``routes`` (:func:`split_routes`; their files written unless a dry run),
    each with its ports, files and GPU."""
    shards = []
    for k, (ids, path) in enumerate(split_routes(routes, o.servers, out / "shards", not o.dry_run)):
        shards.append(
            Shard(
                index=k,
                route_ids=ids,
                routes_file=path,
                results_file=out / f"shard_{k}.json",
                port=o.base_port + o.port_step * k,
                tm_port=o.base_tm_port + o.port_step * k,
                server_log=out / "logs" / f"server_{k}.log",
                evaluator_log=out / "logs" / f"evaluator_{k}.log",
                gpu=o.gpus[k % len(o.gpus)] if o.gpus else None,
            )
        )
    return shards


def make_plan(
    checkpoint: Path,
    carla_root: Path,
    leaderboard_root: Path,
    routes: Path,
    scenarios: Optional[Path],
    out: Path,
    options: Optional[CarlaEvalOptions] = None,
) -> EvalPlan:
    """Check the inputs, split the routes (writing the shard files, unless a dry run) and lay
    out ports and files. ``scenarios``: leaderboard 1.0's scenarios file (None for an evaluator
    whose routes hold their scenarios, leaderboard 2.0's)."""
    o = options or CarlaEvalOptions()
    checkpoint = Path(checkpoint).resolve()
    if not _checkpoint_ok(checkpoint):
        raise CarlaEvalError(
            f"{checkpoint}: not a checkpoint (a folder with model.safetensors and "
            f"config.yaml, or the weights file in one)"
        )
    routes, out = Path(routes).resolve(), Path(out).resolve()
    if scenarios is not None:
        scenarios = Path(scenarios).resolve()
        if not scenarios.is_file():
            raise CarlaEvalError(f"{scenarios}: no such scenarios file")
    carla_root, leaderboard_root = Path(carla_root).resolve(), Path(leaderboard_root).resolve()
    runner_root = o.scenario_runner_root
    if runner_root is None:
        env_root = os.environ.get("SCENARIO_RUNNER_ROOT")
        runner_root = Path(env_root) if env_root else leaderboard_root.parent / "scenario_runner"
    egg = Path(o.carla_egg).resolve() if o.carla_egg is not None else find_carla_egg(carla_root)

    shards = plan_shards(routes, out, o)
    return EvalPlan(
        checkpoint=checkpoint,
        carla_root=carla_root,
        leaderboard_root=leaderboard_root,
        scenario_runner_root=Path(runner_root).resolve(),
        routes=routes,
        scenarios=scenarios,
        out=out,
        repetitions=o.repetitions,
        python=o.python,
        carla_egg=egg,
        shards=shards,
        offscreen=o.offscreen,
        server_args=list(o.server_args),
        client_timeout=o.client_timeout,
    )


def missing_paths(plan: EvalPlan) -> list[str]:
    """What a real run needs and cannot find."""
    problems = []
    if not (plan.carla_root / "CarlaUE4.sh").is_file():
        problems.append(f"{plan.carla_root / 'CarlaUE4.sh'}: no CARLA server (--carla-root)")
    evaluator = plan.leaderboard_root / "leaderboard" / "leaderboard_evaluator.py"
    if not evaluator.is_file():
        problems.append(f"{evaluator}: no leaderboard (--leaderboard-root)")
    if not (plan.scenario_runner_root / "srunner").is_dir():
        problems.append(
            f"{plan.scenario_runner_root / 'srunner'}: no scenario_runner "
            f"(--scenario-runner-root or SCENARIO_RUNNER_ROOT)"
        )
    if plan.carla_egg is None:
        problems.append(
            f"{plan.carla_root / 'PythonAPI/carla/dist'}: no carla-*.egg (--carla-egg), "
            f"unless carla is installed for {plan.python}"
        )
    return problems


# ----------------------------------------------------------------------------------------------
# results files


def read_progress(path: Path) -> Optional[tuple[int, int]]:
    """``_checkpoint.progress`` of a leaderboard results file, or None (missing, unreadable,
    being written, or no progress yet)."""
    try:
        data = safe_json.read_json(path)
        done, total = data["_checkpoint"]["progress"]
        return int(done), int(total)
    except (OSError, ValueError, KeyError, TypeError):
        return None


def shard_finished(shard: Shard, repetitions: int) -> bool:
    progress = read_progress(shard.results_file)
    expected = shard.expected * repetitions
    return progress is not None and progress[1] == expected and progress[0] >= expected


def done_count(shard: Shard) -> int:
    """Routes the shard's results file says are done (0 without one)."""
    progress = read_progress(shard.results_file)
    return progress[0] if progress else 0


def mtime(path: Path) -> float:
    """The file's modification time (0 when it does not exist)."""
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0
