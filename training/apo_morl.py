"""The APO-MORL training loop: set points first, then RL on the state-dependent part, a raced archive.

Stage 1 (first `setpoint_fraction` of the budget): episodes of constant set
points, chosen by a Gaussian-process prediction model of the six scores
(training.setpoints), one preference of each batch from the A2 rule. Their
transitions fill the replay buffer.

Stage 2: the actor's set-point part is fitted to the model's best set point for
every preference, the critics warm up on stage 1's transitions, and the best
constant set points (and the scripted one) are raced into the archive.

Stage 3 (the rest of the budget): TD3 with six objective heads on the actor's
state-dependent part, pulled towards the stage 2 set point for its weights;
every `archive_every` episodes the actor, conditioned on some grid preferences,
is raced into the archive (training.racing), and at the end on all of them.

Certification (training.certify): every policy of the finished archive runs on
held-out seeds; those episodes give the stored estimates, and a policy that
collides in any is replaced by the scripted set point.

Every episode of training and selection runs through sim_client.control, as the
service runs a policy.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from policy_store.machine import machine_info
from sim_client import layout
from sim_client.config import CellConfig
from sim_client.env import SortingCellEnv
from sim_client.scripted import scripted_action
from training.agent import ApoMorlAgent
from training.certify import Certification, certify_rows
from training.config import ApoMorlConfig
from training.episode_store import EpisodeStore
from training.evaluate import archive_grid, hypervolume, validation_preferences
from training.nets import Actor
from training.preferences import AdaptivePreferences, project_to_simplex_with_floor, sample_episode_weights
from training.provenance import code_commit
from training.racing import Candidate, Episode, RacingArchive, voronoi_cells
from training.replay import PrioritizedReplay
from training.seeds import CERTIFICATION_SEEDS, REFERENCE_SEEDS, SELECTION_SEEDS, train_seed
from training.selection_pool import EpisodeResult, PolicySpec, Rollout, SelectionPool, rollout_constant
from training.setpoints import ScoreModel, best_for, best_in_cell, candidate_pool, latin_hypercube, propose

log = logging.getLogger(__name__)

TICKS_PER_EPISODE_ESTIMATE = 1300  # a 12-part episode of the scripted controller at saturation


def ticks_per_episode(cell_config: CellConfig) -> int:
    """Rough length of an episode in ticks, for turning tick budgets into episodes."""
    return min(TICKS_PER_EPISODE_ESTIMATE, cell_config.max_steps)


LOG_FIELDS = (
    "episode",
    "stage",
    "ticks",
    "wall_s",
    "source",
    *(f"w_{o}" for o in layout.OBJECTIVES),
    *(f"score_{o}" for o in layout.OBJECTIVES),
    "collisions",
    "noise",
    "critic_loss",
    "actor_loss",
    "q_scalar",
    "updates_per_s",
    "ticks_per_s",
    "archive_size",
    "archive_hv",
    "selection_episodes",
)


@dataclass
class TrainState:
    """Everything beyond the networks that a checkpoint must restore."""

    episode: int = 0
    ticks: int = 0
    decisions: int = 0
    wall_s: float = 0.0
    stage: int = 1
    setpoints_x: list[list[float]] = field(default_factory=list)
    setpoints_y: list[list[float]] = field(default_factory=list)
    snapshots: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)
    hv_curve: list[dict[str, float]] = field(default_factory=list)
    rounds: int = 0
    next_snapshot: int = 1
    #: The final round (the actor offered at every grid point) has run: a resumed run skips it.
    final_round: bool = False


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


class ConstantPolicy:
    """A fixed action behind the act(obs) contract."""

    def __init__(self, action: NDArray[np.floating]) -> None:
        self.action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        return self.action


class ApoMorlTrainer:
    """Runs (or resumes) one APO-MORL training run into `run_dir`."""

    def __init__(
        self, cfg: ApoMorlConfig, run_dir: Path, cell_config: CellConfig | None = None, workers: int = 1
    ) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.cell_config = cell_config or CellConfig()
        torch.set_num_threads(cfg.torch_threads)
        self.agent = ApoMorlAgent(cfg)
        self.prefs = AdaptivePreferences(cfg.a2)
        self.state = TrainState()
        self.rng = np.random.default_rng(cfg.seed)
        self.env = SortingCellEnv(self.cell_config)
        # Selection episodes (most of a run's ticks) run on `workers` processes and are kept on
        # disk, so that a run stopped between checkpoints does not run them again.
        self.episodes = EpisodeStore(self.run_dir / "selection_episodes.pkl")
        self.selection = SelectionPool(self.cell_config, workers, self.episodes)
        self._resumed = False
        self.grid = archive_grid(cfg.grid)
        cells = voronoi_cells(self.grid, validation_preferences(cfg.cell_check)) if cfg.cell_check else None
        self.archive = RacingArchive(self.grid, SELECTION_SEEDS, cfg.archive_episodes, cfg.archive_screen, cells=cells)
        self.certify_seeds = CERTIFICATION_SEEDS[: cfg.certify_episodes]
        if not 0 <= cfg.certify_reference <= len(REFERENCE_SEEDS) or cfg.certify_reference == 1:
            raise ValueError(
                f"certify_reference={cfg.certify_reference}: the control variate needs 0 (off) or 2 to "
                f"{len(REFERENCE_SEEDS)} reference episodes"
            )
        self.reference_seeds = REFERENCE_SEEDS[: cfg.certify_reference]
        if cfg.certify_episodes and (
            cfg.certify_episodes > len(CERTIFICATION_SEEDS) or set(self.certify_seeds) & set(self.archive.seeds)
        ):
            raise ValueError(
                f"certify_episodes={cfg.certify_episodes} with archive_episodes={cfg.archive_episodes}: the "
                f"certification needs up to {len(CERTIFICATION_SEEDS)} seeds that the race does not use"
            )
        self.certification: Certification | None = None
        self.selection_ticks = 0
        per_episode = ticks_per_episode(self.cell_config)
        self.total_ticks = cfg.max_ticks if cfg.max_ticks is not None else cfg.episodes * per_episode
        self._constants: dict[int, NDArray[np.float32]] = {}
        self._timing = {"updates": 0, "update_s": 0.0, "ticks": 0, "tick_s": 0.0, "unused_ticks": 0}
        # Selection episodes run ahead of the race so the workers stay busy: (snapshot, g, seed) -> result.
        self._prefetched: dict[tuple[int, int | None, int], EpisodeResult] = {}

    # --- budget -------------------------------------------------------------------
    def _budget_left(self) -> bool:
        s, cfg = self.state, self.cfg
        if cfg.max_ticks is not None:
            return s.ticks < cfg.max_ticks
        return s.episode < cfg.episodes

    def _stage1_left(self) -> bool:
        s, cfg = self.state, self.cfg
        if cfg.max_ticks is not None:
            return s.ticks < cfg.setpoint_fraction * cfg.max_ticks
        return s.episode < round(cfg.setpoint_fraction * cfg.episodes)

    # --- checkpoints ---------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def save_checkpoint(self) -> None:
        rp = self.agent.replay
        payload = {
            "config": self.cfg.to_dict(),
            "agent": self.agent.state_dict(),
            "replay": {k: getattr(rp, k) for k in ("obs", "next_obs", "act", "rew", "done", "steps", "pos", "full")}
            | {"max_priority": rp.max_priority, "tree": rp.tree.tree, "rng": rp.rng.bit_generator.state},
            "prefs": {
                "weights": self.prefs.weights,
                "performance": self.prefs.performance,
                "episodes": self.prefs.episodes,
            },
            "state": self.state,
            "archive": self.archive,
            "constants": self._constants,
            "selection_ticks": self.selection_ticks,
            "rng": self.rng.bit_generator.state,
            "certification": self.certification,
        }
        tmp = self.checkpoint_path.with_suffix(".tmp")
        torch.save(payload, tmp)
        tmp.replace(self.checkpoint_path)  # atomic: a crash never leaves half a checkpoint

    def load_checkpoint(self) -> None:
        payload = torch.load(self.checkpoint_path, weights_only=False)
        saved_grid = payload["config"].get("grid", "full")
        if saved_grid != self.cfg.grid:
            raise ValueError(
                f"{self.checkpoint_path} was trained on the {saved_grid!r} archive grid, this run asks for "
                f"{self.cfg.grid!r}: resume with --apo-set grid={saved_grid}, or train into a new --out"
            )
        self.agent.load_state_dict(payload["agent"])
        rp = self.agent.replay
        for k, v in payload["replay"].items():
            if k == "tree":
                rp.tree.tree = v
            elif k == "rng":
                rp.rng.bit_generator.state = v
            else:
                setattr(rp, k, v)
        self.prefs.weights = payload["prefs"]["weights"]
        self.prefs.performance = payload["prefs"]["performance"]
        self.prefs.episodes = payload["prefs"]["episodes"]
        self.state = payload["state"]
        self.archive = payload["archive"]
        self._constants = payload["constants"]
        self.selection_ticks = payload["selection_ticks"]
        self.rng.bit_generator.state = payload["rng"]
        # Checkpoints written before these two were kept: the final round and certification run again.
        self.state.final_round = getattr(self.state, "final_round", False)
        cert: Certification | None = payload.get("certification")
        # A certification made with other held-out seeds or estimate, or none asked for now, is not kept.
        if cert is not None and (
            not self.cfg.certify_episodes
            or cert.report["seeds"] != list(self.certify_seeds)
            or cert.report["estimate_episodes"] != self.cfg.certify_estimate
            or (cert.report.get("control_variate") or {}).get("reference_seeds", []) != list(self.reference_seeds)
        ):
            cert = None
        self.certification = cert
        self._resumed = True  # the kept selection episodes go with this checkpoint
        log.info("resumed from episode %d (%d ticks, stage %d)", self.state.episode, self.state.ticks, self.state.stage)

    # --- the archive -------------------------------------------------------------
    def _policy_spec(self, cand: Candidate) -> PolicySpec:
        if cand.snapshot in self._constants:
            return ("constant", self._constants[cand.snapshot])
        state = {k: v.detach().cpu().numpy() for k, v in self.state.snapshots[cand.snapshot].items()}
        return ("actor", self.cfg.actor_hidden, state)

    def _selection_weights(self, g: int | None) -> NDArray[np.float64]:
        return self.grid[g] if g is not None else np.full(layout.N_OBJECTIVES, 1.0 / layout.N_OBJECTIVES)

    def _evaluate(self, cand: Candidate, g: int | None, seeds: Sequence[int]) -> list[Episode]:
        """Selection episodes of a candidate (with grid preference g in its observation)."""
        missing = [sd for sd in seeds if (cand.snapshot, g, sd) not in self._prefetched]
        ran = iter(self.selection.run(self._policy_spec(cand), self._selection_weights(g), missing) if missing else [])
        out = []
        for sd in seeds:
            got = self._prefetched.pop((cand.snapshot, g, sd), None)
            scores, kpis, steps = got if got is not None else next(ran)
            self.selection_ticks += steps
            out.append(Episode(scores, int(kpis["collisions"]), kpis))
        return out

    def _prefetch_screens(self, offers: Sequence[tuple[Candidate, int | None]]) -> None:
        """Run the screening episodes of several offers in one batch, before the race asks for them.

        The race screens one offer at a time on `archive_screen` seeds, which keeps
        only part of the workers busy. The screening episodes of a new candidate do
        not depend on the race's outcome (only what follows them does), so they can
        run first, all at once; the race then takes them in its own order, and its
        results and accounting are what they would have been.
        """
        if self.selection.workers <= 1:
            return
        keys = [
            (cand, None if cand.weight_blind else g, sd)
            for cand, g in offers
            for sd in self.archive.seeds[: self.archive.screen]
        ]
        keys = [k for k in dict.fromkeys(keys) if self.archive.measured(k[0], k[1]) == 0]
        jobs = [(self._policy_spec(c), self._selection_weights(g), sd) for c, g, sd in keys]
        for (c, g, sd), result in zip(keys, self.selection.run_jobs(jobs), strict=True):
            self._prefetched[(c.snapshot, g, sd)] = result

    def _drop_prefetched(self) -> None:
        self._timing["unused_ticks"] += sum(r[2] for r in self._prefetched.values())
        self._prefetched.clear()

    def _snapshot(self, actor: Actor | None = None) -> int:
        """Store a copy of the actor (default: the current one); returns its id."""
        sid = self.state.next_snapshot
        self.state.next_snapshot += 1
        src = self.agent.actor if actor is None else actor
        self.state.snapshots[sid] = {k: v.detach().clone() for k, v in src.state_dict().items()}
        return sid

    def _constant(self, action: NDArray[np.floating], label: str) -> Candidate:
        actor = Actor(self.cfg.actor_hidden).make_constant(np.asarray(action, dtype=np.float64))
        sid = self._snapshot(actor)
        self._constants[sid] = np.asarray(action, dtype=np.float32)
        return Candidate(sid, weight_blind=True, label=label)

    def _prune_snapshots(self) -> None:
        live = self.archive.snapshots()
        self.state.snapshots = {k: v for k, v in self.state.snapshots.items() if k in live}
        self._constants = {k: v for k, v in self._constants.items() if k in live}

    def _record_hv(self) -> None:
        s = self.state
        points = self.archive.points()
        hv = hypervolume(points, mc_samples=0).moocore if len(points) else 0.0
        s.hv_curve.append(
            {
                "episode": s.episode,
                "ticks": s.ticks,
                "wall_s": s.wall_s,
                "hv": hv,
                "archive_size": len(self.archive.filled),
                "selection_ticks": self.selection_ticks,
            }
        )

    def offer_actor(self, grids: Sequence[int]) -> list[int]:
        """Race the current actor, conditioned on each of these grid preferences."""
        sid = self._snapshot()
        cand = Candidate(sid, weight_blind=False, label=f"rl-e{self.state.episode}")
        self._prefetch_screens([(cand, g) for g in grids])
        won: list[int] = []
        for g in grids:
            won += self.archive.offer(cand, self._evaluate, [g])
        self._drop_prefetched()
        self._prune_snapshots()
        self._record_hv()
        return won

    # --- stage 1 and 2: set points ----------------------------------------------
    def _stage1_generation(self) -> list[dict[str, Any]]:
        s, cfg = self.state, self.cfg
        d = layout.ACTION.size
        if not s.setpoints_x:
            xs = latin_hypercube(self.rng, cfg.setpoint_initial, d)
            xs[0] = scripted_action()
            prefs = [np.full(layout.N_OBJECTIVES, 1.0 / layout.N_OBJECTIVES)] * len(xs)
            sources = ["scripted"] + ["lhs"] * (len(xs) - 1)
        else:
            model = ScoreModel(np.array(s.setpoints_x), np.array(s.setpoints_y))
            pool = candidate_pool(model, self.rng)
            w_a2, _ = sample_episode_weights(self.rng, self.prefs, 1.0)
            k = cfg.setpoint_batch - 1
            start = (s.rounds * k) % len(self.grid)
            grid_w = np.roll(self.grid, -start, axis=0)[:k]
            prefs = [w_a2, *grid_w]
            xs = propose(pool, np.array(prefs), cfg.setpoint_kappa)
            sources = ["a2"] + ["grid"] * (len(xs) - 1)
            s.rounds += 1
        # One seed for the whole generation: its set points compare on equal terms.
        seed = train_seed(cfg.seed, s.episode)
        actions = [np.asarray(x, dtype=np.float32) for x in xs]
        weights = [np.asarray(w) for w in prefs]
        # The generation's episodes are independent: on workers they run at once.
        rollouts = self.selection.rollouts(actions, weights, seed) if self.selection.workers > 1 else None
        rows = []
        for x, a, w, src in zip(xs, actions, weights, sources, strict=False):
            ro = next(rollouts) if rollouts is not None else None
            rows.append(self._episode(w, src, seed=seed, constant=a, rollout=ro))
            s.setpoints_x.append([float(v) for v in x])
            s.setpoints_y.append([float(v) for v in rows[-1]["_scores"]])
            if not self._stage1_left() or not self._budget_left():
                break
        if rollouts is not None:
            # Episodes past the budget ran but train nothing; the learner's timing says so.
            self._timing["unused_ticks"] += sum(ro.ticks for ro in rollouts)
        return rows

    def _stage2(self) -> None:
        """Fit the set-point map, warm up the critics, race the best constants (and the scripted one)."""
        s, cfg = self.state, self.cfg
        model = ScoreModel(np.array(s.setpoints_x), np.array(s.setpoints_y))
        pool = candidate_pool(model, self.rng)
        # Targets for the actor's set-point part: every grid preference and random ones.
        w_fit = np.concatenate([self.grid, self.rng.dirichlet(np.ones(layout.N_OBJECTIVES), 2048)])
        w_fit = np.array([project_to_simplex_with_floor(w, 0.0) for w in w_fit])
        targets = pool.x[best_for(pool, w_fit, -cfg.setpoint_trust)]
        mse = self.agent.distill(w_fit, targets, cfg.distill_steps)
        self.agent.anchor()
        log.info("set-point map fitted (MSE %.4f over %d preferences)", mse, len(w_fit))
        for _ in range(cfg.critic_warmup if len(self.agent.replay) >= cfg.batch_size else 0):
            self.agent.update_critic_only(0.4)
        # Race the scripted set point and the model's best constant for each grid preference.
        chosen = [scripted_action().astype(np.float64)]
        picks = list(best_for(pool, self.grid, -cfg.setpoint_trust))
        if self.archive.cells is not None:
            # And, per grid point, the best the model expects to stay above the scripted set point
            # over the whole cell (the race's cell check): the centre's best often does not.
            base = model.predict(chosen[0][None])[0][0]
            for g, cell in enumerate(self.archive.cells):
                i = best_in_cell(pool, self.grid[g], cell, base, -cfg.setpoint_trust)
                if i is not None:
                    picks.append(i)
        for x in pool.x[picks]:
            if all(np.linalg.norm(x - c) > 1e-6 for c in chosen):
                chosen.append(x)
        cands = [self._constant(x, "scripted" if i == 0 else f"setpoint{i}") for i, x in enumerate(chosen)]
        self._prefetch_screens([(c, None) for c in cands])
        if self.archive.cells is not None:
            self.archive.set_floor(cands[0], self._evaluate)
        for c in cands:
            self.archive.offer(c, self._evaluate)
        self._drop_prefetched()
        self._prune_snapshots()
        self._record_hv()
        s.stage = 3

    # --- one episode ---------------------------------------------------------------
    def _episode(
        self,
        w: NDArray[np.float64],
        source: str,
        seed: int,
        constant: NDArray[np.float32] | None = None,
        rollout: Rollout | None = None,
    ) -> dict[str, Any]:
        """One training episode: a constant set point (stage 1; `rollout` if it ran on a worker) or the
        actor with exploration (stage 3)."""
        cfg, s, agent = self.cfg, self.state, self.agent
        losses: dict[str, list[float]] = {"critic_loss": [], "actor_loss": [], "q_scalar": []}
        noise = 0.0
        held: NDArray[np.float64] | float = 0.0
        white = 0.0
        sde: NDArray[np.float64] | None = None
        if constant is None:
            noise = _noise(cfg, s.episode, self._expected_episodes())
            # The noise splits into a part drawn for the episode and white noise per
            # decision: the actions are set points whose effect shows over a cycle. The
            # per-episode part is a constant offset plus a state-dependent one (gSDE).
            offset_var = noise**2 * cfg.noise_held * (1.0 - cfg.noise_sde)
            sde_var = noise**2 * cfg.noise_held * cfg.noise_sde
            held = self.rng.normal(0.0, np.sqrt(offset_var), layout.ACTION.size)
            sde = self.rng.normal(0.0, np.sqrt(sde_var), (cfg.actor_hidden[-1], layout.ACTION.size))
            white = noise * np.sqrt(1.0 - cfg.noise_held)
        steps = NStep(agent.replay, cfg.n_step, cfg.gamma)
        info: dict[str, Any] = {}
        t_env = 0.0
        if constant is not None:
            # No learner update happens within a set point's episode, so it may have run elsewhere.
            ro = rollout if rollout is not None else rollout_constant(self.env, constant, w, seed)
            for o, a, r, n, term, trunc in ro.steps:
                steps.add(o, a, r, n, term, end=term or trunc)
            s.decisions += len(ro.steps)
            ticks, t_env, info = ro.ticks, ro.env_s, ro.info
        else:
            obs, _ = self.env.reset(seed=seed, options={"weights": w})
            ticks0 = self.env.ticks
            while True:
                action = np.clip(agent.act(obs, white, sde) + held, -1, 1).astype(np.float32)
                t0 = time.perf_counter()
                nxt, reward, terminated, truncated, info = self.env.step(action)
                t_env += time.perf_counter() - t0
                steps.add(obs, action, reward, nxt, terminated, end=terminated or truncated)
                s.decisions += 1
                obs = nxt
                if len(agent.replay) >= cfg.batch_size:
                    beta = cfg.per_beta0 + (1 - cfg.per_beta0) * min(1.0, s.ticks / max(1, self.total_ticks))
                    t1 = time.perf_counter()
                    for _ in range(cfg.updates_per_decision):
                        for k, v in agent.update(beta).items():
                            losses[k].append(v)
                    self._timing["update_s"] += time.perf_counter() - t1
                    self._timing["updates"] += cfg.updates_per_decision
                if terminated or truncated:
                    break
            ticks = self.env.ticks - ticks0
        s.ticks += ticks
        self._timing["ticks"] += ticks
        self._timing["tick_s"] += t_env
        scores = np.asarray(info["scores"], dtype=np.float64)
        self.prefs.observe(scores)
        s.episode += 1
        tm = self._timing
        row: dict[str, Any] = {
            "episode": s.episode,
            "stage": 1 if constant is not None else 3,
            "ticks": s.ticks,
            "source": source,
            "noise": round(noise, 4),
            "collisions": int(info["kpis"]["collisions"]),
            "updates_per_s": round(tm["updates"] / tm["update_s"], 1) if tm["update_s"] > 0 else "",
            "ticks_per_s": round(tm["ticks"] / tm["tick_s"], 1) if tm["tick_s"] > 0 else "",
            "_scores": scores,
        }
        row.update({f"w_{o}": round(float(v), 4) for o, v in zip(layout.OBJECTIVES, w, strict=True)})
        row.update({f"score_{o}": round(float(v), 4) for o, v in zip(layout.OBJECTIVES, scores, strict=True)})
        row.update({k: (round(float(np.mean(v)), 6) if v else "") for k, v in losses.items()})
        return row

    def _expected_episodes(self) -> int:
        if self.cfg.max_ticks is not None:
            return max(1, self.cfg.max_ticks // ticks_per_episode(self.cell_config))
        return self.cfg.episodes

    # --- the loop ----------------------------------------------------------------
    def run(self, progress: bool = True) -> dict[str, Any]:
        cfg, s = self.cfg, self.state
        log_path = self.run_dir / "train_log.csv"
        if not self._resumed:
            self.episodes.clear()  # kept episodes belong to the checkpoint they were run after
        new_log = not log_path.exists() or s.episode == 0
        log_file = log_path.open("w" if new_log else "a", newline="")
        writer = csv.DictWriter(log_file, fieldnames=LOG_FIELDS, extrasaction="ignore")
        if new_log:
            writer.writeheader()
        bar = tqdm(
            total=self.total_ticks,
            initial=s.ticks,
            disable=not progress,
            desc="apo-morl",
            unit="tick",
            dynamic_ncols=True,
        )
        t_start = time.perf_counter() - s.wall_s
        since_round = 0
        try:
            while self._budget_left():
                # More training (a resumed run given a larger budget) makes the final round and the
                # certification out of date: they run again at the end.
                s.final_round, self.certification = False, None
                if s.stage == 1 and self._stage1_left():
                    rows = self._stage1_generation()
                else:
                    if s.stage == 1:
                        self._stage2()
                    w, source = sample_episode_weights(self.rng, self.prefs, cfg.p_adaptive)
                    rows = [self._episode(w, source, seed=train_seed(cfg.seed, s.episode))]
                    since_round += 1
                    if since_round >= cfg.archive_every and self._budget_left():
                        since_round = 0
                        k = cfg.archive_round
                        start = (s.rounds * k) % len(self.grid)
                        self.offer_actor([int(g) for g in np.roll(np.arange(len(self.grid)), -start)[:k]])
                        s.rounds += 1
                s.wall_s = time.perf_counter() - t_start
                for row in rows:
                    hv = s.hv_curve[-1]["hv"] if s.hv_curve else 0.0
                    row.update(
                        wall_s=round(s.wall_s, 2),
                        archive_size=len(self.archive.filled),
                        archive_hv=hv,
                        selection_episodes=self.archive.episodes_run,
                    )
                    writer.writerow(row)
                log_file.flush()
                self.save_checkpoint()
                bar.update(s.ticks - bar.n)
                bar.set_postfix(
                    stage=s.stage,
                    archive=len(self.archive.filled),
                    hv=f"{s.hv_curve[-1]['hv']:.3f}" if s.hv_curve else "-",
                )
            if s.stage == 1:
                self._stage2()
            # A resumed finished run goes straight to its outputs: the final round and the
            # certification are deterministic, and running them again costs half an hour.
            if not s.final_round:
                self.offer_actor(range(len(self.grid)))
                s.final_round = True
                self.save_checkpoint()
            if cfg.certify_episodes and self.certification is None:
                self.certify(progress)
            s.wall_s = time.perf_counter() - t_start
            self.save_checkpoint()
        finally:
            bar.close()
            log_file.close()
            self.selection.close()
            if self.episodes.hits:
                log.info("%d selection episodes replayed from %s", self.episodes.hits, self.episodes.path)
        return self.write_outputs()

    def certify(self, progress: bool = True) -> Certification:
        """Run the finished archive's policies on the held-out seeds (training.certify)."""
        # The fallback, as the race offered it: its entry if it holds one, else a new snapshot.
        held = next((e.candidate for _, e in self.archive.filled if e.candidate.label == "scripted"), None)
        scripted = held or self._constant(scripted_action(), "scripted")
        sids = self.archive.snapshots() | {scripted.snapshot}
        specs = {sid: self._policy_spec(Candidate(sid)) for sid in sids}
        bar = tqdm(disable=not progress, desc="certify", unit="episode", dynamic_ncols=True)

        def tick(done: int, total: int) -> None:
            bar.total = total
            bar.update(done - bar.n)

        t0 = time.perf_counter()
        try:
            cert = certify_rows(
                self.archive.to_dict(),
                specs,
                self.selection.run_iter,
                (scripted.snapshot, specs[scripted.snapshot]),
                self.certify_seeds,
                self.cfg.certify_estimate,
                tick,
                self.reference_seeds,
            )
        finally:
            bar.close()
        cert.report["wall_s"] = time.perf_counter() - t0
        if held is None and not cert.uses_scripted:
            self.state.snapshots.pop(scripted.snapshot, None)
            self._constants.pop(scripted.snapshot, None)
        log.info(
            "certification: %d of %d policies removed for collisions, %d grid points on the scripted set point",
            len(cert.report["removed"]),
            cert.report["distinct_policies"],
            len(cert.report["fallback_grids"]),
        )
        self.certification = cert
        return cert

    def write_outputs(self) -> dict[str, Any]:
        s = self.state
        # Every snapshot the race's archive or the certified one refers to (`apo-morl certify`
        # can then run again from the race's rows).
        torch.save(s.snapshots, self.run_dir / "snapshots.pt")
        tm = self._timing
        summary = {
            "algorithm": "apo-morl",
            "config": self.cfg.to_dict(),
            "episodes": s.episode,
            "ticks": s.ticks,
            "selection_ticks": self.selection_ticks,
            "selection_episodes": self.archive.episodes_run,
            "refused_for_collisions": self.archive.refused_collision,
            "refused_by_cell_check": self.archive.refused_cell,
            "wall_s": s.wall_s,
            "grid": self.grid.tolist(),
            "archive": self.archive.to_dict(),
            "constants": {str(k): v.tolist() for k, v in self._constants.items()},
            "setpoint_episodes": len(s.setpoints_x),
            "hv_curve": s.hv_curve,
            "final_archive_hv": s.hv_curve[-1]["hv"] if s.hv_curve else 0.0,
            "learner": {
                "updates": tm["updates"],
                "updates_per_s": tm["updates"] / tm["update_s"] if tm["update_s"] > 0 else None,
                "env_ticks_per_s": tm["ticks"] / tm["tick_s"] if tm["tick_s"] > 0 else None,
                "update_s": tm["update_s"],
                "env_s": tm["tick_s"],
                # Ticks that ran on workers ahead of need and were never used (stage 1 past the budget).
                "unused_ticks": tm["unused_ticks"],
            },
            "cell_config_hash": self.cell_config.config_hash(),
            # RL runs differ between CPUs (float rounding, AVX-512 or not): say which one this was.
            "machine": machine_info(),
            "code_commit": code_commit(),
        }
        if self.certification is not None:
            summary["archive_race"] = summary["archive"]
            summary["archive"] = self.certification.rows
            summary["certification"] = self.certification.report
        (self.run_dir / "run.json").write_text(json.dumps(summary, indent=2, default=float))
        return summary


def _noise(cfg: ApoMorlConfig, episode: int, total: int) -> float:
    span = max(1.0, cfg.noise_decay_fraction * total)
    frac = min(1.0, episode / span)
    return cfg.noise_start + frac * (cfg.noise_end - cfg.noise_start)
