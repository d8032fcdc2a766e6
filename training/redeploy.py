"""A finished comparison's trained policies deployed again, on this checkout's cell, without training.

A fix to the cell made after a comparison started (docs/training.md) leaves what the runs
learned as it is, but can change how the policies they deploy fare. For each (algorithm,
seed) this rebuilds the run's deployment rule from what the run stored (APO-MORL's run.json
and snapshots, an evolutionary front's npz, the scripted controller), checks that it holds as
many policies as the source raw file says and deploys at every preference the one it names,
evaluates it with that file's protocol and seeds on this checkout's cell, and writes a raw
file of the same format: the training's record (machine, commit, cost) stays the source's,
and `redeployed` says where, on what code and machine, it was measured again.
`apo-morl compare --redeploy-from SOURCE --out DIR` does this for the missing pairs and then
builds the tables, so both cells' tables come from one code path.

A comparison's run directories hold checkpoints of 60 MB a run; what redeploying needs is
a few hundred kB. `python -m training.redeploy keep SOURCE DEST` copies the raw files and
just that (run.json and the learned snapshots of each APO-MORL run, each evolutionary
front) into DEST/raw and DEST/kept, so that DEST, committed, can be deployed again by anyone.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from policy_store.machine import machine_info
from training.evaluate import Deployment, EvalProtocol, evaluate_front, front_metrics
from training.provenance import code_commit
from training.runs import MC_SAMPLES, cell_config_for, front_record, json_default

#: What each algorithm keeps of a finished run that its deployment rule can be rebuilt from.
REDEPLOYABLE = ("scripted", "apo-morl", "apo-morl-utility", "nsga2", "spea2", "moead")
#: Where `keep` puts the deployment inputs (not runs/: that name is ignored by git, checkpoints and all).
KEPT = "kept"


class RedeployError(RuntimeError):
    """The source cannot be deployed again as it was: a missing run, or another policy than it names."""


def deploy_rule(algorithm: str, runs_dir: Path, seed: int) -> Callable[[NDArray[np.float64]], Deployment]:
    """The deployment rule of `algorithm`'s finished run for `seed` under `runs_dir` (SOURCE/runs)."""
    if algorithm == "scripted":
        from training.baselines.scripted import deploy_rule as scripted_rule

        return scripted_rule()
    if algorithm in ("apo-morl", "apo-morl-utility"):
        from training.baselines.apo import deploy_from_run

        rule = "utility" if algorithm == "apo-morl-utility" else "nearest"
        return deploy_from_run(runs_dir / "apo-morl" / f"seed{seed}", rule)[0]  # the utility rule reuses that run
    if algorithm in ("nsga2", "spea2", "moead"):
        from training.baselines.evolutionary import deploy_from_front

        return deploy_from_front(runs_dir / algorithm / f"seed{seed}", algorithm)
    raise RedeployError(
        f"{algorithm} cannot be deployed again without training: only {', '.join(REDEPLOYABLE)} store "
        "what their deployment rule is rebuilt from"
    )


def run_dirs(source: Path) -> Path:
    """SOURCE/runs (a comparison's own run directories), or else SOURCE/kept (`keep`'s copy)."""
    return source / "runs" if (source / "runs").is_dir() else source / KEPT


def deploy_count(algorithm: str, runs_dir: Path, seed: int) -> int | None:
    """How many policies the run directory can deploy (None for the scripted controller's one)."""
    if algorithm in ("apo-morl", "apo-morl-utility"):
        run = json.loads((runs_dir / "apo-morl" / f"seed{seed}" / "run.json").read_text())
        return len(run["archive"])
    if algorithm in ("nsga2", "spea2", "moead"):
        from training.baselines.evolutionary import front_path

        with np.load(front_path(runs_dir / algorithm / f"seed{seed}", algorithm)) as front:
            return len(front["selected"])
    return None


