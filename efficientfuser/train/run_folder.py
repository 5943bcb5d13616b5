"""What ``train`` may do to its output folder, decided before it writes there.

* A folder that already holds a run (its ``config.yaml``, ``last/``, ``best/`` or resume point)
  is refused unless the call continues it (``--resume``) or says to start it again
  (``--overwrite``, which removes the old run's weights, resume point and config first; its
  ``tb/`` and ``csv/`` logs stay, Lightning numbers the new run's versions after them).
* A resume keeps the run's recipe: the settings given must equal those in the run's
  ``config.yaml`` except the ones in :data:`RESUME_MAY_CHANGE`, which change how long or how
  the run goes on, never what it computes per step. Anything else is refused, named.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Optional

from efficientfuser.config import Config, ConfigError, config_from_dict, load_config
from efficientfuser.errors import CommandError
from efficientfuser.train.resume import RESUME_FILE

# what marks a folder as holding a run, and what --overwrite removes
RUN_ENTRIES = ("config.yaml", "last", "best", RESUME_FILE.as_posix())

# the settings a resume may change: how many epochs or steps, the loader's worker count, and
# how often resume points are written; the recipe's name and free-form notes are the run's own
RESUME_MAY_CHANGE = (
    "train.epochs",
    "train.max_steps",
    "train.num_workers",
    "train.checkpoint_every_epochs",
    "train.checkpoint_every_steps",
)
RESUME_KEEPS_RUNS = ("name", "extra")


def lead_process() -> bool:
    """Whether this is the process a user started, not a rank Lightning's DDP launcher or a
    cluster launcher started (those run the same command in the same folder)."""
    return all(os.environ.get(key, "0") == "0" for key in ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK"))


def run_entries(out: Path) -> list[str]:
    """The entries of a run that ``out`` holds (none: no run there)."""
    return [name for name in RUN_ENTRIES if (out / name).exists()]


def claim_folder(out: Path, resume: Optional[Path], overwrite: bool) -> None:
    """Refuse an ``out`` that holds a run unless resumed or overwritten; clear it to overwrite."""
    found = run_entries(out)
    if not found or resume is not None:
        return
    if not overwrite:
        raise CommandError(
            f"--out {out}: holds a run already ({', '.join(found)}); continue it with --resume "
            f"{out / RESUME_FILE}, start it again with --overwrite, or give another --out"
        )
    for name in found:
        path = out / name
        shutil.rmtree(path) if path.is_dir() else path.unlink()


def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested mapping as ``{dotted.key: value}``."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict) and value:
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _run_config_file(out: Path, resume: Path) -> Optional[Path]:
    """The run's ``config.yaml``: in ``out``, else beside the resume point's run."""
    run = resume.parent.parent if resume.parent.name == RESUME_FILE.parent.name else None
    for path in (out / "config.yaml", run / "config.yaml" if run is not None else None):
        if path is not None and path.is_file():
            return path
    return None


def resumed_config(cfg: Config, out: Path, resume: Optional[Path]) -> Config:
    """The configuration a run continues with: the run's own, with what :data:`RESUME_MAY_CHANGE`
    lets ``cfg`` change; ``cfg`` itself for a fresh run or a run without a ``config.yaml``."""
    path = _run_config_file(out, Path(resume)) if resume is not None else None
    if path is None:
        return cfg
    run, given = load_config(path).to_dict(), cfg.to_dict()
    theirs, ours = flatten(run), flatten(given)
    changed = [
        k
        for k in sorted(set(theirs) | set(ours))
        if k not in RESUME_MAY_CHANGE
        and k.split(".")[0] not in RESUME_KEEPS_RUNS
        and theirs.get(k, "(none)") != ours.get(k, "(none)")
    ]
    if changed:
        shown = ", ".join(f"{k} (run: {theirs.get(k)!r}, given: {ours.get(k)!r})" for k in changed[:4])
        more = f" and {len(changed) - 4} more" if len(changed) > 4 else ""
        raise ConfigError(
            f"--resume: the settings differ from the run's {path}: {shown}{more}; a resume keeps "
            f"the run's recipe and may change only {', '.join(RESUME_MAY_CHANGE)}"
        )
    for key in RESUME_MAY_CHANGE:
        section, field = key.split(".")
        run[section][field] = given[section][field]
    return config_from_dict(run)
