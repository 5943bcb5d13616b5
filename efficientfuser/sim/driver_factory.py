"""The simulator's drivers by name: what a worker process is told to drive, and the driver it
makes of that; for the model, its checkpoint's configuration and a check that it loads."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

from efficientfuser.checkpoint import resolve_checkpoint
from efficientfuser.config import Config, ConfigError, load_config
from efficientfuser.config.sim_checks import checked_sim_config
from efficientfuser.sim.drivers import BaselineDriver, Expert, PlanTracker

DRIVERS = ("model", "expert", "baseline", "tracker")


@dataclass(frozen=True)
class DriverSpec:
    """Which driver drives, in which world (picklable: workers are spawned with it).

    ``cfg`` gives the simulator, the route planner and the cameras, and the tracker's control
    settings; for the model it is its checkpoint's (:func:`checkpoint_config`)."""

    name: str  # one of DRIVERS
    cfg: Config
    checkpoint: Optional[str] = None  # the model's
    backend: Optional[str] = None  # the model's ("torch" / "onnx"; default: its config's)


def with_checkpoint(spec: DriverSpec, folder: str) -> DriverSpec:
    """``spec`` driving the checkpoint copied into ``folder`` (a cluster worker's copy)."""
    return replace(spec, checkpoint=folder)


def check_driver(name: str) -> None:
    """Refuse a driver name that is not one of :data:`DRIVERS`."""
    if name not in DRIVERS:
        raise ConfigError(f"--driver: must be one of {', '.join(DRIVERS)}, got {name!r}")


def make_driver(spec: DriverSpec):
    """The driver ``spec`` names. A model runs on one core (``threads=1``: workers share the
    machine's)."""
    if spec.name == "model":
        # imported here: a worker of another driver never loads the policy's modules
        from efficientfuser.agents.sim_agent import SimAgent

        return SimAgent.from_checkpoint(spec.checkpoint, backend=spec.backend, threads=1)
    if spec.name == "expert":
        return Expert(spec.cfg.sim)
    if spec.name == "tracker":
        return PlanTracker(spec.cfg.sim, spec.cfg.control, spec.cfg.model.num_waypoints)
    return BaselineDriver()


def checkpoint_config(checkpoint: str | Path) -> Config:
    """The configuration saved with a checkpoint (its ``config.yaml``), its simulator settings
    checked (:func:`~efficientfuser.config.sim_checks.checked_sim_config`)."""
    cfg = load_config(resolve_checkpoint(checkpoint)[1])
    checked_sim_config(cfg)
    return cfg


def check_model(checkpoint: str | Path, backend: Optional[str]) -> None:
    """Load the checkpoint's policy once here, so that a refused file (truncated weights, a
    foreign network, a missing ONNX graph) is one named error before any folder is made or any
    worker starts (a worker that fails to start is restarted by the pool, endlessly)."""
    from efficientfuser.control.policy import DrivingPolicy

    DrivingPolicy.from_checkpoint(checkpoint, backend=backend)
