"""Pareto dominance, crowding distance and the bounded archive on hand-made fronts."""

from __future__ import annotations

import numpy as np

from training.pareto import ArchiveEntry, ParetoArchive, crowding_distance, dominates, non_dominated


def _entry(mean: list[float], snap: int = 0) -> ArchiveEntry:
    return ArchiveEntry(snap, np.full(6, 1 / 6), np.array(mean, dtype=float), np.zeros(6), {}, 2, 0)


def test_dominance() -> None:
    a = np.array([0.5, 0.5, 0.5, 0.5, 0.5, 0.5])
    b = np.array([0.4, 0.5, 0.5, 0.5, 0.5, 0.5])
    assert dominates(a, b)
    assert not dominates(b, a)
    assert not dominates(a, a)  # equal is not dominance
    c = np.array([0.6, 0.4, 0.5, 0.5, 0.5, 0.5])
    assert not dominates(a, c) and not dominates(c, a)


def test_non_dominated_mask() -> None:
    pts = np.array([[1, 0], [0, 1], [0.5, 0.5], [0.4, 0.4], [0.5, 0.5]], dtype=float)
    assert non_dominated(pts).tolist() == [True, True, True, False, True]


def test_crowding_distance_hand_made() -> None:
    pts = np.array([[0.0, 1.0], [0.25, 0.75], [0.5, 0.5], [1.0, 0.0]])
    cd = crowding_distance(pts)
    assert np.isinf(cd[0]) and np.isinf(cd[3])
    # Interior: sum over objectives of (next - previous) / range.
    np.testing.assert_allclose(cd[1], 0.5 + 0.5)
    np.testing.assert_allclose(cd[2], 0.75 + 0.75)


def test_archive_drops_dominated_and_keeps_front() -> None:
    arch = ParetoArchive(capacity=10)
    arch.add([_entry([0.5] * 6, 1)])
    kept = arch.add([_entry([0.6] * 6, 2), _entry([0.4] * 6, 3)])
    assert kept == 1
    assert [e.snapshot for e in arch.entries] == [2]


def test_archive_truncates_the_most_crowded() -> None:
    arch = ParetoArchive(capacity=4)
    # Five points on a line front; the one closest to its neighbours goes first.
    front = [[0.0, 1.0], [0.1, 0.9], [0.12, 0.88], [0.6, 0.4], [1.0, 0.0]]
    arch.add([_entry([*p, 0, 0, 0, 0], i) for i, p in enumerate(front)])
    assert len(arch.entries) == 4
    assert sorted(e.snapshot for e in arch.entries) in ([0, 1, 3, 4], [0, 2, 3, 4])
    assert {0, 4} <= {e.snapshot for e in arch.entries}  # extremes are never dropped


def test_archive_round_trips_through_dict() -> None:
    arch = ParetoArchive(capacity=5)
    arch.add([_entry([0.1, 0.9, 0, 0, 0, 0], 1), _entry([0.9, 0.1, 0, 0, 0, 0], 2)])
    again = ParetoArchive.from_dict(arch.to_dict(), 5)
    np.testing.assert_allclose(again.points(), arch.points())
