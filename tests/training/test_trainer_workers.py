"""A training run on two worker processes gives, to the bit, what it gives in one.

The first stage's set-point episodes and the race's screening episodes run ahead
on the workers when there are several (training.apo_morl); the archive, the
stored estimates, the training log and the tick counts must not change.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from sim_client.config import CellConfig
from training.apo_morl import ApoMorlTrainer
from training.baselines.apo import config_for
from training.interface import TrainRequest

#: Log columns that measure the machine (times and rates), not the run.
TIMING = {"wall_s", "updates_per_s", "ticks_per_s"}


def _train(out: Path, workers: int) -> tuple[dict[str, Any], list[dict[str, str]]]:
    # Episodes of 6 s: the race still ranks them (a part or two is placed), and the test stays short.
    cell = CellConfig(time_cap=6.0)
    cfg = config_for(TrainRequest("apo-morl", 3, 1_200, out, cell_config=cell))
    # Enough racing that screens are batched and some candidates get past them.
    cfg.archive_episodes, cfg.archive_screen, cfg.setpoint_initial, cfg.setpoint_batch = 3, 2, 3, 3
    summary = ApoMorlTrainer(cfg, out, cell, workers=workers).run(progress=False)
    rows = [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader((out / "train_log.csv").open())]
    return summary, rows


def test_two_workers_train_what_one_process_trains(tmp_path: Path) -> None:
    one, log_one = _train(tmp_path / "one", workers=1)
    two, log_two = _train(tmp_path / "two", workers=2)
    assert log_two == log_one
    assert len(log_one) >= 4 and {r["stage"] for r in log_one} == {"1", "3"}
    for key in ("episodes", "ticks", "selection_ticks", "selection_episodes", "refused_for_collisions", "constants"):
        assert two[key] == one[key], key
    assert json.dumps(two["archive"]) == json.dumps(one["archive"])
    assert len(one["archive"]) > 0 and one["selection_episodes"] > 0
    assert two["hv_curve"][-1]["hv"] == one["hv_curve"][-1]["hv"]
    assert one["learner"]["unused_ticks"] == 0  # one process runs nothing ahead
