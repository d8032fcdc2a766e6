"""APO-MORL behind the common interface: deploy an archive entry by the nearest or the utility rule."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import fields
from pathlib import Path
from typing import Any, get_args, get_type_hints

import numpy as np
import torch
from numpy.typing import NDArray

from training.agent import TorchPolicy
from training.apo_morl import ApoMorlTrainer, ConstantPolicy, ticks_per_episode
from training.config import ApoMorlConfig
from training.evaluate import Deployment
from training.interface import Trained, TrainRequest, run_constants
from training.nets import Actor


def config_for(req: TrainRequest) -> ApoMorlConfig:
    per_episode = ticks_per_episode(req.cell_config)
    episodes = req.episodes if req.episodes is not None else max(1, req.ticks // per_episode) + 1
    cfg = ApoMorlConfig(seed=req.seed, episodes=episodes, max_ticks=None if req.episodes else req.ticks)
    # A handful of archive rounds over the RL stage, whatever the budget.
    expected = min(episodes, max(1, req.ticks // per_episode)) if req.episodes is None else episodes
    rl_episodes = max(1, round((1.0 - cfg.setpoint_fraction) * expected))
    cfg.archive_every = max(2, min(20, rl_episodes // 4))
    if req.is_smoke:
        # Smoke budgets: exercise every code path in seconds.
        cfg.archive_episodes, cfg.archive_screen, cfg.archive_every = 2, 1, 1
        # The coarse grid (7), offered 3 at a time: rotation, full final round and cells all run.
        cfg.grid, cfg.archive_round = "coarse", 3
        cfg.setpoint_initial, cfg.setpoint_batch, cfg.distill_steps, cfg.critic_warmup = 2, 2, 50, 20
        cfg.certify_episodes, cfg.certify_estimate, cfg.certify_reference = 2, 2, 2
    return apply_overrides(cfg, req.overrides)


def apply_overrides(cfg: ApoMorlConfig, overrides: dict[str, Any]) -> ApoMorlConfig:
    """Set config fields by name, each converted to the field's type; an unknown name is refused."""
    for key, value in overrides.items():
        if key not in {f.name for f in fields(cfg)}:
            raise ValueError(f"unknown APO-MORL config field {key!r} (see training/config.py)")
        current = getattr(cfg, key)
        if isinstance(current, bool) or not isinstance(current, int | float | str):
            raise ValueError(f"config field {key!r} is not a number or a string; it cannot be overridden")
        choices = get_args(get_type_hints(type(cfg))[key]) if isinstance(current, str) else ()
        if choices and value not in choices:
            raise ValueError(f"config field {key!r} is one of {', '.join(map(str, choices))}; got {value!r}")
        setattr(cfg, key, type(current)(value))
    return cfg


def train(req: TrainRequest) -> Trained:
    cfg = config_for(req)
    trainer = ApoMorlTrainer(cfg, req.out_dir, req.cell_config, workers=req.workers)
    if trainer.checkpoint_path.exists():
        trainer.load_checkpoint()
    summary = trainer.run(progress=req.progress)
    entries = summary["archive"]
    deploy = make_deploy(entries, trainer.state.snapshots, cfg.actor_hidden, "nearest", run_constants(summary))
    return Trained(
        deploy,
        summary["ticks"],
        summary["wall_s"],
        summary["hv_curve"],
        {
            "archive_size": len(entries),
            "distinct_policies": len({e["snapshot"] for e in entries}),
            "episodes": summary["episodes"],
            "selection": "nearest",
            "learner": summary["learner"],
            "refused_for_collisions": summary["refused_for_collisions"],
            "certification": _certification_brief(summary.get("certification")),
            "stored_estimates": stored_estimates(entries),
        },
        n_policies=len(entries),
        selection_ticks=summary["selection_ticks"],
    )


def _certification_brief(report: dict[str, Any] | None) -> dict[str, Any] | None:
    """What the certification removed and where the scripted set point stands in (training.certify)."""
    if report is None:
        return None
    keys = ("seeds", "estimate_episodes", "removed", "fallback_grids", "left_out", "entries_after", "ticks")
    return {k: report[k] for k in keys}


