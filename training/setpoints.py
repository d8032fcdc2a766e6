"""APO-MORL's first stage: a prediction model of the six scores over constant set points.

A constant set point is a strong policy in this cell, and its six episode scores
are smooth functions of it (R^2 0.8-0.97 for a Gaussian process on 80 random
episodes, except precision, which the seed mostly sets). So the learner first
spends part of its budget on constant set points chosen by a model, as PGMORL
does with its prediction model: one Gaussian process per objective over the
[-1, 1] action, and, for each preference w of a batch, the set point that
maximises an upper confidence bound of w . score. The episodes also fill the
replay buffer, so the critics start from them, and the model's best set point
for each w (a lower confidence bound, so it trusts what it has seen) seeds the
actor. Pure numpy; small enough for a few hundred points.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

LENGTH_SCALES = (0.4, 0.7, 1.0, 1.5, 2.5)
NOISE_RATIOS = (1e-3, 1e-2, 5e-2, 2e-1)


class GaussianProcess:
    """Exact GP regression with an isotropic RBF kernel; hyperparameters by marginal likelihood on a grid."""

    def __init__(self) -> None:
        self.x: Array = np.zeros((0, 0))
        self.alpha: Array = np.zeros(0)
        self.chol: Array = np.zeros((0, 0))
        self.mean = 0.0
        self.signal = 1.0
        self.length = 1.0
        self.noise = 1e-2

    def fit(self, x: Array, y: Array) -> GaussianProcess:
        xs = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        self.x, self.mean = xs, float(y.mean())
        r = y - self.mean
        signal = max(float(r.var()), 1e-8)
        d2 = _sq_dist(xs, xs)
        best = -math.inf
        for length in LENGTH_SCALES:
            k = signal * np.exp(-0.5 * d2 / length**2)
            for ratio in NOISE_RATIOS:
                chol: Array = np.asarray(
                    np.linalg.cholesky(k + (ratio * signal + 1e-10) * np.eye(len(xs))), dtype=np.float64
                )
                alpha: Array = np.asarray(np.linalg.solve(chol.T, np.linalg.solve(chol, r)), dtype=np.float64)
                lml = -0.5 * float(r @ alpha) - float(np.log(np.diag(chol)).sum())
                if lml > best:
                    best = lml
                    self.alpha, self.chol = alpha, chol
                    self.signal, self.length, self.noise = signal, length, ratio * signal
        return self

    def predict(self, x: Array) -> tuple[Array, Array]:
        """Posterior mean and standard deviation at the rows of x."""
        ks = self.signal * np.exp(-0.5 * _sq_dist(np.asarray(x, dtype=np.float64), self.x) / self.length**2)
        mu = self.mean + ks @ self.alpha
        v = np.linalg.solve(self.chol, ks.T)
        var = np.maximum(self.signal - (v * v).sum(axis=0), 1e-12)
        return mu, np.sqrt(var)


def _sq_dist(a: Array, b: Array) -> Array:
    return np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T, 0.0)


class ScoreModel:
    """One GP per objective, fitted on (set point, episode scores) pairs."""

    def __init__(self, x: Array, scores: Array) -> None:
        self.x = np.asarray(x, dtype=np.float64)
        self.scores = np.asarray(scores, dtype=np.float64)
        self.gps = [GaussianProcess().fit(self.x, self.scores[:, j]) for j in range(self.scores.shape[1])]

    def predict(self, x: Array) -> tuple[Array, Array]:
        """(n, 6) means and standard deviations."""
        pairs = [gp.predict(x) for gp in self.gps]
        return np.stack([p[0] for p in pairs], axis=1), np.stack([p[1] for p in pairs], axis=1)


class Pool(NamedTuple):
    """Candidate set points with the model's predictions."""

    x: Array  # (n, d)
    mean: Array  # (n, 6)
    sd: Array  # (n, 6)


def candidate_pool(model: ScoreModel, rng: np.random.Generator, n_random: int = 4000, n_local: int = 40) -> Pool:
    """Uniform candidates in [-1, 1]^d plus perturbations of every evaluated point."""
    d = model.x.shape[1]
    local = model.x[:, None, :] + rng.normal(0.0, 0.15, size=(len(model.x), n_local, d))
    x = np.clip(np.concatenate([model.x, rng.uniform(-1.0, 1.0, (n_random, d)), local.reshape(-1, d)]), -1.0, 1.0)
    mean, sd = model.predict(x)
    return Pool(x, mean, sd)


def best_for(pool: Pool, prefs: Array, kappa: float) -> NDArray[np.int64]:
    """Index into the pool, per preference row, of argmax w . mean + kappa * sqrt(sum w^2 sd^2).

    kappa > 0 explores (an upper bound), kappa < 0 trusts what has been seen (a lower bound).
    """
    w = np.atleast_2d(np.asarray(prefs, dtype=np.float64))
    value = w @ pool.mean.T + kappa * np.sqrt((w * w) @ (pool.sd * pool.sd).T)
    return np.asarray(np.argmax(value, axis=1), dtype=np.int64)


def best_in_cell(pool: Pool, w: Array, cell: Array, base: Array, kappa: float) -> int | None:
    """Index of argmax w . mean + kappa * sd_w among the pool points the model puts no lower than
    `base` (predicted scores of the floor) at every preference of `cell`; None if none is."""
    gain = np.asarray(cell, dtype=np.float64) @ (pool.mean - np.asarray(base, dtype=np.float64)).T  # (cell, pool)
    ok = np.flatnonzero(gain.min(axis=0) >= 0.0)
    if len(ok) == 0:
        return None
    return int(ok[best_for(Pool(pool.x[ok], pool.mean[ok], pool.sd[ok]), w, kappa)[0]])


def propose(pool: Pool, prefs: Array, kappa: float, min_dist: float = 0.1) -> Array:
    """One new set point per preference (by the UCB), none within min_dist of another of the batch."""
    w = np.atleast_2d(np.asarray(prefs, dtype=np.float64))
    value = w @ pool.mean.T + kappa * np.sqrt((w * w) @ (pool.sd * pool.sd).T)
    order = np.argsort(-value, axis=1)
    chosen: list[Array] = []
    for row in order:
        for i in row[:200]:
            cand = pool.x[i]
            if all(np.linalg.norm(cand - c) >= min_dist for c in chosen):
                chosen.append(cand)
                break
    return np.array(chosen)


def latin_hypercube(rng: np.random.Generator, n: int, d: int) -> Array:
    """n points in [-1, 1]^d, one per stratum along every axis."""
    u = (np.argsort(rng.random((d, n)), axis=1).T + rng.random((n, d))) / n
    return 2.0 * u - 1.0
