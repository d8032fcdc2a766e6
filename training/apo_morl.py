"""The APO-MORL training loop: episodes, A2 preferences, the Pareto archive, checkpoints, logs."""

from __future__ import annotations

import csv
import json
import logging
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from sim_client import layout
from sim_client.cell import Cell
from sim_client.config import CellConfig
from sim_client.env import SortingCellEnv
from training.agent import ApoMorlAgent, TorchPolicy
from training.config import ApoMorlConfig
from training.evaluate import ARCHIVE_SEEDS, evaluate, hypervolume, preference_set
from training.nets import Actor
from training.pareto import ArchiveEntry, ParetoArchive
from training.preferences import AdaptivePreferences, sample_episode_weights
from training.replay import PrioritizedReplay
from training.wrappers import ActionRepeat

log = logging.getLogger(__name__)

TICKS_PER_EPISODE_ESTIMATE = 1300  # a 12-part episode at the nominal belt speed


def ticks_per_episode(cell_config: CellConfig) -> int:
    """Rough length of an episode in ticks, for turning tick budgets into episodes."""
    return min(TICKS_PER_EPISODE_ESTIMATE, cell_config.max_steps)


LOG_FIELDS = (
    "episode",
    "ticks",
    "wall_s",
    "source",
    *(f"w_{o}" for o in layout.OBJECTIVES),
    *(f"score_{o}" for o in layout.OBJECTIVES),
    "noise",
    "critic_loss",
    "actor_loss",
    "q_scalar",
    "archive_size",
    "archive_hv",
)


@dataclass
class TrainState:
    """Everything beyond the networks that a checkpoint must restore."""

    episode: int = 0
    ticks: int = 0
    decisions: int = 0
    wall_s: float = 0.0
    archive: ParetoArchive = field(default_factory=ParetoArchive)
    snapshots: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)
    hv_curve: list[dict[str, float]] = field(default_factory=list)
    archive_round: int = 0


def _episode_seed(run_seed: int, episode: int) -> int:
    # Training seeds stay below the held-out evaluation seeds (10 000+).
    return (run_seed * 7919 + episode) % 10_000


def _noise(cfg: ApoMorlConfig, episode: int, total: int) -> float:
    span = max(1.0, cfg.noise_decay_fraction * total)
    frac = min(1.0, episode / span)
    return cfg.noise_start + frac * (cfg.noise_end - cfg.noise_start)


class NStep:
    """Turns one-step transitions into n-step ones (sum of gamma^k r_k, the state n decisions on)."""

    def __init__(self, replay: PrioritizedReplay, n: int, gamma: float) -> None:
        self.replay, self.n, self.gamma = replay, n, gamma
        self.pending: deque[tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]] = deque()

    def add(
        self,
        obs: NDArray[np.float32],
        action: NDArray[np.float32],
        reward: NDArray[np.float32],
        nxt: NDArray[np.float32],
        terminated: bool,
        end: bool,
    ) -> None:
        """Queue a step; at the episode's end (terminal or truncated) flush the shorter tails."""
        self.pending.append((obs, action, reward))
        if len(self.pending) == self.n and not end:
            self._emit(nxt, False)
        while end and self.pending:
            self._emit(nxt, terminated)

    def _emit(self, nxt: NDArray[np.float32], terminated: bool) -> None:
        k = len(self.pending)
        ret = sum(self.gamma**i * r for i, (_, _, r) in enumerate(self.pending))
        obs, action, _ = self.pending.popleft()
        self.replay.add(obs, action, np.asarray(ret, dtype=np.float32), nxt, terminated, steps=k)


