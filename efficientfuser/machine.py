"""The machine a measurement came from, in one line (timings and scores name it).

Cloud VMs often report only a vendor line ("AMD EPYC") for CPUs of different generations that
run the same code at very different speeds, so the line also names the CPU family and model and
the vector extensions that decide the speed of matrix products."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Optional

# flag in /proc/cpuinfo -> what the line calls it; the widest vector unit and the int8 / bf16 units
VECTOR_FLAGS = {"avx512f": "AVX-512", "avx2": "AVX2"}
MATRIX_FLAGS = {"avx512_vnni": "VNNI", "avx_vnni": "VNNI", "avx512_bf16": "BF16", "amx_tile": "AMX"}


def cpuinfo_fields(text: Optional[str] = None) -> dict[str, str]:
    """The first processor's fields of ``/proc/cpuinfo`` (empty where there is none)."""
    if text is None:
        try:
            text = Path("/proc/cpuinfo").read_text()
        except OSError:
            return {}
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip().lower(), value.strip())
    return fields


def cpu_name(fields: Optional[dict[str, str]] = None) -> str:
    """e.g. ``AMD EPYC (family 26 model 2, AVX-512, VNNI, BF16)``; what ``platform`` knows without
    ``/proc/cpuinfo``."""
    fields = cpuinfo_fields() if fields is None else fields
    name = fields.get("model name") or platform.processor() or platform.machine()
    flags = set(fields.get("flags", "").split())
    details = []
    if "cpu family" in fields and "model" in fields:
        details.append(f"family {fields['cpu family']} model {fields['model']}")
    details += [what for flag, what in VECTOR_FLAGS.items() if flag in flags][:1]
    details += list(dict.fromkeys(what for flag, what in MATRIX_FLAGS.items() if flag in flags))
    return f"{name} ({', '.join(details)})" if details else name


def machine_name() -> str:
    """e.g. ``AMD EPYC (family 25 model 1, AVX2), 2 cores``."""
    return f"{cpu_name()}, {os.cpu_count() or 1} cores"
