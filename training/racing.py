"""The archive: for each preference of a fixed grid, the best policy measured there, chosen by racing.

What the first archive did wrong (issue 11): candidates entered on the
non-domination of 2-episode means on 2 seeds, so in six objectives one lucky
objective was enough, and the stored means did not predict fresh episodes.

Here every candidate is measured on the same selection seeds (common random
numbers) and raced against the incumbent of each grid preference w:

1. screen: `screen` episodes; a candidate whose utility w . score on them is
   below the incumbent's on the same seeds drops out;
2. confirm: the rest of the `episodes` seeds; it replaces the incumbent if its
   utility over all of them is higher by a paired one-sided t-test at level
   `alpha` (a mere higher mean let the luckiest of many RL snapshots in: one
   stored a safety score of 0.945 that fresh seeds put at 0.899);
3. a candidate with a collision in any of its episodes is refused outright;
4. with `cells` and a floor (the scripted set point), the winner must also be no
   worse than the floor, in mean utility on the same selection seeds, at every
   validation preference of its grid point's Voronoi cell: the nearest-weights
   rule serves the entry to the whole cell, not only to its centre. Without it
   the safety-first corner's entry, which gives up energy, lost to the scripted
   set point at a preference in that cell with 0.19 on energy (docs/training.md).

A stored mean therefore always comes from `episodes` (default 10) episodes on
the same seeds as every other entry's. Weight-blind candidates (constant set
points) are measured once and raced at every grid preference; a conditioned
policy is measured with its grid preference in its observation.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy import stats

Array = NDArray[np.float64]


class Episode(NamedTuple):
    """What one selection episode of a candidate measured."""

    scores: Array  # (6,)
    collisions: int
    kpis: dict[str, Any]


#: evaluate(candidate, grid index or None for weight-blind, seeds) -> one Episode per seed
Evaluator = Callable[["Candidate", int | None, Sequence[int]], list[Episode]]


@dataclass(frozen=True)
class Candidate:
    """A policy offered to the archive: a snapshot, and whether its action ignores the weights."""

    snapshot: int
    weight_blind: bool = False
    label: str = ""


@dataclass
class Measured:
    """Episodes of one candidate at one conditioning, in selection-seed order."""

    episodes: list[Episode] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.episodes)

    @property
    def scores(self) -> Array:
        return np.array([e.scores for e in self.episodes])

    @property
    def collisions(self) -> int:
        return sum(e.collisions for e in self.episodes)

    def utility(self, w: Array, n: int) -> float:
        return float(np.mean(self.scores[:n] @ w))


@dataclass
class Elite:
    """The incumbent of one grid preference."""

    candidate: Candidate
    measured: Measured

    def estimate(self) -> tuple[Array, Array]:
        """Mean and Student-t 95 % half-width of each objective."""
        return mean_ci(self.measured.scores)


def voronoi_cells(grid: Array, prefs: Array) -> list[Array]:
    """For each grid row, itself and the rows of `prefs` that the policy store's nearest rule sends to it."""
    from policy_store.selection import Selector

    g = np.asarray(grid, dtype=np.float64)
    p = np.asarray(prefs, dtype=np.float64)
    # Ids that sort in grid order, and equal means: ties go to the lower grid index.
    sel = Selector([f"g{i:04d}" for i in range(len(g))], g, np.zeros_like(g))
    owner = np.array([sel.nearest(row) for row in p], dtype=np.int64)
    return [np.vstack([g[i][None], p[owner == i]]) for i in range(len(g))]


def mean_ci(scores: Array) -> tuple[Array, Array]:
    s = np.asarray(scores, dtype=np.float64)
    n = len(s)
    if n < 2:
        return s.mean(axis=0), np.zeros(s.shape[1])
    return s.mean(axis=0), stats.t.ppf(0.975, n - 1) * s.std(axis=0, ddof=1) / math.sqrt(n)


