"""Every --algo trains and evaluates end to end on the smoke budget, in a subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ALGOS = ("apo-morl", "scripted", "ppo", "ddpg", "sac", "nsga2", "spea2", "moead", "capql", "gpi-ls")


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_algo_smoke_budget(algo: str, tmp_path: Path) -> None:
    if algo in ("capql", "gpi-ls"):
        pytest.importorskip("morl_baselines", reason="the optional 'peers' extra is not installed")
    out = tmp_path / algo
    res = subprocess.run(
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
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    result = json.loads((out / "evaluation.json").read_text())
    m = result["metrics"]
    assert 0.0 <= m["hypervolume"] <= 1.0
    assert m["hypervolume_pymoo"] == pytest.approx(m["hypervolume"], abs=1e-9)
    assert len(result["points"]) == 3
    if algo != "scripted":
        assert result["ticks"] > 0
    if algo in ("nsga2", "spea2", "moead"):
        # The tick budget (3 000 on smoke), overshot by at most the last rollout (20 s = 400 ticks).
        assert 3_000 <= result["ticks"] <= 3_400
    if algo == "apo-morl":
        run = json.loads((out / "run.json").read_text())
        # Every grid preference has an entry; the scripted set point was raced in.
        assert len(run["archive"]) == len(run["grid"])
        assert any(e["label"] == "scripted" for e in run["archive"]) or run["refused_for_collisions"] == 0
        assert all(e["collisions"] == 0 for e in run["archive"])
        assert run["selection_ticks"] > 0 and run["learner"]["updates"] > 0
        # The utility rule reuses this run: same training, another deployment.
        res = _train("apo-morl-utility", out)
        assert res.returncode == 0, res.stderr[-4000:]
        util = json.loads((out / "evaluation.json").read_text())
        assert util["ticks"] == result["ticks"]
        assert len(util["points"]) == 3


def _train(algo: str, out: Path) -> subprocess.CompletedProcess[str]:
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


def test_utility_rule_needs_a_finished_run(tmp_path: Path) -> None:
    res = _train("apo-morl-utility", tmp_path / "empty")
    assert res.returncode != 0
    assert "train apo-morl first" in res.stderr + res.stdout


def test_unknown_algo_is_refused(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "apo_morl", "train", "--algo", "magic", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert res.returncode != 0
    assert "unknown algorithm" in res.stdout + res.stderr
