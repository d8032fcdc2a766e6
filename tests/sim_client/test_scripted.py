"""The scripted baseline meets the cell's acceptance figures (issue: sorting cell)."""

from __future__ import annotations

import pytest

from sim_client.cell import Cell
from sim_client.runner import aggregate, run_episode
from sim_client.scripted import ScriptedPolicy


@pytest.mark.slow
def test_scripted_controller_at_nominal_belt_speed() -> None:
    cell = Cell()
    results = [run_episode(cell, ScriptedPolicy(0.3), seed) for seed in range(1000, 1010)]
    agg = aggregate(results)
    assert agg["success_rate_overall"] >= 0.99
    assert agg["misrouted"] == 0
    assert agg["collisions"] == 0
    assert agg["placement_error_mm"] <= 3.0
    assert agg["cycle_time_s"] <= 6.5
    assert agg["classification_accuracy"] >= 0.99
