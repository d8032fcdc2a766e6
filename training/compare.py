"""`apo-morl compare`: every algorithm x seed, statistics, tables and plots.

Runs are independent; they go to a local process pool, or to Ray tasks when a
Ray address is given. Finished runs (raw JSON present) are not redone, so an
interrupted comparison resumes where it stopped, on another machine too when the raw
JSON is copied there: a run that reuses another's starts as soon as that one finishes,
so no finished run needs its directory kept (`next_task`).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import multiprocessing as mp
import os
import platform
import time
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from sim_client.layout import OBJECTIVES
from training.algorithms import DEPENDS
from training.bars import RULES, judge, markdown
from training.paired import ALPHA, paired_verdict
from training.redeploy import redeploy_one
from training.runs import rescore, run_one

log = logging.getLogger(__name__)
REFERENCE = "apo-morl"
BASELINE = "scripted"


class NoResultsError(RuntimeError):
    """Nothing to tabulate: none of the runs asked for has a raw file."""


def _task(
    algorithm: str,
    seed: int,
    budget: str,
    out_dir: str,
    overrides: dict[str, Any] | None = None,
    redeploy_from: str | None = None,
) -> str:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if redeploy_from is not None:
        redeploy_one(algorithm, seed, Path(redeploy_from), Path(out_dir), budget)
    else:
        run_one(algorithm, seed, budget, Path(out_dir), overrides=overrides)
    return f"{algorithm}/{seed}"


def raw_path(out_dir: Path, algorithm: str, seed: int) -> Path:
    return out_dir / "raw" / f"{algorithm}_seed{seed}.json"


Task = tuple[str, int]


def next_task(queue: Sequence[Task], unfinished: set[Task]) -> Task | None:
    """The queued run to start next, or None while every queued run waits on an unfinished one.

    A run that reuses another's (DEPENDS) starts as soon as that one has finished, ahead of
    the rest of the queue: the finished run's directory is then needed for minutes, not
    until the whole comparison ends, so an interrupted comparison loses no work that only
    a kept run directory could resume.
    """
    ready = [t for t in queue if (DEPENDS.get(t[0]), t[1]) not in unfinished]
    dependents = [t for t in ready if t[0] in DEPENDS]
    pick = dependents or ready
    return pick[0] if pick else None


def run_all(
    algorithms: Sequence[str],
    seeds: Sequence[int],
    budget: str,
    out_dir: Path,
    workers: int = 2,
    ray_address: str | None = None,
    use_ray: bool = False,
    progress: bool = True,
    overrides: dict[str, Any] | None = None,
    redeploy_from: Path | None = None,
) -> None:
    """Run every missing (algorithm, seed) pair, `workers` at a time; `overrides` set APO-MORL config fields.

    With `redeploy_from`, a run is not trained but the source comparison's run deployed again
    on this checkout's cell (training.redeploy)."""
    queue: list[Task] = [(a, s) for s in seeds for a in algorithms if not raw_path(out_dir, a, s).exists()]
    if redeploy_from is not None:
        # An unfinished source comparison: deploy again what it has, and say what it lacks.
        lacking = [t for t in queue if not raw_path(redeploy_from, *t).exists()]
        if lacking:
            names = ", ".join(f"{a}/{s}" for a, s in lacking)
            log.warning(
                "%s has not finished %d of the runs asked for; left out: %s", redeploy_from, len(lacking), names
            )
        queue = [t for t in queue if t not in lacking]
    if not queue:
        return
    from tqdm import tqdm

    source = None if redeploy_from is None else str(redeploy_from)
    desc = f"compare ({budget})" if source is None else f"redeploy ({budget})"
    bar = tqdm(total=len(queue), desc=desc, unit="run", disable=not progress)
    if ray_address is not None or use_ray:
        import ray

        ray.init(address=ray_address, ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(_task)
        in_flight: dict[Any, Task] = {}
        while queue or in_flight:
            while len(in_flight) < workers and (t := next_task(queue, {*queue, *in_flight.values()})):
                queue.remove(t)
                in_flight[remote.remote(t[0], t[1], budget, str(out_dir), overrides, source)] = t
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                in_flight.pop(ref)
                bar.set_postfix_str(ray.get(ref))
                bar.update(1)
        ray.shutdown()
    else:
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            running: dict[Future[str], Task] = {}
            while queue or running:
                while len(running) < workers and (t := next_task(queue, {*queue, *running.values()})):
                    queue.remove(t)
                    running[pool.submit(_task, t[0], t[1], budget, str(out_dir), overrides, source)] = t
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for fut in finished:
                    running.pop(fut)
                    bar.set_postfix_str(fut.result())
                    bar.update(1)
    bar.close()


def _tally(names: Sequence[str]) -> list[str]:
    """'name: n runs' for each distinct name, sorted."""
    return [f"{name}: {n} runs" for name, n in sorted(Counter(names).items())]


def run_machines(results: Sequence[dict[str, Any]]) -> list[str]:
    """The distinct CPUs the runs trained on, with how many runs each (raw files before
    09fa809 name no CPU): RL results follow the machine's float rounding."""
    machines = [r.get("machine") or {} for r in results]
    return _tally([f"{m['cpu']} ({m.get('simd', '?')})" if "cpu" in m else "CPU not recorded" for m in machines])


def run_commits(results: Sequence[dict[str, Any]]) -> list[str]:
    """The distinct commits the runs' code came from, with how many runs each (raw files
    before the record name none): a fix to the cell changes results but not its config hash."""
    return _tally([r.get("code_commit") or "commit not recorded" for r in results])


def redeployed_on(results: Sequence[dict[str, Any]]) -> list[str]:
    """For runs deployed again without training (training.redeploy): the code and CPU of that
    evaluation, with how many runs each."""
    again = [r["redeployed"] for r in results if "redeployed" in r]
    return _tally([f"{r['code_commit']} on {r['machine'].get('cpu', '?')}" for r in again])


def load_results(out_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out_dir / "raw").glob("*.json"))]


