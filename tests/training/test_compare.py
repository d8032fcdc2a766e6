"""`apo-morl compare` writes raw JSON, tables and plots (the Ray path: test_compare_ray.py)."""

from __future__ import annotations

import csv
import re
import subprocess
import sys
from pathlib import Path

import pytest


def _compare(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "apo_morl",
            "compare",
            "--algos",
            "apo-morl,scripted,nsga2",
            "--seeds",
            "2",
            "--budget",
            "smoke",
            "--out",
            str(out),
            "--no-progress",
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=1800,
        check=False,
    )


@pytest.mark.slow
def test_compare_local_pool(tmp_path: Path) -> None:
    res = _compare(tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    assert len(list((tmp_path / "raw").glob("*.json"))) == 6
    md = (tmp_path / "results.md").read_text()
    assert "| apo-morl | 2 |" in md and "Mann-Whitney" in md and "Cohen's d" in md
    assert "apo-morl serves" in md and "with snapshot 0" in md
    # Wins, ties and losses against the scripted controller cover the 3 smoke preferences.
    m = re.search(r"\| apo-morl \| 2 \| (\d+) / (\d+) / (\d+) \|", md)
    assert m is not None and sum(int(x) for x in m.groups()) == 3, md
    assert "| scripted | 2 | (baseline) |" in md
    # The bars: nsga2 is judged, spea2 (not in this comparison) is not, 2 seeds miss the 10 asked for.
    assert "## The bars" in md and "| apo-morl | mean hypervolume >= nsga2's |" in md
    assert "| apo-morl | mean utility >= spea2's | spea2 not compared | not judged |" in md
    assert "| apo-morl | 10 training seeds | 2 | **missed** |" in md
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert {r["algorithm"] for r in rows} == {"apo-morl", "scripted", "nsga2"}
    for png in ("hv_boxplot.png", "convergence.png", "front_projections.png", "parallel_coordinates.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A second call finds every run done and only rebuilds the tables.
    again = _compare(tmp_path)
    assert again.returncode == 0


def test_no_run_writes_interim_tables_from_the_finished_runs_only(tmp_path: Path) -> None:
    import shutil

    raw = Path(__file__).resolve().parents[2] / "docs" / "results" / "compare_small_interim_1225" / "raw"
    (tmp_path / "raw").mkdir()
    for algo in ("scripted", "spea2"):
        shutil.copy(raw / f"{algo}_seed0.json", tmp_path / "raw")
    res = _compare(tmp_path, "--no-run")  # asks for apo-morl, scripted and nsga2 on 2 seeds
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    assert not (tmp_path / "runs").exists()  # nothing trained
    md = (tmp_path / "results.md").read_text()
    assert "| scripted | 1 |" in md and "nsga2" not in md.split("## Hypervolume")[1].split("##")[0]
    assert "| apo-morl | 10 training seeds | 0 | not judged |" in md
