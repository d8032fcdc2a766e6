"""Train one --algo on the smoke budget in a subprocess, and the checks every algorithm's evaluation passes.

Shared by test_algorithms.py (ours and the evolutionary baselines) and test_algorithms_rl.py
(the RL baselines): two files, so that the suite's two workers (--dist loadfile) each take one.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest


def train_smoke(algo: str, out: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "apo_morl",
            "train",
            "--algo",
            algo,
            "--seed",
            "0",
            "--budget",
            "smoke",
            "--out",
            str(out),
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )


def trained_and_evaluated(algo: str, out: Path) -> dict[str, Any]:
    """Train `algo` into `out` and check its held-out evaluation; returns evaluation.json."""
    res = train_smoke(algo, out)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    result: dict[str, Any] = json.loads((out / "evaluation.json").read_text())
    m = result["metrics"]
    assert 0.0 <= m["hypervolume"] <= 1.0
    assert m["hypervolume_pymoo"] == pytest.approx(m["hypervolume"], abs=1e-9)
    assert len(result["points"]) == 3
    if algo != "scripted":
        assert result["ticks"] > 0
    return result