def cohens_d(a: np.ndarray, b: np.ndarray) -> float:
    """Standardised mean difference (a - b) with the pooled standard deviation."""
    na, nb = len(a), len(b)
    if na < 2 or nb < 2:
        return math.nan
    pooled = math.sqrt(((na - 1) * a.var(ddof=1) + (nb - 1) * b.var(ddof=1)) / (na + nb - 2))
    if pooled == 0:
        return math.inf if a.mean() != b.mean() else 0.0
    return float((a.mean() - b.mean()) / pooled)


def bootstrap_ci(a: np.ndarray, b: np.ndarray, reps: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile 95 % CI of Cohen's d, resampling each group's seeds with replacement."""
    rng = np.random.default_rng(seed)
    ds = []
    for _ in range(reps):
        d = cohens_d(rng.choice(a, len(a)), rng.choice(b, len(b)))
        if math.isfinite(d):
            ds.append(d)
    if not ds:
        return math.nan, math.nan
    return float(np.percentile(ds, 2.5)), float(np.percentile(ds, 97.5))


def utilities(run: dict[str, Any]) -> np.ndarray:
    """(preferences, test episodes) utilities w . score of a run's deployed policies."""
    prefs = np.asarray(run["front"]["preferences"], dtype=np.float64)
    scores = np.asarray(run["front"]["scores"], dtype=np.float64)  # (P, E, 6)
    return np.einsum("pj,pej->pe", prefs, scores)


def paired_vs_baseline(runs: list[dict[str, Any]], base: list[dict[str, Any]], alpha: float = ALPHA) -> dict[str, Any]:
    """Per preference: the algorithm's utility against the baseline's, paired by test seed.

    For each test seed the utility is averaged over the algorithm's training seeds
    (and the baseline's), and a two-sided paired t-test over the test seeds decides:
    a win (significantly higher), a loss (significantly lower) or a tie.
    """
    a = np.mean([utilities(r) for r in runs], axis=0)  # (P, E)
    b = np.mean([utilities(r) for r in base], axis=0)
    rows = []
    for p in range(a.shape[0]):
        d = a[p] - b[p]
        pval, verdict = paired_verdict(d, alpha)
        rows.append({"diff": float(d.mean()), "p": pval, "verdict": verdict, "utility": float(a[p].mean())})
    counts = {v: sum(r["verdict"] == v for r in rows) for v in ("win", "tie", "loss")}
    return {"per_preference": rows, **counts, "episodes": int(a.shape[1]), "runs": len(runs)}


def calibration(run: dict[str, Any], stored_n: int | None = None) -> dict[str, Any] | None:
    """Share of (deployed archive entry x objective) whose test mean lies inside the stored 95 % CI.

    Needs the run's stored estimates (APO-MORL's archive); None otherwise. `expected` is that share
    for a perfectly calibrated archive (training.assess.expected_inside: read off each stored CI
    and the test episodes' spread, so it holds for a control-variate estimate too), when it is
    known how many episodes each stored estimate came from: its own count, else the run's
    certification, else `stored_n`.
    """
    from training.assess import expected_inside

    stored = run.get("info", {}).get("stored_estimates")
    if not stored:
        return None
    stored_n = (run["info"].get("certification") or {}).get("estimate_episodes") or stored_n
    labels = run["front"]["labels"]
    scores = np.asarray(run["front"]["scores"], dtype=np.float64)
    seen: dict[str, int] = {}
    for i, lab in enumerate(labels):
        seen.setdefault(lab, i)
    inside = total = 0
    coverage: list[float | None] = []
    for lab, i in seen.items():
        est = stored.get(lab)
        if est is None:
            continue
        fresh = scores[i].mean(axis=0)
        lo = np.asarray(est["mean"]) - np.asarray(est["ci95"])
        hi = np.asarray(est["mean"]) + np.asarray(est["ci95"])
        inside += int(np.sum((fresh >= lo) & (fresh <= hi)))
        total += fresh.size
        n = est.get("episodes") or stored_n
        if n is not None and int(n) >= 2 and len(scores[i]) >= 2:
            coverage.append(expected_inside(np.asarray(est["ci95"]), int(n) - 1, scores[i]))
        else:
            coverage.append(None)
    known = [c for c in coverage if c is not None]
    expected = float(np.mean(known)) if known and len(known) == len(coverage) else None
    return {"inside": inside, "pairs": total, "share": inside / total if total else None, "expected": expected}


def summarise(results: list[dict[str, Any]], reference: str = REFERENCE) -> dict[str, Any]:
    """Per-algorithm HV statistics and the tests against the reference algorithm."""
    by_algo: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        by_algo.setdefault(r["algorithm"], []).append(r)
    # A run that reuses APO-MORL's archive (the utility rule) has that seed's certified estimates.
    certified = {
        r["seed"]: c["estimate_episodes"]
        for r in by_algo.get(reference, [])
        if (c := r.get("info", {}).get("certification")) and c.get("estimate_episodes")
    }
    rows: dict[str, dict[str, Any]] = {}
    for algo, runs in sorted(by_algo.items()):
        hv = np.array([r["metrics"]["hypervolume"] for r in runs])
        eum = np.array([r["metrics"]["eum"] for r in runs])
        conv90 = [r["convergence"]["to_90"]["episodes"] for r in runs if r["convergence"].get("available")]
        conv95 = [r["convergence"]["to_95"] for r in runs if r["convergence"].get("available")]
        per_obj = np.array([np.mean(r["front"]["points"], axis=0) for r in runs])
        rows[algo] = {
            "runs": len(runs),
            "seeds": sorted(r["seed"] for r in runs),
            "hv_mean": float(hv.mean()),
            "hv_std": float(hv.std(ddof=1)) if len(hv) > 1 else 0.0,
            "hv_min": float(hv.min()),
            "hv_max": float(hv.max()),
            "hv_cv": float(hv.std(ddof=1) / hv.mean()) if len(hv) > 1 and hv.mean() > 0 else 0.0,
            "hv": hv.tolist(),
            "eum_mean": float(eum.mean()),
            "cardinality_mean": float(np.mean([r["metrics"]["cardinality"] for r in runs])),
            "hv_max_rel_disagreement": float(max(r["metrics"]["hv_max_rel_disagreement"] for r in runs)),
            "ticks_used_mean": float(np.mean([r["ticks_used"] for r in runs])),
            # APO-MORL: the share of preference points served by snapshot 0, the untrained prior.
            "served_by_prior": float(np.mean([_prior_share(r) for r in runs])),
            "served_by_learned": float(np.mean([_learned_share(r) for r in runs])),
            "train_wall_s_mean": float(np.mean([r["train_wall_s"] for r in runs])),
            "episodes_to_90_mean": float(np.mean(conv90)) if conv90 else None,
            "ticks_to_95_mean": float(np.mean([c["ticks"] for c in conv95])) if conv95 else None,
            "wall_to_95_mean": float(np.mean([c["wall_s"] for c in conv95])) if conv95 else None,
            "episodes_to_95_mean": float(np.mean([c["episodes"] for c in conv95])) if conv95 else None,
            "objectives_mean": dict(zip(OBJECTIVES, per_obj.mean(axis=0).tolist(), strict=True)),
            "objectives_std": dict(
                zip(
                    OBJECTIVES, (per_obj.std(axis=0, ddof=1) if len(per_obj) > 1 else np.zeros(6)).tolist(), strict=True
                )
            ),
        }
    _preference_coverage(by_algo, rows)
    base_runs = by_algo.get(BASELINE)
    for algo, runs in by_algo.items():
        row = rows[algo]
        if all("scores" in r["front"] for r in runs):
            util = np.array([utilities(r).mean() for r in runs])
            row["utility_mean"] = float(util.mean())
            row["utility"] = util.tolist()
            row["collisions"] = int(sum(int(np.sum(r["front"].get("collisions", []))) for r in runs))
            row["evaluation_episodes"] = int(sum(np.size(r["front"].get("collisions", [])) for r in runs))
            if base_runs is not None and algo != BASELINE and all("scores" in r["front"] for r in base_runs):
                row["vs_scripted"] = paired_vs_baseline(runs, base_runs)
                hv_b = np.array([r["metrics"]["hypervolume"] for r in base_runs])
                hv_a = np.array(row["hv"])
                row["hv_vs_scripted_p"] = (
                    float(stats.mannwhitneyu(hv_a, hv_b, alternative="two-sided").pvalue)
                    if not (np.all(hv_a == hv_a[0]) and np.all(hv_b == hv_a[0]))
                    else 1.0
                )
        row["selection_ticks_mean"] = float(np.mean([r.get("selection_ticks", 0) for r in runs]))
        cal = [c for r in runs if (c := calibration(r, certified.get(r["seed"]))) is not None and c["pairs"]]
        if cal:
            pairs = sum(c["pairs"] for c in cal)
            known = all(c.get("expected") is not None for c in cal)
            row["calibration"] = {
                "inside": sum(c["inside"] for c in cal),
                "pairs": pairs,
                "share": sum(c["inside"] for c in cal) / pairs,
                "expected": sum(c["expected"] * c["pairs"] for c in cal) / pairs if known else None,
            }
    tests: dict[str, dict[str, Any]] = {}
    if reference in rows:
        ref = np.array(rows[reference]["hv"])
        others = [a for a in rows if a != reference]
        for algo in others:
            other = np.array(rows[algo]["hv"])
            if len(ref) >= 1 and len(other) >= 1 and not (np.all(ref == ref[0]) and np.all(other == ref[0])):
                p = float(stats.mannwhitneyu(ref, other, alternative="two-sided").pvalue)
            else:
                p = 1.0
            lo, hi = bootstrap_ci(ref, other)
            base = float(other.mean())
            tests[algo] = {
                "improvement_pct": 100.0 * (float(ref.mean()) - base) / base if base > 0 else math.inf,
                "mannwhitney_p": p,
                "mannwhitney_p_bonferroni": min(1.0, p * len(others)),
                "cohens_d": cohens_d(ref, other),
                "cohens_d_ci95": [lo, hi],
                "apo_morl_wins": bool(ref.mean() > other.mean()),
            }
    return {"algorithms": rows, "vs_reference": tests, "reference": reference}


def _prior_share(run: dict[str, Any]) -> float:
    labels = run["front"].get("labels", [])
    return float(np.mean([str(lab).endswith("-s0") for lab in labels])) if labels else 0.0


def _learned_share(run: dict[str, Any]) -> float:
    """Share of preference points served by a learned actor (an `rl-eN` snapshot), not a set point."""
    labels = run["front"].get("labels", [])
    return float(np.mean(["-rl-e" in str(lab) for lab in labels])) if labels else 0.0


def _preference_coverage(by_algo: dict[str, list[dict[str, Any]]], rows: dict[str, dict[str, Any]]) -> None:
    """Utility w.score at the preference point nearest equal weights (what SB3 trains on) and at the others.

    The regret at a point is the best utility any run of any algorithm reached there
    minus this algorithm's. Single-policy baselines show here how they do at
    preferences they were not trained for.
    """
    runs = [r for rs in by_algo.values() for r in rs]
    if not runs or any("preferences" not in r["front"] for r in runs):
        return
    prefs = np.array(runs[0]["front"]["preferences"])
    if any(not np.allclose(r["front"]["preferences"], prefs) for r in runs):
        return  # different protocols: no common preference points
    util = {id(r): np.sum(np.array(r["front"]["points"]) * prefs, axis=1) for r in runs}
    best = np.max(np.stack(list(util.values())), axis=0)
    eq = int(np.argmin(np.linalg.norm(prefs - 1.0 / prefs.shape[1], axis=1)))
    others = np.arange(len(prefs)) != eq
    for algo, rs in by_algo.items():
        u = np.stack([util[id(r)] for r in rs])
        rows[algo]["utility_equal"] = float(u[:, eq].mean())
        rows[algo]["utility_others"] = float(u[:, others].mean())
        rows[algo]["regret_equal"] = float((best[eq] - u[:, eq]).mean())
        rows[algo]["regret_others"] = float((best[others] - u[:, others]).mean())
    for row in rows.values():
        row["equal_preference"] = prefs[eq].tolist()


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a" if v is None else ("inf" if v > 0 else "-inf") if isinstance(v, float) and math.isinf(v) else "nan"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def write_tables(summary: dict[str, Any], out_dir: Path, header: dict[str, Any]) -> None:
    rows, tests = summary["algorithms"], summary["vs_reference"]
    order = sorted(rows, key=lambda a: -rows[a]["hv_mean"])
    md = [
        f"# Comparison: budget `{header['budget']}`, {header['n_seeds']} seeds",
        "",
        f"Command: `{header['command']}`  ",
        f"Tables built on: {header['machine']}  ",
        f"Runs trained on: {'; '.join(header.get('run_machines') or ['not recorded'])}  ",
        f"Code of the runs: {'; '.join(header.get('run_commits') or ['not recorded'])}  ",
        *(
            [
                "Deployed again without training, on the test seeds, with the cell of "
                f"(training/redeploy.py): {'; '.join(header['redeployed_on'])}  "
            ]
            if header.get("redeployed_on")
            else []
        ),
        f"Generated: {header['generated']}  ",
        f"Wall time of this command: {header['wall_s'] / 60:.1f} min",
        *_bars_section(summary),
        "",
        "## Hypervolume (normalised objective space, origin reference; higher is better)",
        "",
        "| algorithm | seeds | HV mean | std | min | max | CV | EUM | cardinality | vs APO-MORL: improvement % | "
        "Mann-Whitney p (Bonferroni) | Cohen's d [95 % CI] | APO-MORL better? |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in order:
        r = rows[a]
        t = tests.get(a)
        cmp = (
            ("(reference)", "", "", "")
            if t is None
            else (
                _fmt(t["improvement_pct"], 1),
                f"{_fmt(t['mannwhitney_p'], 3)} ({_fmt(t['mannwhitney_p_bonferroni'], 3)})",
                f"{_fmt(t['cohens_d'], 2)} [{_fmt(t['cohens_d_ci95'][0], 2)}, {_fmt(t['cohens_d_ci95'][1], 2)}]",
                "yes" if t["apo_morl_wins"] else "**no**",
            )
        )
        md.append(
            f"| {a} | {r['runs']} | {_fmt(r['hv_mean'])} | {_fmt(r['hv_std'])} | "
            f"{_fmt(r['hv_min'])} | {_fmt(r['hv_max'])} | "
            f"{_fmt(r['hv_cv'], 3)} | {_fmt(r['eum_mean'])} | {_fmt(r['cardinality_mean'], 1)} | "
            f"{cmp[0]} | {cmp[1]} | {cmp[2]} | {cmp[3]} |"
        )
    md += [
        "",
        "Improvement % is (HV_APO-MORL - HV_other) / HV_other. The three hypervolume computations "
        f"(moocore exact, pymoo, Monte Carlo) disagree by at most "
        f"{100 * max(r['hv_max_rel_disagreement'] for r in rows.values()):.3f} % over all runs.",
        *[
            f"{a} serves {100 * rows[a]['served_by_learned']:.0f} % of the preference points with a learned "
            f"actor, {100 * rows[a]['served_by_prior']:.0f} % with snapshot 0 (the untrained actor, the "
            "scripted prior) and the rest with constant set points from the first stage."
            for a in order
            if a.startswith("apo-morl")
        ],
        "",
        "## Per-objective scores (mean over preference points and seeds, ± std over seeds)",
        "",
        "| algorithm | " + " | ".join(OBJECTIVES) + " |",
        "|---|" + "---|" * len(OBJECTIVES),
    ]
    for a in order:
        r = rows[a]
        md.append(
            f"| {a} | "
            + " | ".join(f"{r['objectives_mean'][o]:.3f} ± {r['objectives_std'][o]:.3f}" for o in OBJECTIVES)
            + " |"
        )
    md += _versus_scripted_section(rows, order)
    if all("utility_equal" in rows[a] for a in order):
        eqw = ", ".join(f"{x:.2f}" for x in rows[order[0]]["equal_preference"])
        md += [
            "",
            "## At the preferences a policy was not trained for",
            "",
            f"Utility w.score at the evaluation preference nearest equal weights ({eqw}), the one the SB3 "
            "baselines are trained on, and over the other preference points; regret is the best utility any "
            "run reached at a point minus this algorithm's (lower is better).",
            "",
            "| algorithm | utility, near-equal w | utility, other w | regret, near-equal w | regret, other w |",
            "|---|---|---|---|---|",
        ]
        for a in order:
            r = rows[a]
            md.append(
                f"| {a} | {r['utility_equal']:.4f} | {r['utility_others']:.4f} | {r['regret_equal']:.4f} | "
                f"{r['regret_others']:.4f} |"
            )
    md += [
        "",
        "## Convergence and cost",
        "",
        "| algorithm | ticks used | train wall s | episodes to 90 % HV | episodes to 95 % HV | ticks to 95 % | "
        "wall s to 95 % |",
        "|---|---|---|---|---|---|---|",
    ]
    for a in order:
        r = rows[a]
        md.append(
            f"| {a} | {r['ticks_used_mean']:.0f} | {r['train_wall_s_mean']:.0f} | "
            f"{_fmt(r['episodes_to_90_mean'], 1)} | {_fmt(r['episodes_to_95_mean'], 1)} | "
            f"{_fmt(r['ticks_to_95_mean'], 0)} | {_fmt(r['wall_to_95_mean'], 0)} |"
        )
    (out_dir / "results.md").write_text("\n".join(md) + "\n")
    with (out_dir / "results.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "algorithm",
                "runs",
                "hv_mean",
                "hv_std",
                "hv_min",
                "hv_max",
                "hv_cv",
                "eum_mean",
                "cardinality_mean",
                "improvement_pct",
                "mannwhitney_p",
                "mannwhitney_p_bonferroni",
                "cohens_d",
                "cohens_d_lo",
                "cohens_d_hi",
                *[f"obj_{o}" for o in OBJECTIVES],
            ]
        )
        for a in order:
            r, t = rows[a], tests.get(a, {})
            w.writerow(
                [
                    a,
                    r["runs"],
                    r["hv_mean"],
                    r["hv_std"],
                    r["hv_min"],
                    r["hv_max"],
                    r["hv_cv"],
                    r["eum_mean"],
                    r["cardinality_mean"],
                    t.get("improvement_pct", ""),
                    t.get("mannwhitney_p", ""),
                    t.get("mannwhitney_p_bonferroni", ""),
                    t.get("cohens_d", ""),
                    *(t.get("cohens_d_ci95", ["", ""])),
                    *[r["objectives_mean"][o] for o in OBJECTIVES],
                ]
            )


def compare(
    algorithms: Sequence[str],
    seeds: Sequence[int],
    budget: str,
    out_dir: Path,
    workers: int = 2,
    ray_address: str | None = None,
    use_ray: bool = False,
    command: str = "",
    progress: bool = True,
    rescore_existing: bool = False,
    overrides: dict[str, Any] | None = None,
    run_missing: bool = True,
    redeploy_from: Path | None = None,
) -> dict[str, Any]:
    """Run the missing (algorithm, seed) pairs (unless `run_missing` is off), then write the tables
    and plots of every finished one: a comparison still under way gets interim tables.
    `redeploy_from`: deploy that comparison's runs again on this cell instead of training."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if rescore_existing:
        from tqdm import tqdm

        existing = [p for a in algorithms for s in seeds if (p := raw_path(out_dir, a, s)).exists()]
        for path in tqdm(existing, desc="rescore", unit="run", disable=not progress):
            rescore(path)
    if run_missing:
        run_all(algorithms, seeds, budget, out_dir, workers, ray_address, use_ray, progress, overrides, redeploy_from)
    results = [r for r in load_results(out_dir) if r["algorithm"] in algorithms and r["seed"] in seeds]
    if not results:
        raise NoResultsError(f"no finished runs of {', '.join(algorithms)} in {out_dir / 'raw'}: no tables to write")
    summary = summarise(results)
    header = {
        "budget": budget,
        "n_seeds": len(seeds),
        "command": command,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "generated": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "wall_s": time.perf_counter() - t0,
        "overrides": dict(overrides or {}),
        "run_machines": run_machines(results),
        "run_commits": run_commits(results),
        "redeployed_on": redeployed_on(results),
    }
    summary["header"] = header
    summary["bars"] = [b.to_dict() for b in judge(summary)]
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    write_tables(summary, out_dir, header)
    from training.plots import write_plots

    write_plots(results, out_dir)
    return summary


def _versus_scripted_section(rows: dict[str, dict[str, Any]], order: list[str]) -> list[str]:
    """Wins / ties / losses against the scripted controller per preference, utility, collisions, selection cost."""
    have = [a for a in order if "utility_mean" in rows[a]]
    if not have:
        return []
    md = [
        "",
        "## Against the scripted controller, per preference (paired by test seed)",
        "",
        "Utility w·score of the policy each algorithm deploys at each of the 15 preferences, averaged over its "
        "training seeds for each test seed; a two-sided paired t-test over the test seeds (α = 0.05) against the "
        "scripted controller gives a win, a tie or a loss. Collisions count every evaluation episode of every "
        "deployed policy. Selection ticks are what choosing the deployed policies cost, beside the training budget.",
        "",
        "| algorithm | runs | wins / ties / losses | mean utility | collisions / episodes | selection ticks | "
        "calibration (test mean inside stored 95 % CI; share expected if perfectly calibrated) |",
        "|---|---|---|---|---|---|---|",
    ]
    for a in sorted(have, key=lambda a: -rows[a]["utility_mean"]):
        r = rows[a]
        v = r.get("vs_scripted")
        wtl = f"{v['win']} / {v['tie']} / {v['loss']}" if v else "(baseline)"
        cal = r.get("calibration")
        cal_s = f"{cal['inside']}/{cal['pairs']} ({100 * cal['share']:.0f} %)" if cal else "-"
        if cal and cal.get("expected") is not None:
            cal_s += f"; expected {100 * cal['expected']:.0f} %"
        md.append(
            f"| {a} | {r['runs']} | {wtl} | {r['utility_mean']:.4f} | {r['collisions']} / "
            f"{r['evaluation_episodes']} | {r['selection_ticks_mean']:.0f} | {cal_s} |"
        )
    detail = [a for a in have if rows[a].get("vs_scripted")]
    if detail:
        md += [
            "",
            "Per preference (0-5: one objective first, 6: equal weights, 7-14: random), the utility difference "
            "to the scripted controller and its p-value:",
            "",
            "| preference | " + " | ".join(detail) + " |",
            "|---|" + "---|" * len(detail),
        ]
        n = len(rows[detail[0]]["vs_scripted"]["per_preference"])
        for p in range(n):
            cells = []
            for a in detail:
                q = rows[a]["vs_scripted"]["per_preference"][p]
                mark = {"win": " **win**", "loss": " **loss**", "tie": ""}[q["verdict"]]
                cells.append(f"{q['diff']:+.4f} ({q['p']:.3f}){mark}")
            md.append(f"| {p} | " + " | ".join(cells) + " |")
    return md


def _bars_section(summary: dict[str, Any]) -> list[str]:
    """Issue 11's bars, met or missed, when an APO-MORL rule is in the comparison (training.bars)."""
    bars = judge(summary)
    if not any(b.rule in RULES for b in bars):
        return []
    missed, unjudged = sum(b.met is False for b in bars), sum(b.met is None for b in bars)
    return [
        "",
        "## The bars",
        "",
        f"What issue 11 asks of APO-MORL, judged from the tables below: of {len(bars)} bars, {missed} missed "
        f"and {unjudged} not judged (a rival or a record missing).",
        "",
        *markdown(bars),
    ]
