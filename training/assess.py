"""`apo-morl assess`: an exported archive on fresh seeds, as the service deploys it.

Every entry runs, conditioned on its own weights, through the deployed decision
timing and safety filter (`training.evaluate.run_episodes`) on seeds that no part
of training or selection used (`CALIBRATION_SEEDS`), and so does the scripted
set point. From those episodes:

- calibration: the share of (entry x objective) pairs whose fresh mean falls
  inside the 95 % CI stored in the manifest;
- the two-way split of each objective's sum of squares into policy, seed and
  residual parts over the scripted controller and the entries (docs/objectives.md);
- the share of the scripted controller's episodes at an objective's ceiling;
- collisions per entry (an entry must have none);
- each entry against the scripted set point at the entry's own weights: the mean
  utility difference w . (score - scripted score), paired by seed, and its verdict.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim_client.layout import OBJECTIVES
from training.paired import paired_verdict
from training.seeds import CALIBRATION_SEEDS
from training.variance import ceiling_share, two_way_split

SCRIPTED = "scripted"


def _episodes(archive: str, entry_id: str, seeds: Sequence[int]) -> dict[str, Any]:
    """Scores (seeds, 6) and collisions of one entry (or the scripted set point) on `seeds`."""
    from policy_store import PolicyStore
    from sim_client.cell import Cell
    from sim_client.config import CellConfig
    from sim_client.layout import layouts_dict
    from sim_client.scripted import scripted_action
    from training.baselines.evolutionary import FixedAction
    from training.evaluate import run_episodes

    cell = Cell(CellConfig())
    if entry_id == SCRIPTED:
        policy: Any = FixedAction(scripted_action())
        weights = np.full(len(OBJECTIVES), 1.0 / len(OBJECTIVES))
    else:
        store = PolicyStore(layouts_dict(), expected_config_hash=CellConfig().config_hash())
        entry = next(e for e in store.load(archive).entries if e.id == entry_id)
        policy, weights = entry, entry.weights
    eps = run_episodes(policy, weights, seeds, cell)
    return {
        "scores": [s.tolist() for s, _ in eps],
        "collisions": [int(k["collisions"]) for _, k in eps],
    }


def weight_blind(entry: Any, samples: int = 64) -> bool:
    """Whether an entry's action ignores the weights in its observation (a constant set point)."""
    from sim_client.layout import OBSERVATION

    rng = np.random.default_rng(0)
    w_index = OBSERVATION.slice("weights")
    for _ in range(samples):
        obs = rng.uniform(OBSERVATION.low, OBSERVATION.high).astype(np.float32)
        other = obs.copy()
        other[w_index] = rng.dirichlet(np.ones(len(OBJECTIVES))).astype(np.float32)
        if not np.array_equal(entry.act_raw(obs), entry.act_raw(other)):
            return False
    return True


def versus_scripted(
    fresh: dict[str, NDArray[np.float64]], weights: dict[str, Sequence[float] | NDArray[np.float64]]
) -> dict[str, dict[str, Any]]:
    """Per entry: w . (its scores - the scripted set point's) on each seed, its mean, p and verdict."""
    out: dict[str, dict[str, Any]] = {}
    for key, w in weights.items():
        d = (fresh[key] - fresh[SCRIPTED]) @ np.asarray(w, dtype=np.float64)
        p, verdict = paired_verdict(d)
        out[key] = {"diff": float(d.mean()), "p": p, "verdict": verdict}
    return out


def calibration_share(
    stored: dict[str, tuple[NDArray[np.float64], NDArray[np.float64]]], fresh: dict[str, NDArray[np.float64]]
) -> tuple[int, int]:
    """(pairs inside, pairs) of entry x objective: fresh mean within stored mean +- stored CI half-width."""
    inside = total = 0
    for key, (mean, ci) in stored.items():
        m = fresh[key].mean(axis=0)
        inside += int(np.sum(np.abs(m - mean) <= ci))
        total += m.size
    return inside, total


def expected_inside(ci95: NDArray[np.float64], df: int, fresh: NDArray[np.float64]) -> float:
    """The share of objectives whose fresh mean a perfectly calibrated stored CI would hold.

    Both means are noisy: the stored one with the sd its CI implies (half-width / t), the
    fresh one with its sample's sd / sqrt(n). Read off the stored CI rather than its episode
    count, so that it holds for a control-variate estimate (training.certify) as for a plain one.
    """
    from scipy import stats

    stored_sd = np.asarray(ci95, dtype=np.float64) / float(stats.t.ppf(0.975, max(df, 1)))
    fresh_sd = fresh.std(axis=0, ddof=1) / np.sqrt(len(fresh))
    sd = np.sqrt(stored_sd**2 + fresh_sd**2)
    z = np.divide(ci95, sd, out=np.full(len(sd), np.inf), where=sd > 0)
    # t with the stored estimate's degrees of freedom, as in training.evaluate.calibrated_coverage.
    return float(np.mean(2.0 * stats.t.cdf(z, max(df, 1)) - 1.0))