def redeploy_one(algorithm: str, seed: int, source: Path, out_dir: Path, budget: str | None = None) -> dict[str, Any]:
    """SOURCE's (algorithm, seed) evaluated again on this cell; written to OUT/raw/ like a run's raw file."""
    src_path = source / "raw" / f"{algorithm}_seed{seed}.json"
    if not src_path.exists():
        raise RedeployError(f"{src_path} is missing: {algorithm} seed {seed} has not finished in {source}")
    src: dict[str, Any] = json.loads(src_path.read_text())
    if budget is not None and str(src["budget"]) != budget:
        wanted = src["budget"]
        raise RedeployError(f"{src_path} ran on the {wanted} budget, not {budget}: give --budget {wanted}")
    try:
        deploy = deploy_rule(algorithm, run_dirs(source), seed)
    except FileNotFoundError as exc:
        where = "SOURCE/runs, or SOURCE/kept after `python -m training.redeploy keep`"
        raise RedeployError(f"{algorithm} seed {seed}: {exc} (run directories are read from {where})") from exc
    proto = EvalProtocol(n_preferences=src["protocol"]["n_preferences"], episodes=src["protocol"]["episodes"])
    if list(proto.episode_seeds()) != src["protocol"]["seeds"]:
        raise RedeployError(
            f"{src_path} was evaluated on seeds {src['protocol']['seeds']}, not this checkout's "
            f"{list(proto.episode_seeds())}: the two would not be paired"
        )
    prefs = proto.preferences()
    if not np.allclose(prefs, np.asarray(src["front"]["preferences"]), atol=1e-12):
        raise RedeployError(f"{src_path} was evaluated at other preferences than this checkout's")
    labels = [deploy(w).label for w in prefs]
    pairs = enumerate(zip(labels, src["front"]["labels"], strict=True))
    differ = [(i, new, old) for i, (new, old) in pairs if new != old]
    if differ:
        i, new, old = differ[0]
        raise RedeployError(
            f"{algorithm} seed {seed}: the rebuilt rule deploys {new} at preference {i}, the source {old} "
            f"({len(differ)} of {len(labels)} differ): its run directory is not the run behind {src_path}"
        )
    if deploy_count(algorithm, run_dirs(source), seed) not in (None, src["n_policies"]):
        raise RedeployError(
            f"{algorithm} seed {seed}: its run directory holds another number of policies than the "
            f"{src['n_policies']} of {src_path}: it is not the run behind that file"
        )
    cell_config = cell_config_for(src["budget"])
    t0 = time.perf_counter()
    front = evaluate_front(deploy, proto, cell_config)
    result = {
        **src,
        "eval_wall_s": time.perf_counter() - t0,
        "metrics": front_metrics(front, MC_SAMPLES),
        "front": front_record(front),
        # machine, code_commit, train_wall_s, info and hv_curve stay the source's: the training's.
        "cell_config_hash": cell_config.config_hash(),
        "redeployed": {
            "source": str(src_path),
            "code_commit": code_commit(),
            "machine": machine_info(),
            "source_cell_config_hash": src.get("cell_config_hash"),
            "source_collisions": int(np.sum(src["front"]["collisions"])),
            "source_hypervolume": src["metrics"]["hypervolume"],
        },
    }
    raw = out_dir / "raw" / f"{algorithm}_seed{seed}.json"
    raw.parent.mkdir(parents=True, exist_ok=True)
    raw.write_text(json.dumps(result, indent=2, default=json_default))
    return result


def keep(source: Path, dest: Path) -> list[Path]:
    """Copy SOURCE's raw files and what redeploying them needs into DEST; returns the files written."""
    import torch

    from training.baselines.evolutionary import front_path
    from training.interface import run_constants

    written: list[Path] = []

    def copy(src: Path, to: Path) -> None:
        to.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, to)
        written.append(to)

    for raw in sorted((source / "raw").glob("*.json")):
        r = json.loads(raw.read_text())
        algorithm, seed = r["algorithm"], int(r["seed"])
        if algorithm not in REDEPLOYABLE:
            continue
        copy(raw, dest / "raw" / raw.name)
        run_dir, kept = source / "runs" / algorithm / f"seed{seed}", dest / KEPT / algorithm / f"seed{seed}"
        if algorithm == "apo-morl":
            run = json.loads((run_dir / "run.json").read_text())
            copy(run_dir / "run.json", kept / "run.json")
            # Set points deploy from run.json's exact constants; only learned actors need weights.
            learned = {int(e["snapshot"]) for e in run["archive"]} - set(run_constants(run))
            snapshots = torch.load(run_dir / "snapshots.pt", weights_only=True)
            kept.mkdir(parents=True, exist_ok=True)
            torch.save({k: v for k, v in snapshots.items() if int(k) in learned}, kept / "snapshots.pt")
            written.append(kept / "snapshots.pt")
        elif algorithm in ("nsga2", "spea2", "moead"):
            copy(front_path(run_dir, algorithm), front_path(kept, algorithm))
    return written


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Keep what deploying a comparison's runs again needs (training.redeploy).")
    sub = ap.add_subparsers(dest="command", required=True)
    k = sub.add_parser("keep", help="copy SOURCE's raw files and the deployment inputs of its runs into DEST")
    k.add_argument("source", type=Path, help="a compare --out directory with raw/ and runs/")
    k.add_argument("dest", type=Path, help="where to put them (e.g. docs/results/compare_small)")
    args = ap.parse_args(argv)
    files = keep(args.source, args.dest)
    size = sum(f.stat().st_size for f in files)
    print(f"kept {len(files)} files, {size / 1e6:.1f} MB, in {args.dest}")


if __name__ == "__main__":
    main()
