"""Long runs under arbitrary actions stay finite and keep the books consistent."""

from __future__ import annotations

import numpy as np

from sim_client.cell import Cell
from sim_client.config import CellConfig


def test_no_nan_over_long_random_runs() -> None:
    cell = Cell(CellConfig(time_cap=90.0))
    rng = np.random.default_rng(7)
    for seed in (1, 2):
        cell.reset(seed, rng.dirichlet(np.ones(6)))
        action = rng.uniform(-1, 1, 10)
        while True:
            if rng.random() < 0.05:
                action = rng.uniform(-1, 1, 10)  # settings that change every second or so
            result = cell.step(action.astype(np.float32))
            obs = cell.observation()
            assert np.all(np.isfinite(obs))
            assert np.all(np.isfinite(result.reward))
            assert np.all(np.isfinite(cell.data.qpos)) and np.all(np.isfinite(cell.data.qvel))
            if result.terminated or result.truncated:
                break
        k = cell.kpi
        assert k.resolved <= 12
        assert k.placed_ok + k.misrouted == len(k.pose_errors_mm) + k.misrouted
        assert np.isfinite(k.energy) and k.energy > 0
