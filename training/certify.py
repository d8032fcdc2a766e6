"""Certification after the race: held-out estimates and a collision screen for every archive policy.

The racing (training.racing) stores, for each grid preference, the estimate of
the 10 selection episodes that chose the entry: the best of many candidates on
the same seeds, so its mean is biased upwards (the winner's curse), and 10
clean episodes do not make a set point collision-free. On the committed default
archive, fresh seeds put 86.9 % of the entry x objective pairs inside the stored
95 % CI (bar: 90 %) and found 4 collisions in 330 episodes (bar: none).

Certification runs each distinct deployed policy of the finished archive (a
weight-blind constant once; a conditioned policy at each grid preference it
holds, with those weights in its observation) on held-out seeds that neither
training nor the race used (`CERTIFICATION_SEEDS`, 20 010 - 20 039), through
the same deployed path as the race (`SelectionPool`: sim_client.control's
DeployedPolicy, a decision every 5 ticks, the safety filter every tick):

1. the first `estimate` of those episodes (default 10) become the entry's
   stored mean, CI, per-seed scores and KPIs: an unbiased estimate of the same
   width as the race's, which a 30-episode fresh mean should fall inside about
   95 % of the time; the race's estimate is kept beside it for reference;
2. all of them (default 30) screen it for collisions: a policy that collides in
   any is removed, and every grid point it held falls back to the scripted set
   point, screened the same way (if it collides too, the grid point is left
   out). Not a re-selection on the certification seeds: choosing the best
   survivor on them would make their estimate the winner's again.

With reference seeds (the trainer's default: 200 of `REFERENCE_SEEDS`), the
scripted set point also runs the held-out seeds and the reference block, and each
stored estimate is corrected by its shift between the two (`ControlVariate`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from sim_client.layout import N_OBJECTIVES, OBJECTIVES
from training.evaluate import hypervolume
from training.interface import run_constants
from training.racing import mean_ci, mean_kpis
from training.seeds import CERTIFICATION_ESTIMATE, CERTIFICATION_SEEDS, REFERENCE_SEEDS
from training.selection_pool import EpisodeResult, PolicySpec

#: run(spec, weights, seeds) -> one (scores, KPI summary, ticks) per seed, in seed order
Runner = Callable[[PolicySpec, NDArray[np.float64], Sequence[int]], Iterable[EpisodeResult]]
#: (episodes done, episodes planned)
Progress = Callable[[int, int], None]
#: A deployed policy: (snapshot, None) for a weight-blind one, (snapshot, grid index) for a conditioned one.
Unit = tuple[int, int | None]

SCRIPTED_LABEL = "scripted"


@dataclass
class Certification:
    """The certified archive rows (grid order), the report for run.json, and whether the fallback was used."""

    rows: list[dict[str, Any]]
    report: dict[str, Any]
    uses_scripted: bool


def unit_of(row: Mapping[str, Any]) -> Unit:
    return (int(row["snapshot"]), None if row.get("weight_blind") else int(row["grid"]))


@dataclass(frozen=True)
class ControlVariate:
    """The scripted set point on the estimate's seeds and on the reference block.

    Every entry runs the same held-out seeds, so an atypical block shifts all their
    means together (on the default archive of 2026-12-24, wear by about +0.01 on all
    nine policies, twice the CI's standard error). The scripted set point runs those
    seeds too, and a reference block that nothing else uses gives its long-run mean; an
    entry's estimate is then mean(entry - scripted) on the held-out seeds + that
    long-run mean. It removes the block's shift insofar as the entry shares it with the
    scripted set point, and it moves every entry by the same amount per objective, so
    the differences between entries (which the common seeds measure well), the
    archive's dominance and both selection rules' choices are exactly as before.
    """

    on_seeds: NDArray[np.float64]  # (estimate seeds, 6): the scripted set point on the entries' seeds
    reference: NDArray[np.float64]  # (reference seeds, 6)

    @property
    def shift(self) -> NDArray[np.float64]:
        """The estimate block's mean minus the reference's, per objective: what is removed."""
        return np.asarray(self.on_seeds.mean(axis=0) - self.reference.mean(axis=0), dtype=np.float64)


def _estimate(eps: Sequence[EpisodeResult], n: int, cv: ControlVariate | None = None) -> dict[str, Any]:
    scores = np.array([e[0] for e in eps[:n]], dtype=np.float64)
    mean, ci = mean_ci(scores)
    out: dict[str, Any] = {"mean": mean.tolist(), "ci95": ci.tolist()}
    if cv is not None and len(scores) >= 2:
        d = scores - cv.on_seeds
        var = d.var(axis=0, ddof=1) / len(d) + cv.reference.var(axis=0, ddof=1) / len(cv.reference)
        cv_mean = d.mean(axis=0) + cv.reference.mean(axis=0)
        cv_ci = stats.t.ppf(0.975, len(d) - 1) * np.sqrt(var)
        out = {
            "mean": cv_mean.tolist(),
            "ci95": cv_ci.tolist(),
            "plain": {"mean": mean.tolist(), "ci95": ci.tolist()},
        }
    out.update(scores=scores.tolist(), kpis=mean_kpis([e[1] for e in eps[:n]]), episodes=len(scores))
    return out


def certify_rows(
    rows: Sequence[Mapping[str, Any]],
    specs: Mapping[int, PolicySpec],
    run: Runner,
    scripted: tuple[int, PolicySpec],
    seeds: Sequence[int] = CERTIFICATION_SEEDS,
    estimate: int = CERTIFICATION_ESTIMATE,
    progress: Progress | None = None,
    reference: Sequence[int] = (),
) -> Certification:
    """Certify the race's archive rows (RacingArchive.to_dict()) on held-out `seeds`.

    `specs` maps every snapshot of `rows` to its policy; `scripted` is the snapshot id
    and spec of the scripted set point, the fallback (run only if a fallback is needed,
    unless it is already in the archive). With `reference` seeds, the scripted set point
    also runs on them and on `seeds`, and every estimate uses it as a control variate
    (ControlVariate); without, an estimate is the plain mean of the held-out episodes.
    """
    seeds = tuple(int(s) for s in seeds)
    if not 2 <= estimate <= len(seeds):
        raise ValueError(f"need 2 <= estimate ({estimate}) <= certification episodes ({len(seeds)})")
    race_seeds = sorted({int(s) for r in rows for s in r.get("seeds", [])})
    reference = tuple(int(s) for s in reference)
    if reference and (set(reference) & (set(seeds) | set(race_seeds)) or len(reference) < 2):
        raise ValueError(
            f"the control variate's reference block ({len(reference)} seeds) must hold at least 2 seeds "
            "that neither the certification nor the race uses"
        )
    if set(race_seeds) & set(seeds):
        raise ValueError(
            f"certification seeds overlap the race's ({sorted(set(race_seeds) & set(seeds))[:5]} ...): "
            "the held-out estimate would be the winner's again"
        )
    units: dict[Unit, list[Mapping[str, Any]]] = {}
    for r in rows:
        units.setdefault(unit_of(r), []).append(r)
    scripted_sid, scripted_spec = scripted
    scripted_unit: Unit = (scripted_sid, None)
    planned = len(units) * len(seeds)
    if reference:
        planned += len(reference) + (0 if scripted_unit in units else len(seeds))
    done = 0
    episodes: dict[Unit, list[EpisodeResult]] = {}

    def measure(spec: PolicySpec, weights: NDArray[np.float64], on: Sequence[int] = seeds) -> list[EpisodeResult]:
        nonlocal done
        out: list[EpisodeResult] = []
        for ep in run(spec, weights, on):
            out.append(ep)
            done += 1
            if progress is not None:
                progress(done, planned)
        if len(out) != len(on):
            raise RuntimeError(f"the runner returned {len(out)} episodes for {len(on)} seeds")
        return out

    equal = np.full(N_OBJECTIVES, 1.0 / N_OBJECTIVES)
    for unit, held in units.items():
        sid, g = unit
        episodes[unit] = measure(specs[sid], equal if g is None else np.asarray(held[0]["weights"], dtype=np.float64))
    cv: ControlVariate | None = None
    ref_eps: list[EpisodeResult] = []
    if reference:
        if scripted_unit not in episodes:
            episodes[scripted_unit] = measure(scripted_spec, equal)
        ref_eps = measure(scripted_spec, equal, reference)
        cv = ControlVariate(
            np.array([e[0] for e in episodes[scripted_unit][:estimate]], dtype=np.float64),
            np.array([e[0] for e in ref_eps], dtype=np.float64),
        )

    def collisions(unit: Unit) -> list[int]:
        return [int(k["collisions"]) for _, k, _ in episodes[unit]]

    def unit_report(unit: Unit, label: str, grids: list[int], race: Mapping[str, Any] | None) -> dict[str, Any]:
        hits = collisions(unit)
        est = _estimate(episodes[unit], estimate, cv)
        rep: dict[str, Any] = {
            "snapshot": unit[0],
            "conditioning": unit[1],
            "label": label,
            "grids": grids,
            "collisions": sum(hits),
            "colliding_seeds": [s for s, c in zip(seeds, hits, strict=True) if c],
            "certified": sum(hits) == 0,
            "mean": est["mean"],
            "ci95": est["ci95"],
            "screen_mean": np.mean([e[0] for e in episodes[unit]], axis=0).tolist(),
        }
        if race is not None:
            rep["race"] = {"mean": list(race["mean"]), "ci95": list(race["ci95"]), "episodes": race.get("episodes")}
            rep["race_minus_heldout"] = (np.asarray(race["mean"]) - np.asarray(est["mean"])).tolist()
        return rep

    def certified_row(base: Mapping[str, Any], unit: Unit, race: Mapping[str, Any] | None) -> dict[str, Any]:
        row = dict(base)
        row.update(_estimate(episodes[unit], estimate, cv))
        row["seeds"] = list(seeds[:estimate])
        row["collisions"] = sum(collisions(unit))
        row["certification"] = {"seeds": list(seeds), "episodes": len(seeds), "collisions": row["collisions"]}
        row["race"] = (
            None
            if race is None
            else {k: race.get(k) for k in ("mean", "ci95", "episodes", "seeds", "collisions", "scores")}
        )
        return row

    out: dict[int, dict[str, Any]] = {}
    policies, removed, fallback_grids = [], [], []
    for unit, held in units.items():
        grids = [int(r["grid"]) for r in held]
        # Weight-blind rows share their race measurement (raced once): any row's estimate is it.
        rep = unit_report(unit, str(held[0].get("label", "")), grids, held[0])
        policies.append(rep)
        if rep["certified"]:
            for r in held:
                out[int(r["grid"])] = certified_row(r, unit, r)
        else:
            removed.append({k: rep[k] for k in ("snapshot", "conditioning", "label", "grids", "collisions")})
            fallback_grids += grids
    fallback_grids.sort()
    scripted_report: dict[str, Any] | None = None
    left_out: list[int] = []
    uses_scripted = False
    if fallback_grids:
        if scripted_unit not in episodes:
            planned += len(seeds)
            episodes[scripted_unit] = measure(scripted_spec, equal)
        scripted_report = unit_report(scripted_unit, SCRIPTED_LABEL, fallback_grids, None)
        if scripted_report["certified"]:
            uses_scripted = True
            by_grid = {int(r["grid"]): r for r in rows}
            for g in fallback_grids:
                old = by_grid[g]
                base = {
                    "grid": g,
                    "snapshot": scripted_sid,
                    "label": SCRIPTED_LABEL,
                    "weight_blind": True,
                    "weights": list(old["weights"]),
                    "fallback_for": {"snapshot": int(old["snapshot"]), "label": old.get("label", "")},
                }
                out[g] = certified_row(base, scripted_unit, None)
        else:
            left_out = fallback_grids
    certified = [out[g] for g in sorted(out)]
    points = np.array([r["mean"] for r in certified]) if certified else np.zeros((0, N_OBJECTIVES))
    report = {
        "seeds": list(seeds),
        "estimate_seeds": list(seeds[:estimate]),
        "estimate_episodes": estimate,
        "screen_episodes": len(seeds),
        "racing_seeds": race_seeds,
        "entries_before": len(rows),
        "entries_after": len(certified),
        "distinct_policies": len(units),
        "policies": policies,
        "removed": removed,
        "fallback_grids": fallback_grids if uses_scripted else [],
        "scripted": scripted_report,
        "left_out": left_out,
        "control_variate": None
        if cv is None
        else {
            "reference_seeds": list(reference),
            "reference_mean": cv.reference.mean(axis=0).tolist(),
            "shift_removed": cv.shift.tolist(),
        },
        "episodes": sum(len(v) for v in episodes.values()) + len(ref_eps),
        "ticks": int(sum(e[2] for v in [*episodes.values(), ref_eps] for e in v)),
        "hypervolume": hypervolume(points, mc_samples=0).moocore if len(points) else 0.0,
    }
    return Certification(certified, report, uses_scripted)


def cell_config_for_hash(config_hash: str) -> Any:
    """The cell a run trained on, from its recorded hash: the default one or the smoke budgets' one."""
    from sim_client.config import CellConfig

    for cfg in (CellConfig(), CellConfig(time_cap=20.0)):
        if cfg.config_hash() == config_hash:
            return cfg
    raise ValueError(f"the run's cell (config hash {config_hash[:12]}) is neither today's default nor the smoke cell")


def certify_run(
    run_dir: Path,
    workers: int = 2,
    seeds: Sequence[int] = CERTIFICATION_SEEDS,
    estimate: int = CERTIFICATION_ESTIMATE,
    progress: Progress | None = None,
    reference: Sequence[int] = REFERENCE_SEEDS,
) -> dict[str, Any]:
    """Certify a finished APO-MORL run directory in place; returns the report.

    run.json's `archive` becomes the certified rows and the race's rows are kept as
    `archive_race` (certifying again starts from them); the scripted set point's
    snapshot is added to snapshots.pt when a grid point falls back to it.
    """
    import torch

    from sim_client.scripted import scripted_action
    from training.nets import Actor
    from training.selection_pool import SelectionPool

    run_dir = Path(run_dir)
    summary: dict[str, Any] = json.loads((run_dir / "run.json").read_text())
    race_rows: list[dict[str, Any]] = summary.get("archive_race") or summary["archive"]
    if not race_rows:
        raise ValueError(f"{run_dir} has an empty archive: nothing to certify")
    hidden = tuple(summary["config"]["actor_hidden"])
    snapshots: dict[int, dict[str, torch.Tensor]] = torch.load(run_dir / "snapshots.pt", weights_only=True)
    constants = run_constants(summary)

    def spec(sid: int) -> PolicySpec:
        if sid in constants:
            return ("constant", constants[sid])
        return ("actor", hidden, {k: v.detach().cpu().numpy() for k, v in snapshots[sid].items()})

    specs = {int(r["snapshot"]): spec(int(r["snapshot"])) for r in race_rows}
    action = scripted_action().astype(np.float32)
    scripted_sid = next((sid for sid, a in constants.items() if np.allclose(a, action, atol=1e-7)), None)
    if scripted_sid is None:
        scripted_sid = max([*snapshots, *constants, 0]) + 1
    t0 = time.perf_counter()
    pool = SelectionPool(cell_config_for_hash(summary["cell_config_hash"]), workers)
    try:
        cert = certify_rows(
            race_rows, specs, pool.run_iter, (scripted_sid, ("constant", action)), seeds, estimate, progress, reference
        )
    finally:
        pool.close()
    cert.report["wall_s"] = time.perf_counter() - t0
    if cert.uses_scripted and scripted_sid not in snapshots:
        actor = Actor(hidden).make_constant(action.astype(np.float64))
        snapshots[scripted_sid] = {k: v.detach().clone() for k, v in actor.state_dict().items()}
        tmp = run_dir / "snapshots.pt.tmp"
        torch.save(snapshots, tmp)
        tmp.replace(run_dir / "snapshots.pt")
    if cert.uses_scripted:
        constants[scripted_sid] = action
    summary["archive_race"] = race_rows
    summary["archive"] = cert.rows
    summary["certification"] = cert.report
    summary["constants"] = {str(k): v.tolist() for k, v in sorted(constants.items())}
    tmp = run_dir / "run.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2, default=float))
    tmp.replace(run_dir / "run.json")
    return cert.report


def format_report(r: Mapping[str, Any]) -> str:
    """The certification as a few lines of text."""
    seeds = r["seeds"]
    lines = [
        f"certified {r['distinct_policies']} distinct policies on {len(seeds)} held-out seeds "
        f"({seeds[0]}..{seeds[-1]}; the estimate from the first {r['estimate_episodes']}), "
        f"{r['episodes']} episodes, {r['ticks']} ticks",
        f"{'snapshot':>8} {'label':<12} {'grids':>5} {'coll.':>5}  race - held-out utility at equal weights",
    ]
    for p in r["policies"]:
        gap = float(np.mean(p["race_minus_heldout"])) if "race_minus_heldout" in p else float("nan")
        lines.append(f"{p['snapshot']:>8} {p['label']:<12} {len(p['grids']):>5} {p['collisions']:>5}  {gap:+.4f}")
    for m in r["removed"]:
        lines.append(
            f"removed snapshot {m['snapshot']} ({m['label']}): {m['collisions']} collisions; "
            f"grid points {', '.join(f'g{g:02d}' for g in m['grids'])}"
        )
    s = r["scripted"]
    if s is not None:
        verdict = "clean" if s["certified"] else f"{s['collisions']} collisions"
        lines.append(f"fallback: the scripted set point ({verdict}) at {len(s['grids'])} grid points")
    if r["left_out"]:
        lines.append(f"left out (no clean policy): {', '.join(f'g{g:02d}' for g in r['left_out'])}")
    cv = r.get("control_variate")
    if cv:
        shift = ", ".join(f"{o} {x:+.4f}" for o, x in zip(OBJECTIVES, cv["shift_removed"], strict=True))
        lines.append(
            f"control variate: the scripted set point on {len(cv['reference_seeds'])} reference seeds; "
            f"the held-out block's shift removed from every estimate: {shift}"
        )
    lines.append(f"entries: {r['entries_before']} -> {r['entries_after']}")
    return "\n".join(lines)
