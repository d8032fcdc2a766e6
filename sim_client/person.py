"""A person who walks into the cell through the access gate at random times.

The first visit starts early in every episode, later ones after a random gap,
so every episode exposes the controller to a person (the safety objective is
scored per second of that exposure). Each visit walks from outside the barrier
to a random stopping point behind the robot in the collaborative zone (0.55 m
to 1.0 m from the base), waits, and walks out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WALK_SPEED = 1.2  # m/s
OUTSIDE = np.array([-1.8, 0.0])
GATE = np.array([-1.3, 0.0])


@dataclass(frozen=True)
class Visit:
    start: float
    stop_xy: tuple[float, float]
    dwell: float

    def _legs(self) -> tuple[float, float, float]:
        d1 = math.dist(GATE, OUTSIDE)
        d2 = math.dist(self.stop_xy, GATE)
        return d1 / WALK_SPEED, d2 / WALK_SPEED, self.dwell

    @property
    def end(self) -> float:
        t1, t2, dw = self._legs()
        return self.start + 2 * (t1 + t2) + dw

    def position(self, t: float) -> np.ndarray | None:
        """Floor position at time t, or None when outside the walk."""
        t1, t2, dw = self._legs()
        s = t - self.start
        stop = np.array(self.stop_xy)
        if s < 0 or s > 2 * (t1 + t2) + dw:
            return None
        if s < t1:
            return OUTSIDE + (GATE - OUTSIDE) * (s / t1)
        s -= t1
        if s < t2:
            return GATE + (stop - GATE) * (s / t2)
        s -= t2
        if s < dw:
            return stop
        s -= dw
        if s < t2:
            return stop + (GATE - stop) * (s / t2)
        s -= t2
        return GATE + (OUTSIDE - GATE) * min(1.0, s / t1)


def schedule(
    rng: np.random.Generator, first: tuple[float, float], gap: tuple[float, float], horizon: float
) -> list[Visit]:
    """Visits over [0, horizon): the first starts in `first`, each next `gap` after the last ends."""
    visits: list[Visit] = []
    t = float(rng.uniform(*first))
    while t < horizon:
        radius = float(rng.uniform(0.55, 1.0))
        angle = math.pi + float(rng.uniform(-0.35, 0.35))
        v = Visit(t, (radius * math.cos(angle), radius * math.sin(angle)), float(rng.uniform(3.0, 5.0)))
        visits.append(v)
        t = v.end + float(rng.uniform(*gap))
    return visits


class Person:
    """The person's position over time, parked outside when not visiting."""

    PARKED = (-1.8, 0.0)

    def __init__(self, visits: list[Visit]) -> None:
        self.visits = visits
        self._ends = [v.end for v in visits]

    def position(self, t: float) -> tuple[float, float] | None:
        for v, end in zip(self.visits, self._ends, strict=True):
            if v.start <= t <= end:
                p = v.position(t)
                return None if p is None else (float(p[0]), float(p[1]))
        return None
