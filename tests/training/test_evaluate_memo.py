"""The evaluation reuses a fixed policy's score instead of re-running the same episodes."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sim_client.config import CellConfig
from sim_client.scripted import ScriptedPolicy
from training.evaluate import Deployment, EvalProtocol, evaluate_front

CONFIG = CellConfig(time_cap=8.0)
PROTOCOL = EvalProtocol(n_preferences=3, episodes=1)


class Counting:
    """The scripted controller, counting how many control ticks it is asked for."""

    def __init__(self) -> None:
        self.inner = ScriptedPolicy()
        self.calls = 0

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        self.calls += 1
        return self.inner.act(obs)


def test_weight_blind_policy_runs_once_and_scores_as_a_fresh_run() -> None:
    blind, fresh = Counting(), Counting()
    memo = evaluate_front(lambda w: Deployment(blind, "fixed", weight_blind=True), PROTOCOL, CONFIG)
    full = evaluate_front(lambda w: Deployment(fresh, "fixed"), PROTOCOL, CONFIG)
    assert fresh.calls == 3 * blind.calls > 0
    # The cell is deterministic per seed, so the reused score is what re-running gives.
    np.testing.assert_array_equal(memo.points, full.points)
    assert memo.labels == ["fixed"] * 3


def test_conditioned_policy_is_rerun_for_each_requested_weight() -> None:
    policy = Counting()
    evaluate_front(lambda w: Deployment(policy, "cond"), PROTOCOL, CONFIG)
    one = Counting()
    evaluate_front(lambda w: Deployment(one, "cond", np.full(6, 1 / 6)), PROTOCOL, CONFIG)
    assert policy.calls == 3 * one.calls > 0
