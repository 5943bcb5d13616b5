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
from the results file (``--resume``). A route that fails ``max_restarts`` + 1 times in a row is
written to the results file as failed (``Failed - Simulation crashed``, scored 0, the last
reason in ``meta.failure``) and the shard goes on with the next; a server that never comes up
that often gives its shard up. With ``--ray`` each shard is a task of a Ray cluster
(:mod:`.leaderboard_cluster`). When every shard is finished or given up, the shard
results are merged and scored with :mod:`efficientfuser.eval.results`: ``OUT/summary.json``
and a leaderboard-style ``OUT/merged_results.json``.

Running the command again with ``--resume`` (the default) continues where the shards stopped
and skips finished ones; the shard split is kept in ``OUT/plan.json`` and must match.

Note: the leaderboard's ``--resume`` is parsed with ``type=bool``, so any non-empty value
(even ``False``) turns it on; the command passes ``--resume=1`` to resume and leaves the flag
out otherwise.
"""

from __future__ import annotations

import json
import os
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

from efficientfuser import safe_json
from efficientfuser.agents.carla_plan import (
    AGENT_FILE,
    REPO_ROOT,
    CarlaEvalError,
    CarlaEvalOptions,
    EvalPlan,
    make_plan,
    split_routes,
)
from efficientfuser.agents.carla_runner import PopenProcess, Runner, ShardState
from efficientfuser.atomic import write_text

__all__ = [
    "AGENT_FILE",
    "REPO_ROOT",
    "CarlaEvalError",
    "CarlaEvalOptions",
    "PopenProcess",
    "Runner",
    "ShardState",
    "carla_eval_command",
    "make_plan",
    "score_shards",
    "split_routes",
]


# ----------------------------------------------------------------------------------------------
# scoring


def score_shards(plan: EvalPlan, states: Sequence[ShardState]) -> dict:
    """Merge and score the shard results; writes ``summary.json`` and ``merged_results.json``."""
    from efficientfuser.eval.results import merge_results, write_results
    from efficientfuser.eval.scoring import summarize

    files = [st.shard.results_file for st in states if st.shard.results_file.exists()]
    expected = sum(s.expected for s in plan.shards) * plan.repetitions
    if not files:
        raise CarlaEvalError(f"no shard produced a results file; see the logs in {plan.out / 'logs'}")
    records = merge_results(files)
    summary = summarize(records)
    summary.update(
        files=[str(f) for f in files],
        expected_routes=expected,
        complete=len(records) == expected and all(st.status == "done" for st in states),
        shards=[
            {
                "index": st.shard.index,
                "status": st.status,
                "routes": st.shard.route_ids,
                "port": st.shard.port,
                "server_starts": st.server_starts,
                "problems": st.messages,
            }
            for st in states
        ],
    )
    write_results(plan.out / "merged_results.json", records, total_routes=max(expected, len(records)))
    write_text(plan.out / "summary.json", json.dumps(summary, indent=2, sort_keys=True))
    return summary


def _print_summary(summary: dict) -> None:
    print(
        f"driving score {summary['driving_score']:.2f}  route completion "
        f"{summary['route_completion']:.2f}  infraction penalty {summary['infraction_penalty']:.3f}  "
        f"({summary['routes']}/{summary['expected_routes']} routes, {summary['completed']} completed)"
    )
    if not summary["complete"]:
        print("warning: the evaluation is incomplete; run the command again to resume")


def ready_to_run(plan: EvalPlan, resume: bool, dry_run: bool, ray: Optional[str]) -> bool:
    """Whether to run ``plan``: False once a dry run has printed its commands. Refuses a plan
    whose installations are missing (on a cluster they are the nodes', checked there: a
    warning here); keeps the shard split in ``OUT/plan.json``."""
    problems = plan.missing()
    if dry_run:
        print_commands(plan, resume, problems)
        return False
    if problems and ray is None:
        raise CarlaEvalError("; ".join(problems))
    for problem in problems:
        print(f"warning: not on this machine: {problem}")
    for shard in plan.shards:
        shard.results_file.parent.mkdir(parents=True, exist_ok=True)
    check_plan_file(plan, resume)
    return True


def run_shards(plan: EvalPlan, o: CarlaEvalOptions) -> list[ShardState]:
    """Every shard of ``plan`` run to its end: here, or with ``o.ray`` as tasks of a cluster."""
    if o.ray is not None:
        from efficientfuser.agents.leaderboard_cluster import run_shards_on_ray

        return run_shards_on_ray(plan, o)
    return Runner.from_options(plan, o).run(o.resume)


def check_plan_file(plan: EvalPlan, resume: bool) -> None:
    path = plan.out / "plan.json"
    if resume and path.exists():
        try:
            old = safe_json.read_json(path)
        except ValueError:
            old = None
        if old is not None and old != plan.to_json():
            raise CarlaEvalError(
                f"{path}: this output folder was run with another shard split "
                f"(routes, --servers or --repetitions differ); use the same "
                f"settings, another --out, or --no-resume to start over"
            )
    if not resume:
        for shard in plan.shards:
            shard.results_file.unlink(missing_ok=True)
    write_text(path, json.dumps(plan.to_json(), indent=2))


# ----------------------------------------------------------------------------------------------
# the command


def carla_eval_command(
    checkpoint: Path,
    carla_root: Path,
    leaderboard_root: Path,
    routes: Path,
    scenarios: Path,
    out: Path,
    options: Optional[CarlaEvalOptions] = None,
) -> int:
    """Evaluate a checkpoint on the CARLA leaderboard 1.0 (e.g. Town05 Short/Long) with several servers.

    Splits ROUTES into one shard per server (ports BASE_PORT + PORT_STEP*k, traffic manager
    BASE_TM_PORT + PORT_STEP*k), runs leaderboard_evaluator.py with this project's agent for
    each, restarts crashed servers and resumes from the leaderboard's checkpoint file, then
    scores the merged results (OUT/summary.json). --dry-run prints the commands only.
    --offscreen: opengl (CARLA 0.9.10: SDL_VIDEODRIVER=offscreen, -opengl), render-offscreen
    (-RenderOffScreen, CARLA 0.9.12+) or none. Exit status 0 when every route was run.
    """
    o = options or CarlaEvalOptions()
    plan = make_plan(checkpoint, carla_root, leaderboard_root, routes, scenarios, out, o)
    if not ready_to_run(plan, o.resume, o.dry_run, o.ray):
        return 0
    states = run_shards(plan, o)
    summary = score_shards(plan, states)
    _print_summary(summary)
    return 0 if summary["complete"] else 1


def print_commands(plan: EvalPlan, resume: bool, problems: list[str]) -> None:
    """A dry run: each shard's server and evaluator command, and what a real run would miss."""
    for shard in plan.shards:
        env = plan.server_env(shard, base={})
        prefix = " ".join(f"{k}={v}" for k, v in env.items())
        print(f"# shard {shard.index}: routes {', '.join(shard.route_ids)}")
        if not plan.evaluator_starts_server:
            print(f"{prefix + ' ' if prefix else ''}{shlex.join(plan.server_command(shard))} &")
        resume_now = resume and shard.results_file.exists()
        print(
            f"PYTHONPATH={shlex.quote(os.pathsep.join(plan.python_path()))} "
            f"{shlex.join(plan.evaluator_command(shard, resume_now))}"
        )
    for problem in problems:
        print(f"# warning: {problem}")
