"""``efficientfuser b2d-eval``: a checkpoint driven on Bench2Drive's routes, then scored.

Bench2Drive's evaluator (its leaderboard 2.0, ``leaderboard/leaderboard/leaderboard_evaluator.py``
in a Bench2Drive checkout) starts its own CARLA 0.9.15 server, on the first free port from
``--port`` and the GPU ``--gpu-rank``, and must run from the checkout's root (it reads
``leaderboard/data/weather.xml`` from there). So each shard here runs the evaluator alone,
under the same watcher as ``carla-eval`` (:class:`~.carla_runner.Runner`: a crash or a hang is
stopped and resumed, a route that fails every try is recorded as failed with the reason).
When an evaluator is stopped, the CARLA server it started is stopped too: the server runs in a
session of its own and is found by its port, in the shard's port range.

Shard k: port ``base_port + port_step * k``, traffic manager ``base_tm_port + port_step * k``,
GPU ``gpus[k % len(gpus)]`` (or the one Ray gives its task, with ``--ray``), results
``OUT/shard_k.json``, live log ``OUT/live_k.txt``; the agent (:mod:`.bench2drive`) writes each
route's ``metric_info.json`` under ``OUT/metrics`` (``SAVE_PATH``). At the end the shards are
merged and scored as Bench2Drive's tools score them (:mod:`efficientfuser.eval.bench2drive_scores`):
``OUT/summary.json``.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

from efficientfuser import safe_json
from efficientfuser.agents.carla_plan import (
    REPO_ROOT,
    CarlaEvalError,
    CarlaEvalOptions,
    EvalPlan,
    Shard,
    find_carla_egg,
    make_plan,
)

B2D_AGENT_FILE = Path(__file__).resolve().with_name("bench2drive.py")
ROUTE_SETS = {  # --routes NAME: a routes file of Bench2Drive's leaderboard/data
    "bench2drive220": "bench2drive220.xml",
    "dev10": "drivetransformer_bench2drive_dev10.xml",
    "v004_val": "bench2drive_0.0.4_val.xml",
}
STATUS_GIVEN_UP = "Failed - Simulation crashed every try"
METRICS = "metrics"  # under OUT: the agent's metric_info.json files (SAVE_PATH)
RESULTS = "results"  # under OUT: the shards' results files, which the scores read


@dataclass
class Bench2DriveEvalOptions:
    """How ``b2d-eval`` runs, beside its paths; each field is the flag of its name."""

    servers: int = 1  # evaluators (each with its CARLA server), one shard of the routes each
    base_port: int = 2000  # shard k's CARLA port: base_port + port_step * k (its evaluator may
    port_step: int = 10  # move up to a free one, within the step)
    base_tm_port: int = 8000
    repetitions: int = 1
    resume: bool = True  # continue the shards where they stopped, skip finished ones
    dry_run: bool = False  # print the commands only
    python: str = sys.executable  # the evaluator's interpreter
    carla_egg: Optional[Path] = None  # default: the CARLA root's PythonAPI egg
    gpus: list[int] = field(default_factory=list)  # shard k on gpus[k % len(gpus)] (default: 0)
    poll_interval: float = 5.0  # s between looks at the processes and the results files
    stall_timeout: float = 7200.0  # s without a results write: restart the shard
    max_restarts: int = 3  # restarts of a failing route before it is recorded as failed
    client_timeout: float = 600.0  # the evaluator's --timeout (Bench2Drive's default)
    ray: Optional[str] = None  # each shard a task of this Ray cluster (auto, host:port, local)
    server_cpus: float = 2.0  # what a shard's task asks of its node on Ray, beside one "carla"
    server_gpus: float = 1.0

    def carla_options(self) -> CarlaEvalOptions:
        """The same run as :class:`CarlaEvalOptions` (the shard split, ports and watcher)."""
        return CarlaEvalOptions(
            **{k: v for k, v in asdict(self).items() if k in CarlaEvalOptions.__dataclass_fields__},
            settle=0.0,  # the evaluator waits for its own server
        )


@dataclass
class Bench2DrivePlan(EvalPlan):
    """An :class:`EvalPlan` whose evaluator is Bench2Drive's, which runs its own server."""

    bench2drive_root: Path = Path(".")
    port_step: int = 10
    evaluator_starts_server: bool = True

    @property
    def evaluator_cwd(self) -> Path:
        return self.bench2drive_root

    @property
    def shard_folders(self) -> tuple[str, ...]:
        return (METRICS,)

    def evaluator_command(self, shard: Shard, resume: bool) -> list[str]:
        argv = [
            self.python,
            str(self.leaderboard_root / "leaderboard" / "leaderboard_evaluator.py"),
            f"--routes={shard.routes_file}",
            f"--repetitions={self.repetitions}",
            f"--track={self.track}",
            f"--checkpoint={shard.results_file}",
            f"--debug-checkpoint={self.out / f'live_{shard.index}.txt'}",
            f"--agent={B2D_AGENT_FILE}",
            f"--agent-config={self.checkpoint}",
            f"--port={shard.port}",
            f"--traffic-manager-port={shard.tm_port}",
            f"--timeout={self.client_timeout}",
            f"--gpu-rank={shard.gpu or 0}",
        ]
        if resume:  # parsed with type=bool: any value resumes, so the flag is left out otherwise
            argv.append("--resume=1")
        return argv

    def python_path(self) -> list[str]:
        paths = [self.carla_root / "PythonAPI", self.carla_root / "PythonAPI" / "carla"]
        if self.carla_egg is not None:
            paths.append(self.carla_egg)
        paths += [self.leaderboard_root, self.leaderboard_root / "team_code", self.scenario_runner_root, REPO_ROOT]
        return [str(p) for p in paths]

    def evaluator_env(self, shard: Shard, base: Optional[dict[str, str]] = None) -> dict[str, str]:
        env = super().evaluator_env(shard, base)
        env.update(SAVE_PATH=str(self.out / METRICS), CUDA_VISIBLE_DEVICES=str(shard.gpu or 0))
        return env

    def missing(self) -> list[str]:
        problems = []
        if not (self.carla_root / "CarlaUE4.sh").is_file():
            problems.append(f"{self.carla_root / 'CarlaUE4.sh'}: no CARLA 0.9.15 server (--carla-root)")
        evaluator = self.leaderboard_root / "leaderboard" / "leaderboard_evaluator.py"
        if not evaluator.is_file():
            problems.append(f"{evaluator}: not a Bench2Drive checkout (--bench2drive-root)")
        if not (self.scenario_runner_root / "srunner").is_dir():
            problems.append(f"{self.scenario_runner_root / 'srunner'}: no scenario_runner in the checkout")
        if self.carla_egg is None:
            problems.append(f"{self.carla_root / 'PythonAPI/carla/dist'}: no carla-*.egg (--carla-egg)")
        return problems

    def record_failed_route(self, shard: Shard, reason: str, tries: int) -> str:
        """As :meth:`EvalPlan.record_failed_route`, in leaderboard 2.0's record format, with a
        status Bench2Drive's resume does not run again (it reruns ``Failed - Simulation
        crashed``) and the entry not marked crashed (which reruns the last route)."""
        from efficientfuser.atomic import write_text
        from efficientfuser.eval.b2d_results import INFRACTION_KEYS

        data = safe_json.read_json(shard.results_file) if shard.results_file.exists() else {}
        checkpoint = data.setdefault("_checkpoint", {})
        done, total = (checkpoint.get("progress") or [0, shard.expected * self.repetitions])[:2]
        records = list(checkpoint.get("records") or [])[:done]
        route_id = shard.route_ids[done // self.repetitions]
        records.append(
            {
                "index": done,
                "route_id": f"RouteScenario_{route_id}_rep{done % self.repetitions}",
                "status": STATUS_GIVEN_UP,
                "num_infractions": 0,
                "infractions": {key: [] for key in INFRACTION_KEYS},
                "scores": {"score_route": 0.0, "score_penalty": 1.0, "score_composed": 0.0},
                "meta": {
                    "route_length": 0.0,
                    "duration_game": 0.0,
                    "duration_system": 0.0,
                    "failure": reason,
                    "tries": tries,
                },
            }
        )
        checkpoint.update(records=records, progress=[done + 1, total])
        data["entry_status"] = "Started"
        write_text(shard.results_file, json.dumps(data, indent=4))
        return route_id

    def stop_own_servers(self, shard: Shard) -> list[str]:
        """Every CARLA server listening in the shard's port range, stopped with its session."""
        stopped = []
        ports = range(shard.port, shard.port + self.port_step)
        for pid, argv in carla_servers():
            port = server_port(argv)
            if port in ports:
                try:
                    os.killpg(os.getpgid(pid), signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    continue
                stopped.append(f"pid {pid} on port {port}")
        return stopped


def carla_servers() -> list[tuple[int, list[str]]]:
    """(pid, argv) of every CARLA server process on this machine (Linux: from /proc)."""
    found = []
    for entry in Path("/proc").glob("[0-9]*"):
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in argv if a]
        if any("CarlaUE4" in Path(w).name for w in words[:2]):  # the binary, or its script's shell
            found.append((int(entry.name), words))
    return found


def server_port(argv: list[str]) -> Optional[int]:
    """The ``-carla-rpc-port=`` of a CARLA server's argv (None without one)."""
    for word in argv:
        if word.startswith("-carla-rpc-port="):
            value = word.split("=", 1)[1]
            return int(value) if value.isdigit() else None
    return None


def routes_file(routes: str, bench2drive_root: Path) -> Path:
    """``--routes``: a name of :data:`ROUTE_SETS` (a file of the checkout) or a routes file."""
    if routes in ROUTE_SETS:
        return Path(bench2drive_root) / "leaderboard" / "data" / ROUTE_SETS[routes]
    path = Path(routes)
    if not path.is_file():
        raise CarlaEvalError(f"--routes: {routes!r} is neither {', '.join(ROUTE_SETS)} nor a routes file")
    return path


def make_b2d_plan(
    checkpoint: Path, bench2drive_root: Path, carla_root: Path, routes: str, out: Path, o: Bench2DriveEvalOptions
) -> Bench2DrivePlan:
    """The shards, ports and commands of a run (the shard files written unless a dry run)."""
    root = Path(bench2drive_root).resolve()
    route_file = routes_file(routes, root)
    if not route_file.is_file():
        raise CarlaEvalError(f"--routes {routes}: {route_file} is not there (is --bench2drive-root a checkout?)")
    carla = o.carla_options()
    if carla.carla_egg is None:
        carla.carla_egg = find_carla_egg(Path(carla_root).resolve())
    carla.scenario_runner_root = root / "scenario_runner"
    plan = make_plan(checkpoint, carla_root, root / "leaderboard", route_file, None, out, carla)
    fields = {k: getattr(plan, k) for k in EvalPlan.__dataclass_fields__ if k != "evaluator_starts_server"}
    return Bench2DrivePlan(**fields, bench2drive_root=root, port_step=o.port_step)


def _results_in_own_folder(plan: Bench2DrivePlan) -> Bench2DrivePlan:
    """The shards' results under ``OUT/results`` (the folder the scores read, nothing else in it)."""
    for shard in plan.shards:
        shard.results_file = plan.out / RESULTS / shard.results_file.name
    return plan


def b2d_eval_command(
    *,
    checkpoint: Path,
    bench2drive_root: Path,
    carla_root: Path,
    out: Path = Path("outputs/b2d_eval"),
    routes: str = "bench2drive220",
    options: Optional[Bench2DriveEvalOptions] = None,
) -> int:
    """Drive a checkpoint on Bench2Drive's routes with Bench2Drive's evaluator, then score it.

    --routes bench2drive220 (the 220 routes), dev10 (the 10-route development set), v004_val, or a
    routes file. --servers N evaluators, each starting its own CARLA 0.9.15 server on port
    --base-port + --port-step x k and GPU --gpus[k]; a crashed or hung one is stopped (with its
    server), restarted and resumed, a route that fails every try recorded as failed with the
    reason. --ray ADDRESS runs each shard as a task of a Ray cluster. Rerun to resume. Writes
    OUT/results/shard_k.json, OUT/metrics/ (metric_info.json a route) and OUT/summary.json
    (driving_score, success_rate, efficiency, comfort, ability). --dry-run prints the commands.
    Exit status 0 when every route was run."""
    from efficientfuser.agents.leaderboard_run import ready_to_run, run_shards

    o = options or Bench2DriveEvalOptions()
    plan = _results_in_own_folder(make_b2d_plan(checkpoint, bench2drive_root, carla_root, routes, out, o))
    if not ready_to_run(plan, o.resume, o.dry_run, o.ray):
        return 0
    states = run_shards(plan, o.carla_options())
    summary = score_run(plan, states)
    print(format_summary(summary))
    return 0 if summary["complete"] else 1


def score_run(plan: Bench2DrivePlan, states: list) -> dict:
    """The merged shards scored as Bench2Drive scores them, with each shard's state;
    ``OUT/summary.json``."""
    from efficientfuser.atomic import write_text
    from efficientfuser.eval.b2d_results import read_folder
    from efficientfuser.eval.bench2drive_scores import bench2drive_summary, carla_junction_completion

    expected = sum(s.expected for s in plan.shards) * plan.repetitions
    if not any(st.shard.results_file.exists() for st in states):
        raise CarlaEvalError(f"no shard produced a results file; see the logs in {plan.out / 'logs'}")
    metrics = plan.out / METRICS
    results = read_folder(plan.out / RESULTS)
    summary = bench2drive_summary(
        results,
        metric_dir=metrics if metrics.is_dir() else None,
        routes=plan.routes,
        junction=carla_junction_completion(plan.carla_root / "CarlaUE4" / "Content" / "Carla" / "Maps"),
        total=expected,
    )
    summary.update(
        expected_routes=expected,
        complete=len(results.records) == expected and all(st.status == "done" for st in states),
        shards=[
            {"index": st.shard.index, "status": st.status, "routes": st.shard.route_ids, "problems": st.messages}
            for st in states
        ],
    )
    write_text(plan.out / "summary.json", json.dumps(summary, indent=2, sort_keys=True))
    return summary


def format_summary(summary: dict) -> str:
    from efficientfuser.eval.bench2drive_scores import format_bench2drive

    text = format_bench2drive(summary)
    if not summary["complete"]:
        text += "\nwarning: the evaluation is incomplete; run the command again to resume"
    return text