def entry_label(i: int, e: dict[str, Any]) -> str:
    """How the evaluation names archive entry i (the label ties test results to stored estimates)."""
    return f"entry{i}-s{e['snapshot']}-{e.get('label', '')}"


def stored_estimates(entries: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Each entry's selection mean, 95 % CI and episode count, by evaluation label (for the calibration check)."""
    return {
        entry_label(i, e): {"mean": e["mean"], "ci95": e["ci95"], "episodes": e.get("episodes")}
        for i, e in enumerate(entries)
    }


def make_deploy(
    entries: list[dict[str, Any]],
    snapshots: dict[int, dict[str, torch.Tensor]],
    hidden: tuple[int, ...],
    rule: str,
    constants: Mapping[int, NDArray[np.float32]] | None = None,
) -> Callable[[NDArray[np.float64]], Deployment]:
    """The policy store's two selection rules over an archive.

    nearest: the entry whose conditioning weights are nearest to w (the article's rule);
    utility: the entry with the highest measured w . objectives (on the selection seeds).
    `constants` (run.json's, snapshot -> action) deploys a set point as the exact action the
    race and the certification ran, as the export writes it.
    """
    weights = np.array([e["weights"] for e in entries])
    means = np.array([e["mean"] for e in entries])
    exact = dict(constants or {})
    # A set point needs no snapshot (a kept run holds only its learned ones: training.redeploy).
    policies: dict[int, TorchPolicy | ConstantPolicy] = {int(k): ConstantPolicy(a) for k, a in exact.items()}
    for sid, sd in snapshots.items():
        if int(sid) in policies:
            continue
        actor = Actor(tuple(hidden))
        actor.load_state_dict({k: torch.as_tensor(v) for k, v in sd.items()})
        policies[int(sid)] = TorchPolicy(actor)

    def deploy(w: NDArray[np.float64]) -> Deployment:
        scores = -np.sum((weights - w) ** 2, axis=1) if rule == "nearest" else means @ w
        i = int(np.argmax(scores))
        e = entries[i]
        label = entry_label(i, e)
        return Deployment(
            policies[int(e["snapshot"])], label, np.asarray(e["weights"]), weight_blind=bool(e.get("weight_blind"))
        )

    return deploy


def deploy_from_run(run_dir: Path, rule: str) -> tuple[Callable[[NDArray[np.float64]], Deployment], dict[str, Any]]:
    """A finished run's archive deployed with `rule` (nearest or utility), and its run.json."""
    missing = [p for p in (run_dir / "run.json", run_dir / "snapshots.pt") if not p.exists()]
    if missing:
        raise FileNotFoundError(f"{', '.join(map(str, missing))} missing: no finished apo-morl run in {run_dir}")
    run: dict[str, Any] = json.loads((run_dir / "run.json").read_text())
    snapshots = torch.load(run_dir / "snapshots.pt", weights_only=True)
    deploy = make_deploy(run["archive"], snapshots, tuple(run["config"]["actor_hidden"]), rule, run_constants(run))
    return deploy, run


def reuse_with_utility(req: TrainRequest) -> Trained:
    """APO-MORL's finished run for this seed, deployed with the utility rule instead (no training)."""
    candidates = [req.out_dir, req.out_dir.parent.parent / "apo-morl" / f"seed{req.seed}"]
    run_dir = next((d for d in candidates if (d / "run.json").exists() and (d / "snapshots.pt").exists()), None)
    if run_dir is None:
        raise RuntimeError(
            f"apo-morl-utility reuses a finished apo-morl run; none for seed {req.seed} in "
            f"{' or '.join(str(c) for c in candidates)}: train apo-morl first"
        )
    deploy, run = deploy_from_run(run_dir, "utility")
    return Trained(
        deploy,
        int(run["ticks"]),
        float(run["wall_s"]),
        run["hv_curve"],
        {
            "archive_size": len(run["archive"]),
            "distinct_policies": len({e["snapshot"] for e in run["archive"]}),
            "episodes": run["episodes"],
            "selection": "utility",
            "reused_run": str(run_dir),
            "learner": run.get("learner"),
            "stored_estimates": stored_estimates(run["archive"]),
        },
        n_policies=len(run["archive"]),
        selection_ticks=int(run.get("selection_ticks", 0)),
    )
