"""Stable-Baselines3 PPO, DDPG and SAC on the equal-weight scalarisation (one policy each)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from mo_gymnasium.wrappers import LinearReward
from numpy.typing import NDArray
from stable_baselines3 import DDPG, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise

from sim_client.env import SortingCellEnv
from sim_client.layout import ACTION, N_OBJECTIVES
from training.evaluate import Deployment, hypervolume
from training.interface import Trained, TrainRequest

EQUAL = np.full(N_OBJECTIVES, 1.0 / N_OBJECTIVES)


class SB3Policy:
    def __init__(self, model: BaseAlgorithm) -> None:
        self.model = model

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        action, _ = self.model.predict(obs, deterministic=True)
        return np.asarray(action, dtype=np.float32)


class _Curve(BaseCallback):
    """HV of the running mean of the last episodes' score vectors (a single policy's point)."""

    def __init__(self, ticks_per_step: int) -> None:
        super().__init__()
        self.k = ticks_per_step
        self.scores: list[NDArray[np.float64]] = []
        self.curve: list[dict[str, float]] = []
        self.t0 = time.perf_counter()

    def _on_step(self) -> bool:
        for info, done in zip(self.locals.get("infos", []), self.locals.get("dones", []), strict=False):
            if done and "scores" in info:
                self.scores.append(np.asarray(info["scores"], dtype=np.float64))
                recent = np.mean(self.scores[-5:], axis=0, keepdims=True)
                self.curve.append(
                    {
                        "episode": len(self.scores),
                        "ticks": self.num_timesteps * self.k,
                        "wall_s": time.perf_counter() - self.t0,
                        "hv": hypervolume(recent, mc_samples=0).moocore,
                    }
                )
        return True


def make_env(req: TrainRequest) -> Any:
    # One env step is one decision of decision_ticks control ticks (sim_client.env).
    env = SortingCellEnv(req.cell_config, weights=EQUAL)
    return LinearReward(env, weight=EQUAL)


def train(req: TrainRequest, name: str) -> Trained:
    torch.set_num_threads(1)
    repeat = req.cell_config.decision_ticks
    env = make_env(req)
    env.reset(seed=req.seed)
    steps = max(1, req.ticks // repeat)
    common: dict[str, Any] = {"seed": req.seed, "verbose": 0, "device": "cpu"}
    model: BaseAlgorithm
    if name == "ppo":
        model = PPO("MlpPolicy", env, n_steps=min(1024, max(64, steps // 4)), batch_size=64, **common)
    elif name == "ddpg":
        noise = NormalActionNoise(np.zeros(ACTION.size), 0.1 * np.ones(ACTION.size))
        model = DDPG(
            "MlpPolicy", env, action_noise=noise, buffer_size=100_000, learning_starts=min(1000, steps // 8), **common
        )
    elif name == "sac":
        model = SAC("MlpPolicy", env, buffer_size=100_000, learning_starts=min(1000, steps // 8), **common)
    else:
        raise ValueError(f"unknown SB3 algorithm {name!r}")
    curve = _Curve(repeat)
    t0 = time.perf_counter()
    # SB3's losses as CSV in the run directory (and no stray SB3-<date> folder in /tmp).
    model.set_logger(configure(str(req.out_dir / "sb3_log"), ["csv"]))
    model.learn(total_timesteps=steps, callback=curve, progress_bar=False)
    wall = time.perf_counter() - t0
    model.save(req.out_dir / f"{name}.zip")
    policy = SB3Policy(model)

    def deploy(w: NDArray[np.float64]) -> Deployment:
        # One policy trained at equal weights; it sees the requested weights in its
        # observation, which it never learnt to use.
        return Deployment(policy, name)

    return Trained(deploy, steps * repeat, wall, curve.curve, {"decisions": steps, "action_repeat": repeat})
