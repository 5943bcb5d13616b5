"""The wheel ships the recipes: built from a copy of the sources (nothing downloaded, nothing
written into the checkout), installed into an empty folder, it loads every recipe by name from
another folder."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

from efficientfuser.config import recipe_names

ROOT = Path(__file__).resolve().parents[1]

LOAD_EVERY_RECIPE = """
import sys
import efficientfuser
from efficientfuser.config import load_config, recipe_names
names = recipe_names()
for name in names:
    assert load_config(name).name == name, name
print(efficientfuser.__file__)
print(" ".join(names))
"""


def _wheel(tmp_path: Path) -> Path:
    source = tmp_path / "source"
    source.mkdir()
    shutil.copy2(ROOT / "pyproject.toml", source / "pyproject.toml")
    shutil.copytree(
        ROOT / "efficientfuser", source / "efficientfuser", ignore=shutil.ignore_patterns("__pycache__", "*.pyc")
    )
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--wheel-dir",
            str(tmp_path / "dist"),
            str(source),
        ],
        check=True,
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    (wheel,) = (tmp_path / "dist").glob("efficientfuser-*.whl")
    return wheel


def test_the_installed_wheel_loads_every_recipe(tmp_path):
    wheel = _wheel(tmp_path)
    shipped = {Path(n).stem for n in zipfile.ZipFile(wheel).namelist() if n.startswith("efficientfuser/recipes/")}
    assert shipped == set(recipe_names())
    target = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-index",
            "--no-compile",
            "--target",
            str(target),
            str(wheel),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    done = subprocess.run(
        [sys.executable, "-c", LOAD_EVERY_RECIPE],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        env={**env, "PYTHONPATH": str(target), "PYTHONDONTWRITEBYTECODE": "1"},
    )
    assert done.returncode == 0, done.stderr
    where, names = done.stdout.splitlines()
    assert Path(where).is_relative_to(target)  # the installed copy, not the checkout
    assert names.split() == recipe_names()