def assess(
    archive: Path,
    seeds: Sequence[int] = CALIBRATION_SEEDS[:30],
    workers: int = 2,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run every entry and the scripted set point on `seeds`; calibration, variance split, collisions."""
    from policy_store import PolicyStore
    from sim_client.config import CellConfig
    from sim_client.layout import layouts_dict

    store = PolicyStore(layouts_dict(), expected_config_hash=CellConfig().config_hash())
    loaded = store.load(archive)
    # Entries that share a weight-blind graph (a constant set point raced at several grid
    # points) act identically on every seed: run one of them, and count the policy once
    # in the variance split.
    rep: dict[str, str] = {SCRIPTED: SCRIPTED}
    first: dict[str, str] = {}
    for e in loaded.entries:
        key = e.file if weight_blind(e) else e.id
        rep[e.id] = first.setdefault(key, e.id)
    unique = sorted(set(rep.values()), key=list(rep.values()).index)
    runs: dict[str, dict[str, Any]] = {}
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(_episodes, str(archive), i, list(seeds)): i for i in unique}
        for n, fut in enumerate(futures, 1):
            runs[futures[fut]] = fut.result()
            if progress is not None:
                progress(n, len(unique))
    fresh = {i: np.asarray(runs[r]["scores"], dtype=np.float64) for i, r in rep.items()}
    ids = [SCRIPTED, *(e.id for e in loaded.entries)]
    stored = {e.id: (np.asarray(e.entry.objectives.mean), np.asarray(e.entry.objectives.ci95)) for e in loaded.entries}
    inside, pairs = calibration_share(stored, fresh)
    # What a perfectly calibrated archive would show with this many fresh seeds (both means are noisy).
    known = [
        expected_inside(stored[e.id][1], e.entry.episodes - 1, fresh[e.id])
        for e in loaded.entries
        if e.entry.episodes >= 2
    ]
    expected = float(np.mean(known)) if len(known) == len(loaded.entries) and len(seeds) >= 2 else None
    per_objective_inside = {
        name: float(np.mean([abs(fresh[k].mean(axis=0)[j] - m[j]) <= c[j] for k, (m, c) in stored.items()]))
        for j, name in enumerate(OBJECTIVES)
    }
    table = np.stack([fresh[i] for i in unique])  # (distinct policies, seeds, 6)
    split = {name: two_way_split(table[:, :, j])._asdict() for j, name in enumerate(OBJECTIVES)}
    ceiling = {name: ceiling_share(fresh[SCRIPTED][:, j]) for j, name in enumerate(OBJECTIVES)}
    versus = versus_scripted(fresh, {e.id: e.weights for e in loaded.entries})
    return {
        "archive": str(archive),
        "seeds": [int(s) for s in seeds],
        "entries": len(loaded.entries),
        "distinct_policies": len(unique),
        "calibration": {
            "inside": inside,
            "pairs": pairs,
            "share": inside / pairs if pairs else None,
            "expected_if_calibrated": expected,
            "per_objective": per_objective_inside,
        },
        "variance_split": split,
        "scripted_at_ceiling": ceiling,
        "collisions": {i: int(sum(runs[r]["collisions"])) for i, r in rep.items()},
        "fresh_mean": {i: fresh[i].mean(axis=0).tolist() for i in ids},
        "stored_mean": {k: m.tolist() for k, (m, _) in stored.items()},
        "versus_scripted": {
            "per_entry": versus,
            **{v: sum(r["verdict"] == v for r in versus.values()) for v in ("win", "tie", "loss")},
        },
    }


def format_report(r: dict[str, Any]) -> str:
    """The assessment as a short text table."""
    cal = r["calibration"]
    lines = [
        f"{r['archive']}: {r['entries']} entries ({r['distinct_policies']} distinct policies), "
        f"{len(r['seeds'])} fresh seeds ({r['seeds'][0]}..{r['seeds'][-1]})",
        f"calibration: {cal['inside']}/{cal['pairs']} entry x objective pairs inside the stored 95 % CI "
        f"({100 * cal['share']:.1f} %; {100 * cal['expected_if_calibrated']:.1f} % expected if perfectly calibrated)"
        if cal.get("expected_if_calibrated") is not None
        else f"({100 * cal['share']:.1f} %)",
        "",
        f"{'objective':<12} {'policy':>7} {'seed':>7} {'resid.':>7} {'CI ok':>7} {'scripted at ceiling':>20}",
    ]
    for name in OBJECTIVES:
        s = r["variance_split"][name]
        lines.append(
            f"{name:<12} {100 * s['policy']:6.1f}% {100 * s['seed']:6.1f}% {100 * s['residual']:6.1f}% "
            f"{100 * cal['per_objective'][name]:6.1f}% {100 * r['scripted_at_ceiling'][name]:19.1f}%"
        )
    vs = r["versus_scripted"]
    diffs = [e["diff"] for e in vs["per_entry"].values()]
    spread = f"; utility difference {min(diffs):+.4f} .. {max(diffs):+.4f}" if diffs else ""
    lines += [
        "",
        f"against the scripted set point at each entry's weights (paired t, alpha 0.05): "
        f"{vs['win']} better, {vs['tie']} ties, {vs['loss']} worse{spread}",
    ]
    hit = {k: v for k, v in r["collisions"].items() if v}
    lines += ["", f"collisions: {sum(hit.values())} ({', '.join(hit) if hit else 'none'})"]
    return "\n".join(lines)


def write(r: dict[str, Any], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(r, indent=2))
