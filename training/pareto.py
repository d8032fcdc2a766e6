"""Pareto helpers (pure numpy, maximisation) and the bounded Pareto archive."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

Points = NDArray[np.float64]


def dominates(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """a is at least as good as b everywhere and strictly better somewhere."""
    return bool(np.all(a >= b) and np.any(a > b))


def non_dominated(points: Points) -> NDArray[np.bool_]:
    """Mask of the points that no other point dominates (duplicates all kept)."""
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        ge = np.all(p >= p[i], axis=1)
        gt = np.any(p > p[i], axis=1)
        if np.any(ge & gt):
            keep[i] = False
    return keep


def crowding_distance(points: Points) -> NDArray[np.float64]:
    """NSGA-II crowding distance; boundary points get infinity."""
    p = np.asarray(points, dtype=np.float64)
    n, m = p.shape
    if n <= 2:
        return np.full(n, np.inf)
    dist = np.zeros(n)
    for j in range(m):
        order = np.argsort(p[:, j], kind="stable")
        lo, hi = p[order[0], j], p[order[-1], j]
        dist[order[0]] = dist[order[-1]] = np.inf
        if hi - lo <= 0:
            continue
        gaps = (p[order[2:], j] - p[order[:-2], j]) / (hi - lo)
        dist[order[1:-1]] += gaps
    return dist


@dataclass
class ArchiveEntry:
    """One archived policy: its snapshot id, conditioning weights and measured objectives."""

    snapshot: int
    weights: NDArray[np.float64]
    mean: NDArray[np.float64]
    ci95: NDArray[np.float64]
    kpis: dict[str, float | None]
    episodes: int
    episode: int  # training episode at which it was evaluated


@dataclass
class ParetoArchive:
    """Non-dominated entries, truncated by crowding distance (most crowded dropped first)."""

    capacity: int = 100
    entries: list[ArchiveEntry] = field(default_factory=list)

    def add(self, candidates: list[ArchiveEntry]) -> int:
        """Merge candidates; returns how many of them survived."""
        pool = self.entries + candidates
        if not pool:
            return 0
        means = np.array([e.mean for e in pool])
        keep = non_dominated(means)
        survivors = [e for e, k in zip(pool, keep, strict=True) if k]
        while len(survivors) > self.capacity:
            cd = crowding_distance(np.array([e.mean for e in survivors]))
            survivors.pop(int(np.argmin(cd)))
        self.entries = survivors
        return sum(1 for c in candidates if any(c is e for e in survivors))

    def points(self) -> Points:
        return np.array([e.mean for e in self.entries]) if self.entries else np.zeros((0, 6))

    def to_dict(self) -> list[dict[str, Any]]:
        return [
            {
                "snapshot": e.snapshot,
                "weights": e.weights.tolist(),
                "mean": e.mean.tolist(),
                "ci95": e.ci95.tolist(),
                "kpis": e.kpis,
                "episodes": e.episodes,
                "episode": e.episode,
            }
            for e in self.entries
        ]

    @classmethod
    def from_dict(cls, rows: list[dict[str, Any]], capacity: int = 100) -> ParetoArchive:
        entries = [
            ArchiveEntry(
                r["snapshot"],
                np.array(r["weights"]),
                np.array(r["mean"]),
                np.array(r["ci95"]),
                r["kpis"],
                r["episodes"],
                r["episode"],
            )
            for r in rows
        ]
        return cls(capacity, entries)
