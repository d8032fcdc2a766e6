"""Long runs under arbitrary actions stay finite, collision-free, and keep the books consistent."""

from __future__ import annotations

import numpy as np

from sim_client import layout
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.control import DeployedPolicy


class _Jittery:
    """A random setting per episode, moved at random every decision (a badly trained policy)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.base = rng.uniform(-1, 1, layout.ACTION.size)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.clip(self.base + self.rng.normal(0.0, 0.5, self.base.size), -1, 1).astype(np.float32)


def test_random_changing_settings_stay_finite_collision_free_and_accounted() -> None:
    cell = Cell(CellConfig(time_cap=90.0))
    stack = DeployedPolicy(cell)
    rng = np.random.default_rng(7)
    collisions = 0
    longest_phase = 0
    for seed in (1, 2, 3):
        policy = _Jittery(rng)
        stack.reset(seed, rng.dirichlet(np.ones(6)))
        while True:
            out = stack.tick(policy)
            longest_phase = max(longest_phase, cell.controller.ticks_in_phase)
            assert np.all(np.isfinite(cell.observation()))
            assert np.all(np.isfinite(out.result.reward))
            assert np.all(np.isfinite(cell.data.qpos)) and np.all(np.isfinite(cell.data.qvel))
            if out.result.terminated or out.result.truncated:
                break
        k = cell.kpi
        # The KPI counters agree with the parts' own ground-truth states.
        states = [p.state for p in cell.parts]
        assert k.placed_ok == states.count("placed")
        assert k.misrouted == states.count("misrouted")
        assert k.dropped == states.count("dropped")
        assert k.missed == states.count("missed")
        assert len(k.pose_errors_mm) == k.placed_ok
        assert k.placed_ok > 0 and np.isfinite(k.energy) and k.energy > 0
        collisions += k.collisions
    # The controller holds per-part and per-move set points, so changing the action
    # every 0.25 s never bends a move into the belt or a table; and it never stalls.
    assert collisions == 0
    assert longest_phase * cell.cfg.ctrl_dt < 20.0
