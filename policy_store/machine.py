"""The machine a figure or a trained run came from: CPU model, widest SIMD, cores."""

from __future__ import annotations

import os
import platform
from typing import Any


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


#: The widest vector extension first: physics and inference speed (and RL runs' results, which
#: follow float rounding) differ between CPUs that have AVX-512 and those that stop at AVX2.
_SIMD = ("avx512f", "avx2", "avx", "sse4_2", "neon", "asimd")


def cpu_simd(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The widest SIMD extension `cpuinfo` lists, or 'unknown'."""
    try:
        with open(cpuinfo) as f:
            flags = {w for line in f if line.startswith(("flags", "Features")) for w in line.split(":", 1)[1].split()}
    except OSError:
        return "unknown"
    return next((s for s in _SIMD if s in flags), "unknown")


def machine_info() -> dict[str, Any]:
    """What a figure or a trained run depends on: CPU model, its widest SIMD, cores, Python."""
    return {
        "cpu": cpu_model(),
        "simd": cpu_simd(),
        "cores": os.cpu_count(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "node": platform.node(),
    }
