"""MORL peers from morl-baselines (optional `peers` extra): CAPQL and GPI-LS, unmodified.

Both run on SortingCell-v0 behind the same action repeat as everyone else. Their
own weight-selection evaluations (GPI-LS) step an evaluation copy of the cell;
those ticks are counted and reported separately as `eval_ticks`.

One change of cost, not of method: morl-baselines' `LinearSupport.next_weight`
(gpi-ls) re-runs the evaluation rollouts of every corner weight once for each
corner weight, so a call costs |corners|^2 episodes; in six objectives that took
a smoke-budget run past 10 minutes. `_one_rollout_per_corner` evaluates each
corner once per call and hands the same estimate to every priority it computes.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from sim_client.env import SortingCellEnv
from sim_client.layout import N_OBJECTIVES
from training.evaluate import Deployment
from training.interface import Trained, TrainRequest


class PeerPolicy:
    def __init__(self, agent: Any, w: NDArray[np.float64]) -> None:
        self.agent = agent
        self.w = w.astype(np.float32)

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        return np.asarray(self.agent.eval(obs, self.w), dtype=np.float32).reshape(-1)


@contextlib.contextmanager
def _one_rollout_per_corner() -> Iterator[None]:
    """Within one `next_weight` call, evaluate each weight once (see the module docstring)."""
    from morl_baselines.multi_policy.linear_support import linear_support as ls

    evaluate, next_weight = ls.policy_evaluation_mo, ls.LinearSupport.next_weight

    def once_per_call(self: Any, *args: Any, **kwargs: Any) -> Any:
        seen: dict[bytes, Any] = {}

        def cached(agent: Any, env: Any, w: NDArray[np.float64], *a: Any, **k: Any) -> Any:
            key = np.asarray(w, dtype=np.float64).tobytes()
            if key not in seen:
                seen[key] = evaluate(agent, env, w, *a, **k)
            return seen[key]

        ls.policy_evaluation_mo = cached
        try:
            return next_weight(self, *args, **kwargs)
        finally:
            ls.policy_evaluation_mo = evaluate

    ls.LinearSupport.next_weight = once_per_call
    try:
        yield
    finally:
        ls.LinearSupport.next_weight = next_weight


def train(req: TrainRequest, name: str) -> Trained:
    os.environ.setdefault("WANDB_MODE", "disabled")
    torch.set_num_threads(1)
    try:
        if name == "capql":
            from morl_baselines.multi_policy.capql.capql import CAPQL as Peer  # noqa: N811
        else:
            from morl_baselines.multi_policy.gpi_pd.gpi_pd_continuous_action import GPIPDContinuousAction as Peer
    except ImportError as exc:  # pragma: no cover - depends on the optional extra
        raise RuntimeError(f"{name} needs the optional 'peers' extra: pip install -e '.[peers]' ({exc})") from exc
    # One env step is one decision of decision_ticks control ticks (sim_client.env).
    repeat = req.cell_config.decision_ticks
    env = SortingCellEnv(req.cell_config, random_weights=True)
    eval_env = SortingCellEnv(req.cell_config, random_weights=True)
    env.reset(seed=req.seed)
    eval_env.reset(seed=req.seed + 1)
    steps = max(1, req.ticks // repeat)
    ref_point = np.zeros(N_OBJECTIVES)
    t0 = time.perf_counter()
    if name == "capql":
        agent = Peer(
            env,
            learning_starts=min(1000, max(256, steps // 8)),
            buffer_size=100_000,
            log=False,
            seed=req.seed,
            device="cpu",
        )
        agent.train(total_timesteps=steps, eval_env=eval_env, ref_point=ref_point)
    else:
        agent = Peer(
            env,
            dyna=False,
            gradient_updates=1,
            learning_starts=min(1000, max(256, steps // 8)),
            buffer_size=100_000,
            log=False,
            seed=req.seed,
            device="cpu",
        )
        with _one_rollout_per_corner():
            agent.train(
                total_timesteps=steps,
                eval_env=eval_env,
                ref_point=ref_point,
                weight_selection_algo="gpi-ls",
                # Each iteration ends in a corner-weight evaluation whose cost grows with the CCS:
                # smoke runs stop after 2 iterations (those evaluations were 81 % of the run at 4).
                timesteps_per_iter=max(1, steps // (2 if req.is_smoke else 4)),
                num_eval_episodes_for_front=1,
                checkpoints=False,
            )
    wall = time.perf_counter() - t0

    def deploy(w: NDArray[np.float64]) -> Deployment:
        return Deployment(PeerPolicy(agent, w), name)

    return Trained(deploy, steps * repeat, wall, [], {"decisions": steps, "eval_ticks": eval_env.ticks}, n_policies=1)
