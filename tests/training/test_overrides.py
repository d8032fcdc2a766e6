"""APO-MORL config overrides for experiments: typed, and refused when unknown."""

from __future__ import annotations

from pathlib import Path

import pytest
import typer

from training.baselines.apo import config_for
from training.cli import parse_overrides
from training.interface import TrainRequest


def test_an_override_sets_the_field_with_its_type(tmp_path: Path) -> None:
    req = TrainRequest("apo-morl", 0, 60_000, tmp_path, overrides={"updates_per_decision": "4", "prior_coef": "0.2"})
    cfg = config_for(req)
    assert cfg.updates_per_decision == 4 and isinstance(cfg.updates_per_decision, int)
    assert cfg.prior_coef == 0.2


def test_an_unknown_field_is_refused_by_name(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="'updates_per_tick'"):
        config_for(TrainRequest("apo-morl", 0, 60_000, tmp_path, overrides={"updates_per_tick": "4"}))
    with pytest.raises(typer.BadParameter, match="KEY=VALUE"):
        parse_overrides(["updates_per_decision4"])
    assert parse_overrides(["updates_per_decision = 4"]) == {"updates_per_decision": "4"}


def test_a_choice_field_takes_only_its_choices(tmp_path: Path) -> None:
    cfg = config_for(TrainRequest("apo-morl", 0, 60_000, tmp_path, overrides={"grid": "coarse"}))
    assert cfg.grid == "coarse"
    with pytest.raises(ValueError, match="'grid' is one of full, coarse; got 'fine'"):
        config_for(TrainRequest("apo-morl", 0, 60_000, tmp_path, overrides={"grid": "fine"}))


def test_only_a_tick_budget_up_to_5000_is_a_smoke_run(tmp_path: Path) -> None:
    assert TrainRequest("nsga2", 0, 3_000, tmp_path).is_smoke
    assert TrainRequest("nsga2", 0, 5_000, tmp_path).is_smoke
    assert not TrainRequest("nsga2", 0, 5_001, tmp_path).is_smoke
    # An episode cap is an experiment, not a smoke run, whatever the ticks.
    assert not TrainRequest("apo-morl", 0, 3_000, tmp_path, episodes=2).is_smoke
    assert config_for(TrainRequest("apo-morl", 0, 3_000, tmp_path)).grid == "coarse"
    assert config_for(TrainRequest("apo-morl", 0, 60_000, tmp_path)).grid == "full"
