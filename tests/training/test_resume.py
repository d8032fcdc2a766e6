"""A run resumed from its checkpoint: a finished one goes straight to its outputs, unchanged."""

from __future__ import annotations

import json
from pathlib import Path

from sim_client.config import CellConfig
from training.apo_morl import ApoMorlTrainer
from training.baselines.apo import config_for
from training.interface import TrainRequest

CELL = CellConfig(time_cap=6.0)


def _trainer(out: Path) -> ApoMorlTrainer:
    cfg = config_for(TrainRequest("apo-morl", 5, 1_200, out, cell_config=CELL))
    return ApoMorlTrainer(cfg, out, CELL)


def test_a_finished_run_resumes_without_racing_or_certifying_again(tmp_path: Path) -> None:
    first = _trainer(tmp_path).run(progress=False)
    assert first["certification"] is not None and first["selection_episodes"] > 0

    again = _trainer(tmp_path)
    again.load_checkpoint()
    assert again.state.final_round and again.certification is not None
    second = again.run(progress=False)
    # No selection episode ran again, and the certification (its wall time included) is the first one.
    for key in ("episodes", "ticks", "selection_ticks", "selection_episodes", "certification"):
        assert second[key] == first[key], key
    assert json.dumps(second["archive"]) == json.dumps(first["archive"])
