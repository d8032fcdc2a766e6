"""A run resumed from its checkpoint: a finished one goes straight to its outputs, unchanged; more
budget trains on and races and certifies again; other certification settings or grid are not reused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from sim_client.config import CellConfig
from training import selection_pool
from training.apo_morl import ApoMorlTrainer
from training.baselines.apo import config_for
from training.episode_store import EpisodeStore
from training.interface import TrainRequest
from training.selection_pool import SelectionPool

CELL = CellConfig(time_cap=6.0)


def _trainer(out: Path, ticks: int = 1_200, **overrides: str) -> ApoMorlTrainer:
    cfg = config_for(TrainRequest("apo-morl", 5, ticks, out, cell_config=CELL, overrides=dict(overrides)))
    return ApoMorlTrainer(cfg, out, CELL)


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("finished")
    return out, _trainer(out).run(progress=False)


def _copy(finished: tuple[Path, dict[str, Any]], tmp_path: Path) -> Path:
    return Path(shutil.copytree(finished[0], tmp_path / "run"))


def test_a_finished_run_resumes_without_racing_or_certifying_again(
    finished: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    first = finished[1]
    assert first["certification"] is not None and first["selection_episodes"] > 0
    again = _trainer(_copy(finished, tmp_path))
    again.load_checkpoint()
    assert again.state.final_round and again.certification is not None
    second = again.run(progress=False)
    # No selection episode ran again, and the certification (its wall time included) is the first one.
    for key in ("episodes", "ticks", "selection_ticks", "selection_episodes", "certification"):
        assert second[key] == first[key], key
    assert json.dumps(second["archive"]) == json.dumps(first["archive"])


def test_a_larger_budget_trains_on_and_races_and_certifies_again(
    finished: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    first = finished[1]
    more = _trainer(_copy(finished, tmp_path), ticks=2_400)
    more.load_checkpoint()
    second = more.run(progress=False)
    assert second["ticks"] > first["ticks"] and second["selection_episodes"] > first["selection_episodes"]
    # A new final round and a new certification, of the archive the longer run ended with.
    assert second["certification"]["wall_s"] != first["certification"]["wall_s"]
    assert second["hv_curve"][-1]["ticks"] == second["ticks"]
    assert [r["grid"] for r in second["archive"]] == list(range(len(second["grid"])))


def test_other_certification_settings_or_grid_are_not_taken_from_the_checkpoint(
    finished: tuple[Path, dict[str, Any]], tmp_path: Path
) -> None:
    out = _copy(finished, tmp_path)
    fewer = _trainer(out, certify_episodes="3", certify_estimate="3")
    fewer.load_checkpoint()
    assert fewer.state.final_round and fewer.certification is None
    off = _trainer(out, certify_episodes="0")
    off.load_checkpoint()
    assert off.certification is None
    # Another reference block for the control variate (smoke runs use 2 seeds) is another estimate too.
    same = _trainer(out)
    same.load_checkpoint()
    assert same.certification is not None
    other_reference = _trainer(out, certify_reference="3")
    other_reference.load_checkpoint()
    assert other_reference.certification is None
    with pytest.raises(ValueError, match="'coarse' archive grid, this run asks for 'full'"):
        _trainer(out, grid="full").load_checkpoint()


def test_a_run_killed_in_mid_race_resumes_to_the_same_archive_without_running_the_race_again(
    finished: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Killed inside the second stage (no checkpoint between the end of the first stage and the
    end of the race), the resumed run replays the episodes it kept instead of running them."""
    first = finished[1]
    out = tmp_path / "killed"
    real_run = SelectionPool._run
    left = {"episodes": 4}  # the smoke run's race of constants runs 6 before its first checkpoint

    def dying(self: SelectionPool, jobs: Any, stream: bool) -> Any:
        for result in real_run(self, jobs, stream):
            if left["episodes"] == 0:
                raise KeyboardInterrupt  # as a kill would
            left["episodes"] -= 1
            yield result

    monkeypatch.setattr(SelectionPool, "_run", dying)
    with pytest.raises(KeyboardInterrupt):
        _trainer(out).run(progress=False)
    kept = out / "selection_episodes.pkl"
    assert len(EpisodeStore(kept)) == 4
    ran: list[int] = []

    def counted(spec: Any, weights: Any, seed: int, cell: Any = None) -> Any:
        ran.append(seed)
        return real_run_one(spec, weights, seed, cell)

    real_run_one = selection_pool.run_one
    monkeypatch.setattr(SelectionPool, "_run", real_run)
    monkeypatch.setattr(selection_pool, "run_one", counted)
    again = _trainer(out)
    again.load_checkpoint()
    assert again.state.stage == 1  # the last checkpoint is the first stage's
    second = again.run(progress=False)
    # The 4 kept episodes were replayed, and only the rest ran: each new record is one episode run.
    assert again.episodes.hits == 4
    assert len(ran) == len(EpisodeStore(kept)) - 4 > 0
    # The run ends where the uninterrupted one did, its tick accounting included.
    for key in ("episodes", "ticks", "selection_ticks", "selection_episodes"):
        assert second[key] == first[key], key
    assert json.dumps(second["archive"]) == json.dumps(first["archive"])


def test_a_fresh_run_forgets_the_episodes_kept_in_its_directory(
    finished: tuple[Path, dict[str, Any]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Kept episodes belong to the checkpoint: with it gone, the code that ran them may have changed."""
    out = _copy(finished, tmp_path)
    kept = out / "selection_episodes.pkl"
    assert len(EpisodeStore(kept)) > 0
    (out / "checkpoint.pt").unlink()

    def stop(self: ApoMorlTrainer) -> None:
        raise KeyboardInterrupt  # the first generation: enough to see what the start did

    monkeypatch.setattr(ApoMorlTrainer, "_stage1_generation", stop)
    fresh = _trainer(out)
    with pytest.raises(KeyboardInterrupt):
        fresh.run(progress=False)
    assert len(fresh.episodes) == 0 and kept.stat().st_size == 0
