"""`apo-morl compare --ray` runs on a local Ray instance (its own file: the suite's workers share the load)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_compare_on_local_ray(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "apo_morl",
            "compare",
            "--algos",
            "scripted,nsga2",
            "--seeds",
            "1",
            "--budget",
            "smoke",
            "--out",
            str(tmp_path),
            "--ray",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=1200,
        check=False,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    assert (tmp_path / "raw" / "nsga2_seed0.json").exists()
    assert (tmp_path / "results.md").exists()
