"""What compare's tables say an APO-MORL run deploys: learned actors, the prior, set points."""

from __future__ import annotations

import pytest

from training.compare import _learned_share, _prior_share


def test_learned_actors_are_told_apart_from_set_points_and_the_prior() -> None:
    run = {"front": {"labels": ["entry0-s22-setpoint21", "entry27-s29-rl-e41", "entry3-s0", "entry4-s29-rl-e41"]}}
    assert _learned_share(run) == pytest.approx(0.5)
    assert _prior_share(run) == pytest.approx(0.25)


def test_a_run_without_labels_serves_nothing_learned() -> None:
    assert _learned_share({"front": {}}) == 0.0


def test_the_tables_name_the_commits_the_runs_came_from() -> None:
    from training.compare import run_commits

    runs = [{"code_commit": "09fa809aaaaa"}, {"code_commit": "09fa809aaaaa"}, {}]
    assert run_commits(runs) == ["09fa809aaaaa: 2 runs", "commit not recorded: 1 runs"]
