"""The drives an evaluation has finished, kept until its results file is written.

``evaluate`` records each drive as it finishes, atomically, in ``<out>.drives/`` beside its
results file ``<out>``: ``<position>.json`` holds the record of the route at that position of
the run's route list, and ``job.json`` names the evaluation the drives belong to (the driver,
the routes, the driver's configuration and, for a model, the sizes and times of its checkpoint
files). An evaluation that was stopped (Ctrl-C, SIGTERM, a crash) and is run again with the
same arguments drives only the routes without a record, and writes the results file an
uninterrupted run writes (route order included; only the drives' wall-clock times differ).
Once the results file is written the folder is removed. Drives of another evaluation found
there are discarded, with a warning line.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import sys
from pathlib import Path

from efficientfuser import safe_json
from efficientfuser.atomic import write_text
from efficientfuser.checkpoint import resolve_checkpoint
from efficientfuser.eval.records import ResultsError, validate_record
from efficientfuser.sim.driver_factory import DriverSpec
from efficientfuser.sim.suites import Route

DRIVES_SUFFIX = ".drives"
JOB_FILE = "job.json"
DRIVE_NAME = re.compile(r"[0-9]{5}\.json")


def drives_folder(out: Path) -> Path:
    """Where the finished drives of an evaluation writing ``out`` are kept."""
    return out.with_name(out.name + DRIVES_SUFFIX)


def _file_stamps(spec: DriverSpec) -> list:
    """(path, size, mtime) of the model's weights, config and graph files: a checkpoint trained,
    calibrated or exported again is another evaluation."""
    if spec.checkpoint is None:
        return []
    weights, config = resolve_checkpoint(spec.checkpoint)
    graph = Path(spec.cfg.control.onnx_path or "model.onnx")
    graph = graph if graph.is_absolute() else weights.parent / graph
    files = [weights, config, *(sorted(p for p in graph.rglob("*") if p.is_file()) if graph.is_dir() else [graph])]
    return [[str(p.resolve()), p.stat().st_size, p.stat().st_mtime_ns] for p in files if p.is_file()]


def job_digest(spec: DriverSpec, routes: list[Route]) -> str:
    """What an evaluation is, as a digest: its driver and world, and the routes it drives."""
    job = {
        "driver": spec.name,
        "backend": spec.backend,
        "config": spec.cfg.to_dict(),
        "files": _file_stamps(spec),
        "routes": [[r.route_id, r.index, r.seed] for r in routes],
    }
    return hashlib.sha256(json.dumps(job, sort_keys=True, default=str).encode()).hexdigest()


class DriveLog:
    """The finished drives of one evaluation (see the module docstring)."""

    def __init__(self, out: Path, spec: DriverSpec, routes: list[Route]) -> None:
        self.folder = drives_folder(Path(out))
        self.routes = routes
        self.job = {"driver": spec.name, "checkpoint": spec.checkpoint, "digest": job_digest(spec, routes)}

    def open(self) -> dict[int, dict]:
        """The records of the drives finished before, by position; the folder made ready."""
        done: dict[int, dict] = {}
        if self._ours():
            done = {int(p.stem): self._read(p) for p in sorted(self.folder.iterdir()) if DRIVE_NAME.fullmatch(p.name)}
        elif self.folder.exists():
            if not (self.folder / JOB_FILE).exists() and any(self.folder.iterdir()):
                raise ResultsError(f"{self.folder}: not a folder of drives (no {JOB_FILE}); move it away")
            print(f"warning: {self.folder}: drives of another evaluation; discarded", file=sys.stderr)
            shutil.rmtree(self.folder)
        if not done and not self.folder.exists():
            self.folder.mkdir(parents=True)
            write_text(self.folder / JOB_FILE, json.dumps(self.job, indent=2))
        if done:
            print(f"{self.folder}: {len(done)} of {len(self.routes)} drives done before", file=sys.stderr)
        return done

    def _ours(self) -> bool:
        try:
            return safe_json.read_json(self.folder / JOB_FILE) == self.job
        except (OSError, ValueError):  # none, or not one this code wrote
            return False

    def _read(self, path: Path) -> dict:
        pos = int(path.stem)
        try:
            record = validate_record(safe_json.read_json(path), str(path), pos)
        except safe_json.JSONFileError as exc:
            raise ResultsError(f"{exc}; delete it to drive that route again") from None
        route = self.routes[pos] if pos < len(self.routes) else None
        if route is None or (record["route_id"], record["index"]) != (route.route_id, route.index):
            raise ResultsError(f"{path}: not the record of route {pos} of this evaluation; delete it to drive it again")
        return record

    def keep(self, pos: int, record: dict) -> None:
        """Record the drive of the route at ``pos``, atomically."""
        write_text(self.folder / f"{pos:05d}.json", json.dumps(record))

    def close(self) -> None:
        """The results file is written: the drives are no longer needed."""
        shutil.rmtree(self.folder, ignore_errors=True)
