"""The raced archive on synthetic candidates: honest estimates, no lucky entrants, no collisions."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pytest

from training.racing import Candidate, Episode, RacingArchive, voronoi_cells

GRID = np.array([[0.75] + [0.05] * 5, [1 / 6] * 6])
SEEDS = tuple(range(20))


class Fake:
    """Synthetic candidates: a true mean score vector per snapshot, plus per-seed noise.

    `lucky` snapshots score `bonus` higher on the first `lucky_n` seeds only: what a
    2-episode estimate would believe, and what fresh episodes would not confirm.
    """

    def __init__(
        self, means: Mapping[int, float | np.ndarray], lucky: dict[int, float] | None = None, lucky_n: int = 2
    ) -> None:
        self.means, self.lucky, self.lucky_n = means, lucky or {}, lucky_n
        self.collide: set[int] = set()
        self.calls: list[tuple[int, int | None, int]] = []

    def __call__(self, cand: Candidate, g: int | None, seeds: Sequence[int]) -> list[Episode]:
        self.calls.append((cand.snapshot, g, len(seeds)))
        out = []
        for seed in seeds:
            noise = np.random.default_rng(1000 * cand.snapshot + seed).normal(0.0, 0.01, 6)
            bonus = self.lucky.get(cand.snapshot, 0.0) if seed < self.lucky_n else 0.0
            scores = np.clip(self.means[cand.snapshot] + bonus + noise, 0.0, 1.0)
            out.append(Episode(scores, int(cand.snapshot in self.collide), {"placed_ok": 12}))
        return out


def test_stored_estimates_come_from_every_selection_episode() -> None:
    fake = Fake({1: 0.5})
    arch = RacingArchive(GRID, SEEDS, episodes=10, screen=3)
    assert arch.offer(Candidate(1, weight_blind=True), fake) == [0, 1]
    for _, e in arch.filled:
        assert e.measured.n == 10
    # Weight-blind: measured once (3 + 7 episodes), raced at both grid preferences.
    assert sum(n for _, _, n in fake.calls) == 10


def test_a_lucky_two_episode_candidate_is_kept_out() -> None:
    # Snapshot 2 is truly worse than the incumbent (0.45 < 0.5) but 0.2 better on the
    # first two seeds: on 2 episodes it would enter, on 10 it does not.
    fake = Fake({1: 0.5, 2: 0.45}, lucky={2: 0.2})
    two = RacingArchive(GRID, SEEDS, episodes=2, screen=1)
    two.offer(Candidate(1, weight_blind=True), fake)
    assert two.offer(Candidate(2, weight_blind=True), fake) != []  # what 2 episodes would do
    ten = RacingArchive(GRID, SEEDS, episodes=10, screen=3)
    ten.offer(Candidate(1, weight_blind=True), fake)
    assert ten.offer(Candidate(2, weight_blind=True), fake) == []
    assert {e.candidate.snapshot for _, e in ten.filled} == {1}


def test_a_screened_out_candidate_costs_only_the_screen() -> None:
    fake = Fake({1: 0.6, 3: 0.3})
    arch = RacingArchive(GRID, SEEDS, episodes=10, screen=3)
    arch.offer(Candidate(1, weight_blind=True), fake)
    fake.calls.clear()
    assert arch.offer(Candidate(3, weight_blind=True), fake) == []
    assert sum(n for _, _, n in fake.calls) == 3


def test_a_colliding_candidate_is_refused_even_if_better() -> None:
    fake = Fake({1: 0.5, 4: 0.9})
    fake.collide.add(4)
    arch = RacingArchive(GRID, SEEDS, episodes=10, screen=3)
    arch.offer(Candidate(1, weight_blind=True), fake)
    assert arch.offer(Candidate(4, weight_blind=True), fake) == []
    assert arch.refused_collision == 1
    assert all(e.candidate.snapshot == 1 for _, e in arch.filled)


def test_a_better_conditioned_candidate_wins_only_where_it_was_measured() -> None:
    fake = Fake({1: 0.5, 5: 0.6})
    arch = RacingArchive(GRID, SEEDS, episodes=10, screen=3)
    arch.offer(Candidate(1, weight_blind=True), fake)
    assert arch.offer(Candidate(5, weight_blind=False), fake, grids=[1]) == [1]
    assert arch.elites[0] is not None and arch.elites[0].candidate.snapshot == 1
    assert arch.elites[1] is not None and arch.elites[1].candidate.snapshot == 5
    # Measured with grid preference 1 in its observation.
    assert (5, 1, 3) in fake.calls


def test_entries_carry_mean_ci_and_per_seed_scores() -> None:
    fake = Fake({1: 0.5})
    arch = RacingArchive(GRID, SEEDS, episodes=10, screen=3)
    arch.offer(Candidate(1, weight_blind=True, label="scripted"), fake)
    row = arch.to_dict()[0]
    assert row["episodes"] == 10 and len(row["scores"]) == 10 and row["seeds"] == list(SEEDS[:10])
    assert np.all(np.array(row["ci95"]) > 0)
    np.testing.assert_allclose(row["mean"], np.mean(row["scores"], axis=0))


CORNER_AND_EQUAL = np.array([[0.05] * 5 + [0.75], [1 / 6] * 6])
#: Preference 7 of the evaluation: in the safety corner's cell, with 0.19 on energy.
PREF7 = np.array([0.04, 0.09, 0.19, 0.01, 0.02, 0.65])


def _vec(**kw: float) -> np.ndarray:
    names = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")
    return np.array([kw.get(n, 0.5) for n in names])


def test_voronoi_cells_split_the_preferences_by_nearest_grid_point() -> None:
    prefs = np.random.default_rng(0).dirichlet(np.ones(6), 500)
    cells = voronoi_cells(CORNER_AND_EQUAL, np.vstack([prefs, PREF7]))
    assert sum(len(c) for c in cells) == 501 + 2
    for g, cell in enumerate(cells):
        assert np.allclose(cell[0], CORNER_AND_EQUAL[g])  # the centre is in its own cell
        d = ((cell[1:, None, :] - CORNER_AND_EQUAL[None]) ** 2).sum(axis=2)
        assert (d.argmin(axis=1) == g).all()
    assert any(np.allclose(row, PREF7) for row in cells[0])


def test_the_cell_check_refuses_a_corner_winner_that_loses_inside_its_cell() -> None:
    # Snapshot 2 buys safety with energy: better than the scripted set point (1) at the
    # corner's own weights, worse at PREF7 in the same cell. Snapshot 3 gains less but
    # nowhere loses.
    means = {1: _vec(), 2: _vec(safety=0.6, energy=0.1), 3: _vec(safety=0.55)}
    w = CORNER_AND_EQUAL[0]
    assert (means[2] - means[1]) @ w > 0 > (means[2] - means[1]) @ PREF7
    cells = voronoi_cells(CORNER_AND_EQUAL, PREF7[None])

    plain = RacingArchive(CORNER_AND_EQUAL, SEEDS, episodes=10, screen=3)
    plain.offer(Candidate(1, weight_blind=True), Fake(means))
    assert 0 in plain.offer(Candidate(2, weight_blind=True), Fake(means))

    fake = Fake(means)
    checked = RacingArchive(CORNER_AND_EQUAL, SEEDS, episodes=10, screen=3, cells=cells)
    checked.set_floor(Candidate(1, weight_blind=True), fake)
    checked.offer(Candidate(1, weight_blind=True), fake)
    assert 0 not in checked.offer(Candidate(2, weight_blind=True), fake)
    assert checked.refused_cell >= 1
    assert 0 in checked.offer(Candidate(3, weight_blind=True), fake)
    assert checked.elites[0] is not None and checked.elites[0].candidate.snapshot == 3


def test_the_floor_must_ignore_the_weights() -> None:
    arch = RacingArchive(CORNER_AND_EQUAL, SEEDS, cells=voronoi_cells(CORNER_AND_EQUAL, PREF7[None]))
    with pytest.raises(ValueError, match="weight-blind"):
        arch.set_floor(Candidate(1, weight_blind=False), Fake({1: _vec()}))


def test_cells_must_match_the_grid_one_to_one() -> None:
    with pytest.raises(ValueError, match="1 cells for 2 grid preferences"):
        RacingArchive(CORNER_AND_EQUAL, SEEDS, cells=[PREF7[None]])


def test_the_coarse_grid_is_the_full_grids_corners_and_centre_and_splits_the_simplex() -> None:
    from training.evaluate import archive_grid, validation_preferences

    full, coarse = archive_grid(), archive_grid("coarse")
    assert full.shape == (28, 6) and coarse.shape == (7, 6)
    np.testing.assert_allclose(coarse[:6], full[:6])
    np.testing.assert_allclose(coarse[6], np.full(6, 1 / 6))
    cells = voronoi_cells(coarse, validation_preferences(512))
    # Each cell holds its grid point and at least one preference; together they hold all 512.
    assert sum(len(c) - 1 for c in cells) == 512 and all(len(c) > 1 for c in cells)
    with pytest.raises(ValueError, match="unknown archive grid 'fine'"):
        archive_grid("fine")  # type: ignore[arg-type]
