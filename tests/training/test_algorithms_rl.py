"""The RL baselines train and evaluate end to end on the smoke budget, in a subprocess."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.training.smoke import trained_and_evaluated

ALGOS = ("ppo", "ddpg", "sac", "capql", "gpi-ls")


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_algo_smoke_budget(algo: str, tmp_path: Path) -> None:
    if algo in ("capql", "gpi-ls"):
        pytest.importorskip("morl_baselines", reason="the optional 'peers' extra is not installed")
    trained_and_evaluated(algo, tmp_path / algo)
