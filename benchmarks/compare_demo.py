"""Whether two ``make demo`` output folders hold the same results: every field of each
results.json and of summary.json but timings and paths, the trained weights byte for byte, and
every collected data file. A refactor must leave them equal on the same machine.

    .venv/bin/python benchmarks/compare_demo.py BEFORE/outputs/demo AFTER/outputs/demo
"""

import hashlib
import json
import sys
from pathlib import Path

from efficientfuser.eval.records import without_fields

A, B = Path(sys.argv[1]), Path(sys.argv[2])
SKIP = {"duration_system", "wall_s", "checkpoint"}


def strip(x):
    return without_fields(x, SKIP)


def digest(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


bad = 0
for rel in ["model/results.json", "expert/results.json", "baseline/results.json", "summary.json"]:
    same = strip(json.loads((A / rel).read_text())) == strip(json.loads((B / rel).read_text()))
    print(f"{rel}: {'identical' if same else 'DIFFERENT'}")
    bad += not same
for pattern in ["**/model.safetensors", "data/**/*.npz", "data/**/*.json", "heldout/**/*.json", "data/**/*.png"]:
    fa = {p.relative_to(A): digest(p) for p in A.glob(pattern)}
    fb = {p.relative_to(B): digest(p) for p in B.glob(pattern)}
    same = fa == fb
    print(f"{pattern}: {len(fa)} vs {len(fb)} files, {'identical' if same else 'DIFFERENT'}")
    bad += not same
sys.exit(1 if bad else 0)
