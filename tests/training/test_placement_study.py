"""The placement study: the cell records each placement's kind, and the definitions compute what they say."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sim_client import specs
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.control import DeployedPolicy
from sim_client.scripted import scripted_action
from training.baselines.evolutionary import FixedAction
from training.placement_study import DEFINITIONS, Placement, kind_means, seed_shares


def test_the_cell_records_the_kind_of_every_placement() -> None:
    cell = Cell(CellConfig(time_cap=25.0))
    DeployedPolicy(cell).run_episode(FixedAction(scripted_action()), 73_000, np.full(6, 1 / 6))
    k = cell.kpi
    assert k.placed_ok >= 2
    assert len(k.placed_kinds) == len(k.pose_errors_mm) == k.placed_ok
    assert set(k.placed_kinds) <= {t.name for t in specs.OBJECT_TYPES}


def test_definitions_on_a_known_episode() -> None:
    ep = [Placement("cube", 1.0, 1.0), Placement("cube", 1.0, 3.0), Placement("prism", 2.0, 8.0)]
    by_kind = {"cube": 2.0, "prism": 4.0}
    got = {name: f(ep, by_kind) for name, f in DEFINITIONS.items()}
    assert got["mean pose error (the score)"] == pytest.approx(4.0)
    assert got["median pose error"] == pytest.approx(3.0)
    assert got["mean position error"] == pytest.approx(4.0 / 3.0)
    assert got["mean of the kinds' means"] == pytest.approx((2.0 + 8.0) / 2)
    assert got["relative to the kind's mean"] == pytest.approx((0.5 + 1.5 + 2.0) / 3)
    assert kind_means([ep]) == {"cube": pytest.approx(2.0), "prism": pytest.approx(8.0)}


def test_a_seed_that_is_bad_for_every_policy_shows_in_the_seed_share() -> None:
    # Two policies (0.5 and 1.5 mm) on three seeds; the third adds 3 mm to both. In mm², the
    # policy sum of squares is 3 x (0.5² + 0.5²) = 1.5, the seed one 2 x (1 + 1 + 4) = 12.
    def episode(base: float) -> list[Placement]:
        return [Placement("cube", base, base)] * 4

    table = [[episode(0.5), episode(0.5), episode(3.5)], [episode(1.5), episode(1.5), episode(4.5)]]
    shares = seed_shares(table, worst_mm=8.0)["mean pose error (the score)"]
    assert shares["seed"] == pytest.approx(12 / 13.5) and shares["policy"] == pytest.approx(1.5 / 13.5)
    assert shares["residual"] == pytest.approx(0.0, abs=1e-12)


def test_without_camera_noise_the_same_episode_places_differently() -> None:
    from training.placement_study import _placements

    archive = str(Path(__file__).resolve().parents[2] / "policy_store" / "default_archive")
    noisy = _placements(archive, "scripted", [73_000])[0]
    clean = _placements(archive, "scripted", [73_000], camera_noise=False)[0]
    assert len(noisy) >= 10 and len(clean) >= 10
    # The noise moves where the parts end up; the noise-free camera is no less precise on average.
    assert [p.pose_mm for p in clean] != [p.pose_mm for p in noisy]
    assert np.mean([p.pose_mm for p in clean]) < np.mean([p.pose_mm for p in noisy]) + 0.2
