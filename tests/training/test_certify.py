"""Certification after the race: held-out estimates, colliding policies out, the scripted set point in."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from sim_client.config import CellConfig
from sim_client.scripted import scripted_action
from training.certify import SCRIPTED_LABEL, certify_rows, certify_run, format_report
from training.racing import Candidate, Episode, RacingArchive
from training.seeds import (
    CALIBRATION_SEEDS,
    CERTIFICATION_SEEDS,
    RACING_SEEDS,
    REFERENCE_SEEDS,
    SELECTION_SEEDS,
    TEST_SEEDS,
    TRAIN_LIMIT,
)
from training.selection_pool import EpisodeResult, PolicySpec

GRID = np.array([[0.75] + [0.05] * 5, [1 / 6] * 6, [0.05] * 5 + [0.75]])
SCRIPTED_SID = 99


class World:
    """Synthetic policies behind both evaluators: the race's (Candidate) and the certification's (spec).

    A policy's score on a seed is its true mean plus seed noise, plus `lucky` on the
    racing seeds only (a candidate that won on its luck); `collide` lists the seeds on
    which a policy collides. The spec of snapshot s is ("fake", s).
    """

    def __init__(self, means: dict[int, float]) -> None:
        self.means = means
        self.lucky: dict[int, float] = {}
        self.shared: dict[int, float] = {}  # seed -> a shift every policy shares on it (an atypical block)
        self.collide: dict[int, set[int]] = {}
        self.runs: list[tuple[int, tuple[int, ...]]] = []

    def _scores(self, sid: int, seed: int) -> np.ndarray:
        noise = np.random.default_rng(1000 * sid + seed).normal(0.0, 0.01, 6)
        bonus = self.lucky.get(sid, 0.0) if seed in RACING_SEEDS else 0.0
        return np.clip(self.means[sid] + bonus + self.shared.get(seed, 0.0) + noise, 0.0, 1.0)

    def race(self, cand: Candidate, g: int | None, seeds: Sequence[int]) -> list[Episode]:
        return [
            Episode(self._scores(cand.snapshot, s), int(s in self.collide.get(cand.snapshot, set())), {"parts": 12})
            for s in seeds
        ]

    def run(self, spec: PolicySpec, weights: np.ndarray, seeds: Sequence[int]) -> list[EpisodeResult]:
        sid = int(spec[1])
        self.runs.append((sid, tuple(seeds)))
        hit = self.collide.get(sid, set())
        return [(self._scores(sid, s), {"collisions": int(s in hit), "parts": 12}, 1000) for s in seeds]


def raced(world: World, order: Sequence[int]) -> list[dict[str, Any]]:
    arch = RacingArchive(GRID, RACING_SEEDS, episodes=10, screen=3)
    for sid in order:
        arch.offer(Candidate(sid, weight_blind=True, label=f"setpoint{sid}"), world.race)
    return arch.to_dict()


def certify(
    world: World, rows: list[dict[str, Any]], seeds: Sequence[int] = CERTIFICATION_SEEDS, reference: Sequence[int] = ()
) -> Any:
    specs = {int(r["snapshot"]): ("fake", int(r["snapshot"])) for r in rows}
    return certify_rows(rows, specs, world.run, (SCRIPTED_SID, ("fake", SCRIPTED_SID)), seeds, reference=reference)


def test_the_seeds_are_disjoint_from_training_racing_test_and_assess() -> None:
    cert = set(CERTIFICATION_SEEDS)
    assert len(cert) == 30 and cert <= set(SELECTION_SEEDS)  # inside the selection band
    assert not cert & set(RACING_SEEDS)
    assert SELECTION_SEEDS[:10] == RACING_SEEDS  # the racing's default 10 (archive_episodes)
    assert min(cert) >= TRAIN_LIMIT  # training seeds are below it
    assert not cert & set(TEST_SEEDS) and not cert & set(CALIBRATION_SEEDS)  # assess: 76 000 ..
    assert tuple(range(20_010, 20_040)) == CERTIFICATION_SEEDS
    # What the racing and the pymoo baselines' re-evaluation take from the band by default.
    from training.baselines.evolutionary import SELECTION_EPISODES
    from training.config import ApoMorlConfig

    race = RacingArchive(GRID, SELECTION_SEEDS, ApoMorlConfig().archive_episodes)
    assert race.seeds == RACING_SEEDS and len(RACING_SEEDS) >= SELECTION_EPISODES


def test_only_held_out_seeds_are_run_and_an_overlap_is_refused() -> None:
    world = World({1: 0.5, SCRIPTED_SID: 0.4})
    rows = raced(world, [1])
    cert = certify(world, rows)
    assert world.runs == [(1, CERTIFICATION_SEEDS)]  # one weight-blind policy, run once
    assert cert.report["racing_seeds"] == list(RACING_SEEDS)
    with pytest.raises(ValueError, match="overlap"):
        certify(world, rows, seeds=SELECTION_SEEDS[5:35])


def test_stored_estimates_come_from_the_held_out_episodes_not_the_race() -> None:
    world = World({1: 0.5, SCRIPTED_SID: 0.4})
    rows = raced(world, [1])
    cert = certify(world, rows)
    assert len(cert.rows) == len(GRID) and not cert.uses_scripted
    # By default all 30 held-out episodes give the estimate (training.seeds.CERTIFICATION_ESTIMATE).
    held_out = np.array([world._scores(1, s) for s in CERTIFICATION_SEEDS])
    for row, race in zip(cert.rows, rows, strict=True):
        assert row["seeds"] == list(CERTIFICATION_SEEDS) and row["episodes"] == 30
        np.testing.assert_allclose(row["scores"], held_out)
        np.testing.assert_allclose(row["mean"], held_out.mean(axis=0))
        sd = held_out.std(axis=0, ddof=1)
        np.testing.assert_allclose(row["ci95"], 2.0452296421 * sd / np.sqrt(30), rtol=1e-6)
        assert not np.allclose(row["mean"], race["mean"])  # different seeds, different episodes
        # The race's estimate is kept beside it, for reference.
        assert row["race"]["mean"] == race["mean"] and row["race"]["seeds"] == list(RACING_SEEDS)
        assert row["certification"] == {"seeds": list(CERTIFICATION_SEEDS), "episodes": 30, "collisions": 0}
    (p,) = cert.report["policies"]
    assert p["certified"] and p["race"]["mean"] == rows[0]["mean"] and p["grids"] == [0, 1, 2]


def test_a_lucky_candidate_gets_its_honest_lower_estimate() -> None:
    # Snapshot 2 is truly worse than 1 (0.45 < 0.5) but scored 0.2 higher on the racing
    # seeds: it won the race on luck, and its stored race mean is inflated.
    world = World({1: 0.5, 2: 0.45, SCRIPTED_SID: 0.4})
    world.lucky[2] = 0.2
    rows = raced(world, [1, 2])
    assert {r["snapshot"] for r in rows} == {2}
    assert np.mean(rows[0]["mean"]) > 0.6
    cert = certify(world, rows)
    for row in cert.rows:
        assert abs(np.mean(row["mean"]) - 0.45) < 0.01  # its true level
        assert np.mean(row["race"]["mean"]) - np.mean(row["mean"]) > 0.15
    (p,) = cert.report["policies"]
    assert np.mean(p["race_minus_heldout"]) > 0.15


def test_a_policy_colliding_on_a_held_out_seed_is_replaced_by_the_scripted_set_point() -> None:
    world = World({1: 0.5, 2: 0.6, SCRIPTED_SID: 0.4})
    rows = raced(world, [1])
    # Let snapshot 2 hold grid point 2 (a conditioned row would do the same).
    rows[2] = {**raced(world, [2])[2]}
    assert [r["snapshot"] for r in rows] == [1, 1, 2]
    world.collide[2] = {CERTIFICATION_SEEDS[27]}  # clean on the race and the first 10 held-out seeds
    cert = certify(world, rows)
    assert cert.uses_scripted
    assert [r["snapshot"] for r in cert.rows] == [1, 1, SCRIPTED_SID]
    fallback = cert.rows[2]
    assert fallback["label"] == SCRIPTED_LABEL and fallback["weight_blind"]
    assert fallback["weights"] == rows[2]["weights"] and fallback["grid"] == 2
    assert fallback["fallback_for"] == {"snapshot": 2, "label": "setpoint2"}
    assert fallback["race"] is None and fallback["collisions"] == 0
    np.testing.assert_allclose(
        fallback["mean"], np.mean([world._scores(SCRIPTED_SID, s) for s in CERTIFICATION_SEEDS], axis=0)
    )
    assert cert.report["removed"] == [
        {"snapshot": 2, "conditioning": None, "label": "setpoint2", "grids": [2], "collisions": 1}
    ]
    assert cert.report["fallback_grids"] == [2] and cert.report["left_out"] == []
    assert cert.report["scripted"]["certified"]
    assert all(r["collisions"] == 0 for r in cert.rows)
    # Screened on all 30: the scripted set point too, only once it was needed.
    assert world.runs == [(1, CERTIFICATION_SEEDS), (2, CERTIFICATION_SEEDS), (SCRIPTED_SID, CERTIFICATION_SEEDS)]
    assert cert.report["episodes"] == 90
    assert "removed snapshot 2" in format_report(cert.report)


def test_a_colliding_scripted_fallback_leaves_the_grid_points_out() -> None:
    world = World({1: 0.5, SCRIPTED_SID: 0.4})
    world.collide = {1: {CERTIFICATION_SEEDS[0]}, SCRIPTED_SID: {CERTIFICATION_SEEDS[3]}}
    cert = certify(world, raced(world, [1]))
    assert cert.rows == [] and not cert.uses_scripted
    assert cert.report["left_out"] == [0, 1, 2] and cert.report["fallback_grids"] == []
    assert not cert.report["scripted"]["certified"]
    assert "left out" in format_report(cert.report)


def test_a_scripted_entry_already_in_the_archive_is_the_fallback_without_running_it_again() -> None:
    world = World({2: 0.6, SCRIPTED_SID: 0.4})
    rows = raced(world, [2])
    rows[1] = {**rows[1], "snapshot": SCRIPTED_SID, "label": SCRIPTED_LABEL}
    world.collide[2] = {CERTIFICATION_SEEDS[12]}
    cert = certify(world, rows)
    assert [r["snapshot"] for r in cert.rows] == [SCRIPTED_SID] * 3
    assert cert.rows[1]["race"] is not None and cert.rows[0]["race"] is None  # its own entry keeps its race
    assert sorted(sid for sid, _ in world.runs) == [2, SCRIPTED_SID]


def test_no_fallback_no_scripted_episodes() -> None:
    world = World({1: 0.5, SCRIPTED_SID: 0.4})
    cert = certify(world, raced(world, [1]))
    assert cert.report["scripted"] is None
    assert all(sid != SCRIPTED_SID for sid, _ in world.runs)


def test_a_conditioned_policy_is_certified_at_each_grid_point_it_holds() -> None:
    world = World({1: 0.5, 5: 0.6, SCRIPTED_SID: 0.4})
    arch = RacingArchive(GRID, RACING_SEEDS, episodes=10, screen=3)
    arch.offer(Candidate(1, weight_blind=True), world.race)
    arch.offer(Candidate(5, weight_blind=False, label="rl-e1"), world.race, grids=[0, 2])
    rows = arch.to_dict()
    assert [r["snapshot"] for r in rows] == [5, 1, 5]
    cert = certify(world, rows)
    units = sorted((p["snapshot"], p["conditioning"]) for p in cert.report["policies"])
    assert units == [(1, None), (5, 0), (5, 2)]
    assert len(world.runs) == 3


# --- real episodes: a tiny run directory on the smoke cell -------------------------------------


def _tiny_run(run_dir: Path) -> None:
    """A run.json + snapshots.pt as the trainer writes them, on the smoke cell: two constant set points,
    one holding both grid points, the other in snapshots.pt but holding none."""
    from training.nets import Actor

    cfg = CellConfig(time_cap=20.0)
    hidden = (16, 16)
    actions = {3: scripted_action() * 0.9, 4: np.clip(scripted_action() + 0.1, -1, 1)}
    snaps = {sid: Actor(hidden).make_constant(a.astype(np.float64)).state_dict() for sid, a in actions.items()}
    rows = []
    for g, sid in ((0, 3), (1, 3)):
        rows.append(
            {
                "grid": g,
                "snapshot": sid,
                "label": f"setpoint{sid}",
                "weight_blind": True,
                "weights": GRID[g].tolist(),
                "mean": [0.5] * 6,
                "ci95": [0.01] * 6,
                "scores": [[0.5] * 6] * 2,
                "seeds": [20_000, 20_001],
                "collisions": 0,
                "kpis": {},
                "episodes": 2,
            }
        )
    summary = {
        "config": {"actor_hidden": list(hidden)},
        "archive": rows,
        "constants": {str(k): v.tolist() for k, v in actions.items()},
        "cell_config_hash": cfg.config_hash(),
    }
    run_dir.mkdir(parents=True)
    (run_dir / "run.json").write_text(json.dumps(summary))
    torch.save(snaps, run_dir / "snapshots.pt")


def test_certify_run_rewrites_a_run_directory_on_real_episodes(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    _tiny_run(run_dir)
    before = json.loads((run_dir / "run.json").read_text())["archive"]
    seeds = CERTIFICATION_SEEDS[:2]
    report = certify_run(run_dir, workers=2, seeds=seeds, estimate=2, reference=REFERENCE_SEEDS[:2])
    run = json.loads((run_dir / "run.json").read_text())
    assert run["archive_race"] == before  # the race's rows, kept
    assert run["certification"]["seeds"] == list(seeds) == report["seeds"]
    assert report["distinct_policies"] == 1 and report["episodes"] >= 2 and report["ticks"] > 0
    clean = {p["snapshot"] for p in report["policies"] if p["certified"]}
    for row in run["archive"]:
        assert row["seeds"] == list(seeds) and row["episodes"] == 2 and row["collisions"] == 0
        assert row["race"]["mean"] == [0.5] * 6 and row["mean"] != [0.5] * 6
        assert row["snapshot"] in clean or row["label"] == SCRIPTED_LABEL
    # Again: it starts from the race's rows, not from its own output.
    again = certify_run(run_dir, workers=1, seeds=seeds, estimate=2, reference=REFERENCE_SEEDS[:2])
    rerun = json.loads((run_dir / "run.json").read_text())
    assert rerun["archive_race"] == before
    assert [r["mean"] for r in rerun["archive"]] == [r["mean"] for r in run["archive"]]  # episodes fixed by seed
    assert again["policies"] == report["policies"]


def test_the_trainer_certifies_its_archive_and_export_records_it(tmp_path: Path) -> None:
    from policy_store.manifest import read_manifest
    from training.apo_morl import ApoMorlTrainer
    from training.config import ApoMorlConfig
    from training.export import export_run

    cfg = ApoMorlConfig(
        episodes=1,
        archive_episodes=2,
        archive_screen=1,
        certify_episodes=2,
        certify_estimate=2,
        certify_reference=2,
        actor_hidden=(16, 16),
    )
    trainer = ApoMorlTrainer(cfg, tmp_path / "run", CellConfig(time_cap=20.0), workers=1)
    try:
        trainer.archive.offer(trainer._constant(scripted_action() * 0.9, "setpoint1"), trainer._evaluate)
        trainer._prune_snapshots()
        cert = trainer.certify(progress=False)
    finally:
        trainer.selection.close()
    summary = trainer.write_outputs()
    assert summary["archive_race"] == trainer.archive.to_dict()
    assert summary["certification"] is cert.report
    assert all(r["seeds"] == list(CERTIFICATION_SEEDS[:2]) for r in summary["archive"])
    # The scripted snapshot is kept only if a grid point fell back to it.
    live = {int(r["snapshot"]) for r in summary["archive"]}
    assert live <= set(trainer.state.snapshots) and (cert.uses_scripted or len(trainer.state.snapshots) == 1)
    manifest = export_run(tmp_path / "run", tmp_path / "archive")
    assert manifest.training["selection_seeds"] == [20_000, 20_001]
    assert manifest.training["certification"]["estimate_seeds"] == list(CERTIFICATION_SEEDS[:2])
    assert read_manifest(tmp_path / "archive" / "manifest.json").entries[0].episodes == 2


def test_the_trainer_refuses_certification_seeds_the_race_uses(tmp_path: Path) -> None:
    from training.apo_morl import ApoMorlTrainer
    from training.config import ApoMorlConfig

    with pytest.raises(ValueError, match="certif"):
        ApoMorlTrainer(ApoMorlConfig(archive_episodes=15, actor_hidden=(16, 16)), tmp_path, workers=1)


class CommonWorld(World):
    """Policies that respond alike to a seed (the cell's arrivals and visits): a shared part of the noise."""

    def _scores(self, sid: int, seed: int) -> np.ndarray:
        common = np.random.default_rng(seed).normal(0.0, 0.01, 6)
        own = np.random.default_rng(1000 * sid + seed).normal(0.0, 0.003, 6)
        return np.asarray(self.means[sid] + self.shared.get(seed, 0.0) + common + own)


def test_the_control_variate_removes_a_shift_the_held_out_block_shares() -> None:
    world = CommonWorld({1: 0.5, 2: 0.6, 3: 0.4, SCRIPTED_SID: 0.45})
    rows = raced(world, [1, 2, 3])
    world.shared = {s: 0.02 for s in CERTIFICATION_SEEDS}  # an atypical block, +2 standard deviations
    plain = certify(world, rows)
    cv = certify(world, rows, reference=REFERENCE_SEEDS)
    assert world.runs[-2:] == [(SCRIPTED_SID, CERTIFICATION_SEEDS), (SCRIPTED_SID, REFERENCE_SEEDS)]
    truth = {1: 0.5, 2: 0.6, 3: 0.4}
    inside = 0
    for p, c in zip(plain.rows, cv.rows, strict=True):
        true = truth[int(c["snapshot"])]
        # The plain mean carries the block's shift, and its CI misses the truth everywhere.
        assert np.all(np.abs(np.asarray(p["mean"]) - true - 0.02) < 0.008)
        assert np.all(np.abs(np.asarray(p["mean"]) - true) > np.asarray(p["ci95"]))
        # The control variate's is within a quarter of the shift, and its CI mostly holds the truth.
        assert np.all(np.abs(np.asarray(c["mean"]) - true) < 0.005)
        inside += int(np.sum(np.abs(np.asarray(c["mean"]) - true) <= np.asarray(c["ci95"])))
        assert c["plain"] == {"mean": p["mean"], "ci95": p["ci95"]} and c["scores"] == p["scores"]
    assert inside >= 15  # of 18 pairs
    # Every entry moves by the same amount per objective: differences, and so both rules' choices, stay.
    np.testing.assert_allclose(
        np.diff([r["mean"] for r in cv.rows], axis=0), np.diff([r["mean"] for r in plain.rows], axis=0), atol=1e-12
    )
    shift = cv.report["control_variate"]["shift_removed"]
    assert np.all(np.abs(np.asarray(shift) - 0.02) < 0.008)
    assert "control variate" in format_report(cv.report) and plain.report["control_variate"] is None


def test_the_scripted_fallback_stores_its_reference_mean() -> None:
    world = World({1: 0.5, 2: 0.6, SCRIPTED_SID: 0.45})
    rows = raced(world, [1, 2])
    world.collide = {1: {CERTIFICATION_SEEDS[5]}, 2: {CERTIFICATION_SEEDS[6]}}
    cert = certify(world, rows, reference=REFERENCE_SEEDS[:50])
    assert cert.uses_scripted and all(r["label"] == SCRIPTED_LABEL for r in cert.rows)
    ref = np.array([world._scores(SCRIPTED_SID, s) for s in REFERENCE_SEEDS[:50]])
    for r in cert.rows:
        np.testing.assert_allclose(r["mean"], ref.mean(axis=0), atol=1e-12)
    # The scripted set point ran once on the held-out seeds and once on the reference block.
    assert world.runs.count((SCRIPTED_SID, CERTIFICATION_SEEDS)) == 1


@pytest.mark.parametrize("reference", [CERTIFICATION_SEEDS[:5], RACING_SEEDS[:3], REFERENCE_SEEDS[:1]])
def test_a_reference_block_that_overlaps_or_is_too_small_is_refused(reference: Sequence[int]) -> None:
    world = World({1: 0.5, SCRIPTED_SID: 0.45})
    with pytest.raises(ValueError, match="reference block"):
        certify(world, raced(world, [1]), reference=reference)


def test_the_reference_block_is_disjoint_from_every_other_seed_range() -> None:
    ref = set(REFERENCE_SEEDS)
    assert len(ref) == 200
    for other in (SELECTION_SEEDS, TEST_SEEDS, CALIBRATION_SEEDS, range(TRAIN_LIMIT)):
        assert not ref & set(other)
