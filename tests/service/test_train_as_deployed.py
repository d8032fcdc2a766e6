"""Train as deployed: one archive entry on one seed scores the same in the trainer's evaluation and in the service.

Both run the entry's ONNX graph through sim_client.control (a decision every
decision_ticks, the safety filter in the cell); the service through its control
core's tick (service/core.py: what the core process runs every 50 ms), with its fallback
guard, its warm-up pass before each decision and its episode bookkeeping. The learned
case uses a network of the exported actor's shape when the default archive has no
learned entry (the certified one serves set points only), so it never skips.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from policy_store import PolicyStore
from service.core import ControlCore, CoreConfig
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.layout import layouts_dict
from tests.service.conftest import make_archive
from training.evaluate import run_episodes

DEFAULT_ARCHIVE = Path(__file__).resolve().parents[2] / "policy_store" / "default_archive"
SEED = 60_123
TOTALS = ("placed_ok", "misrouted", "dropped", "missed", "collisions")


def _store(archive: Path = DEFAULT_ARCHIVE) -> PolicyStore:
    store = PolicyStore(layouts_dict(), expected_config_hash=CellConfig().config_hash())
    store.load(archive)
    return store


def _learned_index(store: PolicyStore) -> int | None:
    kinds = store.active.manifest.training.get("entry_kinds", {})
    for i, e in enumerate(store.active.entries):
        if kinds.get(e.id.split("-")[0], "").startswith("rl"):
            return i
    return None


def _archive_and_entry(learned: bool, tmp_path: Path) -> tuple[Path, PolicyStore, int]:
    """A learned (state-dependent) entry of the default archive, else a network of the exported
    actor's shape (a synthetic MLP: its action depends on the whole observation); or a
    constant set point of the default archive."""
    store = _store()
    if learned:
        i = _learned_index(store)
        if i is None:  # the certified default archive serves set points only
            archive = make_archive(tmp_path / "mlp", n_entries=2)
            return archive, _store(archive), 0
        return DEFAULT_ARCHIVE, store, i
    kinds = store.active.manifest.training.get("entry_kinds", {})
    i = next(i for i, e in enumerate(store.active.entries) if not kinds.get(e.id.split("-")[0], "").startswith("rl"))
    return DEFAULT_ARCHIVE, store, i


@pytest.mark.parametrize("learned", [True, False], ids=["learned", "constant"])
def test_the_same_entry_and_seed_give_the_same_kpis(learned: bool, tmp_path: Path) -> None:
    archive, store, index = _archive_and_entry(learned, tmp_path)
    entry = store.active.entries[index]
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
            archive=str(archive),
            entry=entry.id,
            run="running",
        )
    )
    ticks = 0
    while core.totals["episodes"] == 0:
        if core.stack.decides_next:
            core.warm()  # as `serve` does before each deciding tick
        core.tick()
        ticks += 1
    assert ticks == round(kpis["time_s"] / CellConfig().ctrl_dt)
    for key in TOTALS:
        assert core.totals[key] == kpis[key], key
    assert core.totals["energy_j"] == pytest.approx(kpis["energy_j"], rel=1e-12)
