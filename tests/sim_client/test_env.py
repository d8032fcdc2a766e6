"""SortingCell-v0 follows the Gymnasium and MO-Gymnasium conventions."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import mo_gymnasium as mo_gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from mo_gymnasium.wrappers import LinearReward, MORecordEpisodeStatistics

import sim_client
from sim_client import layout
from sim_client.config import CellConfig
from sim_client.env import SortingCellEnv
from sim_client.scripted import scripted_action


def make_env(**kwargs: Any) -> SortingCellEnv:
    """gym.make's environment, unwrapped: the registered id builds a SortingCellEnv."""
    env = gym.make("SortingCell-v0", **kwargs).unwrapped
    assert isinstance(env, SortingCellEnv)
    return env


def test_registered_on_import() -> None:
    assert sim_client.ENV_ID in gym.registry


def test_passes_gymnasium_env_checker() -> None:
    env = gym.make("SortingCell-v0")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    # The only complaint allowed is the passive checker's note that a
    # multi-objective reward is a vector, which MO-Gymnasium envs all share.
    others = [str(w.message) for w in caught if "reward returned by `step()` must be a float" not in str(w.message)]
    assert others == []


def test_spaces_and_vector_reward() -> None:
    env = make_env()
    assert env.observation_space.shape == (layout.OBSERVATION.size,)
    assert env.action_space.shape == (layout.ACTION.size,)
    assert env.reward_space.shape == (6,)
    obs, _ = env.reset(seed=5)
    assert env.observation_space.contains(obs)
    obs, reward, _terminated, _truncated, _info = env.step(env.action_space.sample())
    assert reward.shape == (6,) and reward.dtype == np.float32
    assert env.reward_space.contains(reward)


def test_episode_rewards_sum_to_final_scores() -> None:
    env = make_env(config=CellConfig(time_cap=30.0))
    env.reset(seed=11)
    total = np.zeros(6)
    action = scripted_action()
    while True:
        _, reward, terminated, truncated, info = env.step(action)
        total += reward
        if terminated or truncated:
            break
    np.testing.assert_allclose(total, info["scores"], atol=1e-5)
    assert np.all((info["scores"] >= 0) & (info["scores"] <= 1))
    assert "kpis" in info and info["kpis"]["placed_ok"] >= 1


def test_weights_are_in_the_observation_and_can_change_mid_episode() -> None:
    env = make_env()
    w = np.array([0.5, 0.1, 0.1, 0.1, 0.1, 0.1])
    obs, _ = env.reset(seed=1, options={"weights": w})
    np.testing.assert_allclose(obs[layout.OBSERVATION.slice("weights")], w, atol=1e-6)
    w2 = np.array([0.05, 0.05, 0.05, 0.05, 0.05, 0.75])
    env.set_weights(w2)
    obs, *_ = env.step(scripted_action())
    np.testing.assert_allclose(obs[layout.OBSERVATION.slice("weights")], w2, atol=1e-6)
    with pytest.raises(ValueError, match="non-negative"):
        env.set_weights(np.array([1.0, -1.0, 0, 0, 0, 0]))


def test_same_seed_gives_same_episode() -> None:
    def run(seed: int) -> dict:
        env = make_env(config=CellConfig(time_cap=20.0))
        env.reset(seed=seed)
        while True:
            _, _, term, trunc, info = env.step(scripted_action())
            if term or trunc:
                return info["kpis"]

    a, b, c = run(3), run(3), run(4)
    assert a == b
    assert a != c


def test_mo_gymnasium_wrappers_run_unmodified() -> None:
    env = LinearReward(mo_gym.make("SortingCell-v0"), weight=np.full(6, 1 / 6))
    env.reset(seed=0)
    _, r, *_ = env.step(env.action_space.sample())
    assert np.isscalar(r)
    env2 = MORecordEpisodeStatistics(mo_gym.make("SortingCell-v0"), gamma=0.99)
    env2.reset(seed=0)
    _, r2, *_ = env2.step(env2.action_space.sample())
    assert r2.shape == (6,)


def test_one_step_is_one_decision_of_held_ticks() -> None:
    env = make_env()
    env.reset(seed=3)
    ticks0 = env.ticks
    env.step(scripted_action())
    assert env.ticks - ticks0 == env.cell.cfg.decision_ticks
    assert env.cell.steps == env.cell.cfg.decision_ticks