class RacingArchive:
    """Per-grid-preference elites, raced on common selection seeds."""

    def __init__(
        self,
        grid: Array,
        seeds: Sequence[int],
        episodes: int = 10,
        screen: int = 3,
        alpha: float = 0.05,
        cells: Sequence[Array] | None = None,
    ) -> None:
        if not 1 <= screen <= episodes <= len(seeds):
            raise ValueError(f"need 1 <= screen ({screen}) <= episodes ({episodes}) <= len(seeds) ({len(seeds)})")
        self.grid = np.asarray(grid, dtype=np.float64)
        self.seeds = tuple(seeds[:episodes])
        self.episodes, self.screen, self.alpha = episodes, screen, alpha
        if cells is not None and len(cells) != len(self.grid):
            raise ValueError(f"{len(cells)} cells for {len(self.grid)} grid preferences")
        self.cells = None if cells is None else [np.atleast_2d(np.asarray(c, dtype=np.float64)) for c in cells]
        self.elites: list[Elite | None] = [None] * len(self.grid)
        self._memo: dict[tuple[int, int | None], Measured] = {}
        self.floor: Measured | None = None
        self.episodes_run = 0
        self.refused_collision = 0
        self.refused_cell = 0

    def set_floor(self, cand: Candidate, evaluate: Evaluator) -> None:
        """Measure the floor policy (weight-blind) on every selection seed; winners must match it cell-wide."""
        if not cand.weight_blind:
            raise ValueError("the floor must be a weight-blind policy (a constant set point)")
        self.floor = self._measure(cand, None, self.episodes, evaluate)

    def _measure(self, cand: Candidate, g: int | None, n: int, evaluate: Evaluator) -> Measured:
        """The candidate's first n selection episodes at this conditioning (cached)."""
        key = (cand.snapshot, None if cand.weight_blind else g)
        m = self._memo.setdefault(key, Measured())
        if m.n < n and m.collisions == 0:
            new = evaluate(cand, key[1], self.seeds[m.n : n])
            self.episodes_run += len(new)
            m.episodes.extend(new)
        return m

    def measured(self, cand: Candidate, g: int | None) -> int:
        """How many selection episodes the candidate has run at this conditioning."""
        m = self._memo.get((cand.snapshot, None if cand.weight_blind else g))
        return 0 if m is None else m.n

    def offer(self, cand: Candidate, evaluate: Evaluator, grids: Sequence[int] | None = None) -> list[int]:
        """Race the candidate at the given grid preferences (default: all); returns where it became elite."""
        targets = list(range(len(self.grid))) if grids is None else list(grids)
        won: list[int] = []
        for g in targets:
            m = self._measure(cand, g, self.screen, evaluate)
            if m.collisions:
                self.refused_collision += 1
                return won
            w = self.grid[g]
            inc = self.elites[g]
            if inc is not None and m.utility(w, self.screen) < inc.measured.utility(w, self.screen):
                continue
            m = self._measure(cand, g, self.episodes, evaluate)
            if m.collisions:
                self.refused_collision += 1
                return won
            if inc is None or self._better(m, inc.measured, w):
                if not self.covers(m, g):
                    self.refused_cell += 1
                    continue
                self.elites[g] = Elite(cand, m)
                won.append(g)
        return won

    def covers(self, m: Measured, g: int) -> bool:
        """No validation preference of g's cell where m's mean utility is below the floor's (same seeds)."""
        if self.cells is None or self.floor is None:
            return True
        n = self.episodes
        gain = (m.scores[:n] - self.floor.scores[:n]).mean(axis=0)
        return bool(np.all(self.cells[g] @ gain >= -1e-12))

    def _better(self, challenger: Measured, incumbent: Measured, w: Array) -> bool:
        """Challenger's utility significantly above the incumbent's, paired by selection seed."""
        n = self.episodes
        d = (challenger.scores[:n] - incumbent.scores[:n]) @ w
        if d.mean() <= 0.0:
            return False
        sd = float(d.std(ddof=1)) if n > 1 else 0.0
        if sd == 0.0:
            return True
        t = float(d.mean()) / (sd / math.sqrt(n))
        return t > float(stats.t.ppf(1.0 - self.alpha, n - 1))

    @property
    def filled(self) -> list[tuple[int, Elite]]:
        return [(g, e) for g, e in enumerate(self.elites) if e is not None]

    def points(self) -> Array:
        """Mean score vectors of the elites."""
        rows = [e.estimate()[0] for _, e in self.filled]
        return np.array(rows) if rows else np.zeros((0, self.grid.shape[1]))

    def snapshots(self) -> set[int]:
        return {e.candidate.snapshot for _, e in self.filled}

    def to_dict(self) -> list[dict[str, Any]]:
        """One row per filled grid preference (the manifest's entries)."""
        rows = []
        for g, e in self.filled:
            mean, ci = e.estimate()
            kpis = mean_kpis([ep.kpis for ep in e.measured.episodes])
            rows.append(
                {
                    "grid": g,
                    "snapshot": e.candidate.snapshot,
                    "label": e.candidate.label,
                    "weight_blind": e.candidate.weight_blind,
                    "weights": self.grid[g].tolist(),
                    "mean": mean.tolist(),
                    "ci95": ci.tolist(),
                    "scores": e.measured.scores.tolist(),
                    "seeds": list(self.seeds),
                    "collisions": e.measured.collisions,
                    "kpis": kpis,
                    "episodes": e.measured.n,
                }
            )
        return rows


def mean_kpis(rows: list[dict[str, Any]]) -> dict[str, float | None]:
    keys = sorted({k for r in rows for k in r})
    out: dict[str, float | None] = {}
    for k in keys:
        vals = [r[k] for r in rows if isinstance(r.get(k), int | float) and r.get(k) is not None]
        out[k] = float(np.mean(vals)) if vals else None
    return out
