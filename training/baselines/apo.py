"""APO-MORL behind the common interface: deploy the archive entry nearest to the request."""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray

from training.agent import TorchPolicy
from training.algorithms import Trained, TrainRequest
from training.apo_morl import ApoMorlTrainer, ticks_per_episode
from training.config import ApoMorlConfig
from training.evaluate import Deployment
from training.nets import Actor


def config_for(req: TrainRequest) -> ApoMorlConfig:
    per_episode = ticks_per_episode(req.cell_config)
    episodes = req.episodes if req.episodes is not None else max(1, req.ticks // per_episode) + 1
    cfg = ApoMorlConfig(seed=req.seed, episodes=episodes, max_ticks=None if req.episodes else req.ticks)
    # Small budgets still get a handful of archive rounds.
    expected = min(episodes, max(1, req.ticks // per_episode)) if req.episodes is None else episodes
    cfg.archive_every = max(2, min(20, expected // 6))
    cfg.checkpoint_every = cfg.archive_every
    if req.episodes is None and req.ticks <= 5_000:
        # Smoke budgets: exercise every code path in seconds.
        cfg.archive_preferences, cfg.archive_episodes, cfg.archive_every = 2, 1, 1
    return cfg


def train(req: TrainRequest) -> Trained:
    cfg = config_for(req)
    trainer = ApoMorlTrainer(cfg, req.out_dir, req.cell_config)
    if trainer.checkpoint_path.exists():
        trainer.load_checkpoint()
    summary = trainer.run(progress=req.progress)
    entries = trainer.state.archive.entries
    snapshots = trainer.state.snapshots
    weights = np.array([e.weights for e in entries])
    policies: dict[int, TorchPolicy] = {}
    for sid, sd in snapshots.items():
        actor = Actor(cfg.actor_hidden)
        actor.load_state_dict({k: torch.as_tensor(v) for k, v in sd.items()})
        policies[sid] = TorchPolicy(actor)

    def deploy(w: NDArray[np.float64]) -> Deployment:
        # The article's rule: the entry whose conditioning weights are nearest.
        i = int(np.argmin(np.sum((weights - w) ** 2, axis=1)))
        e = entries[i]
        return Deployment(policies[e.snapshot], f"entry{i}-s{e.snapshot}", e.weights)

    return Trained(
        deploy,
        summary["ticks"],
        summary["wall_s"],
        summary["hv_curve"],
        {"archive_size": len(entries), "episodes": summary["episodes"]},
        n_policies=len(entries),
    )
