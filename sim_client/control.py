"""A policy run as it is deployed: one decision every `decision_ticks`, held in between.

Training, evaluation, the command line and the service all drive the cell
through `DeployedPolicy`, so a policy meets the same decision timing and the
same safety filter (inside `Cell.step`) wherever it runs. A test checks that
an archive entry scores the same through the trainer's evaluation and through
the service's runtime.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from sim_client.cell import Cell, TickResult


class Policy(Protocol):
    """Anything that maps an observation to a [-1, 1] action."""

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]: ...


@dataclass(frozen=True)
class TickOutcome:
    """One control tick: the cell's result, and whether (and how long) the policy decided."""

    result: TickResult
    decided: bool
    inference_s: float
    action: NDArray[np.float32]


class DeployedPolicy:
    """Decision timing over a cell: decide every k ticks, hold the action, step every tick."""

    def __init__(self, cell: Cell) -> None:
        self.cell = cell
        self.k = cell.cfg.decision_ticks
        if self.k < 1:
            raise ValueError(f"decision_ticks must be >= 1, got {self.k}")
        self.action: NDArray[np.float32] | None = None
        self._since = 0

    def reset(self, seed: int, weights: NDArray[np.float64] | None = None) -> None:
        """Start an episode of the cell; the first tick decides."""
        self.cell.reset(seed, weights)
        self.decide_next()

    def decide_next(self) -> None:
        """Make the next tick decide, whatever the hold (a new episode, a new policy or new weights)."""
        self.action = None
        self._since = 0

    @property
    def decides_next(self) -> bool:
        """Whether the next tick asks the policy."""
        return self.action is None or self._since >= self.k

    def tick(
        self,
        policy: Policy,
        protective_stop: bool = False,
        external_radius: float | None = None,
        action: NDArray[np.float32] | None = None,
    ) -> TickOutcome:
        """One 50 ms tick. `action`, when given, replaces the policy's decision (a fallback)."""
        decided = False
        inference = 0.0
        if action is not None:
            self.action, self._since, decided = np.asarray(action, dtype=np.float32), 0, True
        elif self.decides_next:
            obs = self.cell.observation()
            t0 = time.perf_counter()
            a = policy.act(obs)
            inference = time.perf_counter() - t0
            self.action, self._since, decided = np.asarray(a, dtype=np.float32), 0, True
        assert self.action is not None
        result = self.cell.step(self.action, protective_stop, external_radius)
        self._since += 1
        return TickOutcome(result, decided, inference, self.action)

    def run_episode(self, policy: Policy, seed: int, weights: NDArray[np.float64] | None = None) -> TickResult:
        """One whole episode from reset to termination or the time cap; returns the last tick."""
        self.reset(seed, weights)
        while True:
            result = self.tick(policy).result
            if result.terminated or result.truncated:
                return result