class ApoMorlTrainer:
    """Runs (or resumes) one APO-MORL training run into `run_dir`."""

    def __init__(self, cfg: ApoMorlConfig, run_dir: Path, cell_config: CellConfig | None = None) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.cell_config = cell_config or CellConfig()
        torch.set_num_threads(cfg.torch_threads)
        self.agent = ApoMorlAgent(cfg)
        self.prefs = AdaptivePreferences(cfg.a2)
        self.state = TrainState(archive=ParetoArchive(cfg.archive_capacity))
        self.rng = np.random.default_rng(cfg.seed)
        self.env = ActionRepeat(SortingCellEnv(self.cell_config), cfg.action_repeat)
        self.eval_cell = Cell(self.cell_config)
        self.archive_prefs = preference_set(4 * cfg.archive_preferences, seed=7)
        total = cfg.episodes
        if cfg.max_ticks is not None:
            total = min(total, max(1, cfg.max_ticks // ticks_per_episode(self.cell_config)))
        self.total_episodes = total

    # --- checkpoints ---------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def save_checkpoint(self) -> None:
        s = self.state
        payload = {
            "config": self.cfg.to_dict(),
            "agent": self.agent.state_dict(),
            "replay": {
                k: getattr(self.agent.replay, k)
                for k in ("obs", "next_obs", "act", "rew", "done", "steps", "pos", "full", "max_priority")
            }
            | {"tree": self.agent.replay.tree.tree, "rng": self.agent.replay.rng.bit_generator.state},
            "prefs": {
                "weights": self.prefs.weights,
                "performance": self.prefs.performance,
                "episodes": self.prefs.episodes,
            },
            "state": {
                "episode": s.episode,
                "ticks": s.ticks,
                "decisions": s.decisions,
                "wall_s": s.wall_s,
                "archive": s.archive.to_dict(),
                "hv_curve": s.hv_curve,
                "archive_round": s.archive_round,
            },
            "snapshots": s.snapshots,
            "rng": self.rng.bit_generator.state,
        }
        tmp = self.checkpoint_path.with_suffix(".tmp")
        torch.save(payload, tmp)
        tmp.replace(self.checkpoint_path)  # atomic: a crash never leaves half a checkpoint

    def load_checkpoint(self) -> None:
        payload = torch.load(self.checkpoint_path, weights_only=False)
        self.agent.load_state_dict(payload["agent"])
        rp = self.agent.replay
        for k in ("obs", "next_obs", "act", "rew", "done", "steps", "pos", "full", "max_priority"):
            if k in payload["replay"]:  # checkpoints before n-step returns have no "steps" (all 1)
                setattr(rp, k, payload["replay"][k])
        rp.tree.tree = payload["replay"]["tree"]
        rp.rng.bit_generator.state = payload["replay"]["rng"]
        self.prefs.weights = payload["prefs"]["weights"]
        self.prefs.performance = payload["prefs"]["performance"]
        self.prefs.episodes = payload["prefs"]["episodes"]
        st = payload["state"]
        self.state = TrainState(
            episode=st["episode"],
            ticks=st["ticks"],
            decisions=st["decisions"],
            wall_s=st["wall_s"],
            archive=ParetoArchive.from_dict(st["archive"], self.cfg.archive_capacity),
            snapshots=payload["snapshots"],
            hv_curve=st["hv_curve"],
            archive_round=st["archive_round"],
        )
        self.rng.bit_generator.state = payload["rng"]
        log.info("resumed from episode %d (%d ticks)", self.state.episode, self.state.ticks)

    # --- the archive -------------------------------------------------------------
    def archive_round(self, prefs: NDArray[np.float64] | None = None) -> None:
        """Evaluate the current actor at a few preference vectors on held-out seeds.

        Without `prefs`, the round's vectors rotate through the fixed set.
        """
        s, cfg = self.state, self.cfg
        rotating = prefs is None
        if prefs is None:
            k = cfg.archive_preferences
            start = (s.archive_round * k) % len(self.archive_prefs)
            prefs = np.roll(self.archive_prefs, -start, axis=0)[:k]
        snapshot_id = s.episode
        actor = Actor(cfg.actor_hidden)
        actor.load_state_dict(self.agent.actor.state_dict())
        policy = TorchPolicy(actor)
        # Every round on the same held-out seeds: the seed moves an objective more than
        # training does (the scripted controller's throughput is 0.63 on seeds 20000-1
        # and 0.98 on 10000-1), so candidates measured on different seeds would be
        # kept or dropped on the luck of their seeds.
        seeds = ARCHIVE_SEEDS[: cfg.archive_episodes]
        candidates = []
        for w in prefs:
            est = evaluate(policy, w, seeds, self.eval_cell)
            candidates.append(ArchiveEntry(snapshot_id, w, est.mean, est.ci95, est.kpis, est.episodes, s.episode))
        kept = s.archive.add(candidates)
        if kept:
            s.snapshots[snapshot_id] = {k2: v.clone() for k2, v in actor.state_dict().items()}
        live = {e.snapshot for e in s.archive.entries}
        s.snapshots = {sid: sd for sid, sd in s.snapshots.items() if sid in live}
        hv = hypervolume(s.archive.points(), mc_samples=0).moocore if s.archive.entries else 0.0
        s.hv_curve.append(
            {
                "episode": s.episode,
                "ticks": s.ticks,
                "wall_s": s.wall_s,
                "hv": hv,
                "archive_size": len(s.archive.entries),
            }
        )
        if rotating:
            s.archive_round += 1

    # --- the loop ----------------------------------------------------------------
    def run(self, progress: bool = True) -> dict[str, Any]:
        cfg, s = self.cfg, self.state
        log_path = self.run_dir / "train_log.csv"
        new_log = not log_path.exists() or s.episode == 0
        log_file = log_path.open("w" if new_log else "a", newline="")
        writer = csv.DictWriter(log_file, fieldnames=LOG_FIELDS)
        if new_log:
            writer.writeheader()
        bar = tqdm(
            total=self.total_episodes,
            initial=s.episode,
            disable=not progress,
            desc="apo-morl",
            unit="ep",
            dynamic_ncols=True,
        )
        t_start = time.perf_counter() - s.wall_s
        try:
            if cfg.archive_initial and s.episode == 0 and not s.hv_curve:
                # The actor starts at the scripted prior: measure it, so the archive
                # holds what training started from unless something dominates it.
                self.archive_round(np.full((1, layout.N_OBJECTIVES), 1.0 / layout.N_OBJECTIVES))
            while s.episode < self.total_episodes and (cfg.max_ticks is None or s.ticks < cfg.max_ticks):
                row = self._episode()
                s.wall_s = time.perf_counter() - t_start
                if s.episode % cfg.archive_every == 0:
                    self.archive_round()
                hv = s.hv_curve[-1]["hv"] if s.hv_curve else 0.0
                row.update(wall_s=round(s.wall_s, 2), archive_size=len(s.archive.entries), archive_hv=hv)
                writer.writerow(row)
                log_file.flush()
                if s.episode % cfg.checkpoint_every == 0:
                    self.save_checkpoint()
                bar.update(1)
                bar.set_postfix(hv=f"{hv:.4f}", archive=len(s.archive.entries), ticks=s.ticks)
            if not s.hv_curve or s.hv_curve[-1]["episode"] != s.episode:
                self.archive_round()
            s.wall_s = time.perf_counter() - t_start
            self.save_checkpoint()
        finally:
            bar.close()
            log_file.close()
        return self.write_outputs()

    def _episode(self) -> dict[str, Any]:
        cfg, s, agent = self.cfg, self.state, self.agent
        w, source = sample_episode_weights(self.rng, self.prefs, cfg.p_adaptive)
        noise = _noise(cfg, s.episode, self.total_episodes)
        # The noise splits into a part held for the episode and white noise per decision
        # (equal total variance): the actions are set points whose effect shows over a
        # pick cycle, which a 0.25 s wiggle barely moves.
        held = self.rng.normal(0.0, noise * np.sqrt(cfg.noise_held), layout.ACTION.size) if cfg.noise_held else 0.0
        white = noise * np.sqrt(1.0 - cfg.noise_held)
        obs, _ = self.env.reset(seed=_episode_seed(cfg.seed, s.episode), options={"weights": w})
        ticks0 = self.env.ticks
        losses: dict[str, list[float]] = {"critic_loss": [], "actor_loss": [], "q_scalar": []}
        warm = self.rng.uniform(-1, 1, layout.ACTION.size)
        steps = NStep(agent.replay, cfg.n_step, cfg.gamma)
        info: dict[str, Any] = {}
        while True:
            if s.decisions < cfg.learning_starts:
                # Warm-up: one random setting per episode with a little jitter. The
                # settings act over seconds, so per-decision white noise tells the
                # critic little; whole-episode settings span the trade-offs.
                action = np.clip(warm + self.rng.normal(0.0, 0.1, warm.size), -1, 1).astype(np.float32)
            else:
                action = np.clip(agent.act(obs, white) + held, -1, 1).astype(np.float32)
            nxt, reward, terminated, truncated, info = self.env.step(action)
            steps.add(obs, action, reward, nxt, terminated, end=terminated or truncated)
            s.decisions += 1
            obs = nxt
            if s.decisions >= cfg.learning_starts and len(agent.replay) >= cfg.batch_size:
                beta = cfg.per_beta0 + (1 - cfg.per_beta0) * min(1.0, s.episode / max(1, self.total_episodes))
                for _ in range(cfg.updates_per_decision):
                    for k, v in agent.update(beta).items():
                        losses[k].append(v)
            if terminated or truncated:
                break
        s.ticks += self.env.ticks - ticks0
        self.env.ticks = 0
        scores = np.asarray(info["scores"], dtype=np.float64)
        self.prefs.observe(scores)
        s.episode += 1
        row: dict[str, Any] = {"episode": s.episode, "ticks": s.ticks, "source": source, "noise": round(noise, 4)}
        row.update({f"w_{o}": round(float(v), 4) for o, v in zip(layout.OBJECTIVES, w, strict=True)})
        row.update({f"score_{o}": round(float(v), 4) for o, v in zip(layout.OBJECTIVES, scores, strict=True)})
        row.update({k: (round(float(np.mean(v)), 6) if v else "") for k, v in losses.items()})
        return row

    def write_outputs(self) -> dict[str, Any]:
        s = self.state
        torch.save(s.snapshots, self.run_dir / "snapshots.pt")
        summary = {
            "algorithm": "apo-morl",
            "config": self.cfg.to_dict(),
            "episodes": s.episode,
            "ticks": s.ticks,
            "wall_s": s.wall_s,
            "archive": s.archive.to_dict(),
            "hv_curve": s.hv_curve,
            "final_archive_hv": s.hv_curve[-1]["hv"] if s.hv_curve else 0.0,
            "cell_config_hash": self.cell_config.config_hash(),
        }
        (self.run_dir / "run.json").write_text(json.dumps(summary, indent=2, default=float))
        return summary
