"""Train as deployed: one archive entry on one seed scores the same in the trainer's evaluation and in the service.

Both run the entry's ONNX graph through sim_client.control (a decision every
decision_ticks, the safety filter in the cell); the service through its control
core's tick (service/core.py: what the core process runs every 50 ms), with its fallback
guard and its episode bookkeeping.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from policy_store import PolicyStore
from service.core import ControlCore, CoreConfig
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.layout import layouts_dict
from training.evaluate import run_episodes

DEFAULT_ARCHIVE = Path(__file__).resolve().parents[2] / "policy_store" / "default_archive"
SEED = 60_123
TOTALS = ("placed_ok", "misrouted", "dropped", "missed", "collisions")


def _store() -> PolicyStore:
    store = PolicyStore(layouts_dict(), expected_config_hash=CellConfig().config_hash())
    store.load(DEFAULT_ARCHIVE)
    return store


def _pick(store: PolicyStore, learned: bool) -> int:
    """Index of an entry with a learned (state-dependent) policy, or of a constant set point."""
    kinds = store.active.manifest.training.get("entry_kinds", {})
    for i, e in enumerate(store.active.entries):
        if kinds.get(e.id.split("-")[0], "").startswith("rl") == learned:
            return i
    pytest.skip(f"the default archive has no {'learned' if learned else 'constant'} entry")


@pytest.mark.parametrize("learned", [True, False], ids=["learned", "constant"])
def test_the_same_entry_and_seed_give_the_same_kpis(learned: bool) -> None:
    store = _store()
    entry = store.active.entries[_pick(store, learned)]
    # The trainer's evaluation.
    ((_, kpis),) = run_episodes(entry, entry.weights, [SEED], Cell(CellConfig()))
    # The service's control core on the same entry, its first episode on the same seed.
    core = ControlCore(
        CoreConfig(
            period=0.05,
            seed=SEED,
            cell=CellConfig(),
            layouts=store.expected_layouts,
            config_hash=store.expected_config_hash,
            archive=str(DEFAULT_ARCHIVE),
            entry=entry.id,
            run="running",
        )
    )
    ticks = 0
    while core.totals["episodes"] == 0:
        core.tick()
        ticks += 1
    assert ticks == round(kpis["time_s"] / CellConfig().ctrl_dt)
    for key in TOTALS:
        assert core.totals[key] == kpis[key], key
    assert core.totals["energy_j"] == pytest.approx(kpis["energy_j"], rel=1e-12)
