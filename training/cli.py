"""`apo-morl train | certify | export | compare | assess`. Heavy imports (torch, SB3, pymoo) happen inside."""

from __future__ import annotations

import json
import logging
import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from training.seeds import CALIBRATION_SEEDS, CERTIFICATION_ESTIMATE

console = Console()
if not console.is_terminal:
    console = Console(width=160)

ALGO_NAMES = (
    "apo-morl",
    "apo-morl-utility",
    "scripted",
    "ppo",
    "ddpg",
    "sac",
    "nsga2",
    "spea2",
    "moead",
    "capql",
    "gpi-ls",
)


def _need_train_extra() -> None:
    try:
        import torch  # noqa: F401
    except ImportError as exc:
        console.print(
            "[red]the trainer needs the 'train' extra: pip install torch==2.13.0 && pip install -e '.[train]'"
        )
        raise typer.Exit(2) from exc


def train(
    algo: Annotated[str, typer.Option(help=f"Algorithm: {', '.join(ALGO_NAMES)}.")] = "apo-morl",
    seed: Annotated[int, typer.Option(help="Seed of everything random in the run.")] = 0,
    out: Annotated[Path, typer.Option(help="Run directory (checkpoints, logs, results).")] = Path("runs/apo-morl"),
    episodes: Annotated[int | None, typer.Option(min=1, help="APO-MORL: training episodes (default 200).")] = None,
    budget: Annotated[
        str | None,
        typer.Option(
            help="Tick budget: smoke, small or full (default for baselines: "
            "small; APO-MORL trains by episodes unless given)."
        ),
    ] = None,
    evaluate: Annotated[bool, typer.Option(help="Run the shared evaluation protocol afterwards.")] = True,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    workers: Annotated[
        int, typer.Option(min=1, help="APO-MORL: processes for the archive's selection episodes (same results).")
    ] = 2,
) -> None:
    """Train one algorithm; APO-MORL resumes from RUN_DIR/checkpoint.pt when it exists."""
    _need_train_extra()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from training.algorithms import ALGORITHMS, TrainRequest
    from training.evaluate import evaluate_front, front_metrics
    from training.runs import MC_SAMPLES, PROTOCOLS, budget_ticks, cell_config_for

    if algo not in ALGORITHMS:
        raise typer.BadParameter(
            f"unknown algorithm {algo!r}; choose one of {', '.join(ALGO_NAMES)}", param_hint="--algo"
        )
    out.mkdir(parents=True, exist_ok=True)
    cell = cell_config_for(budget or "small")
    if algo == "apo-morl" and budget is None:
        req = TrainRequest(algo, seed, 0, out, progress, cell, episodes=episodes or 200, workers=workers)
    else:
        req = TrainRequest(algo, seed, budget_ticks(budget or "small"), out, progress, cell, workers=workers)
    trained = ALGORITHMS[algo](req)
    console.print(
        f"{algo} seed {seed}: trained on {trained.ticks} ticks in {trained.wall_s / 60:.1f} min; "
        f"{trained.n_policies} deployable policies"
    )
    cert = trained.info.get("certification")
    if cert:
        removed = ", ".join(f"snapshot {m['snapshot']} ({m['collisions']} collisions)" for m in cert["removed"])
        console.print(
            f"certification on {len(cert['seeds'])} held-out seeds: removed {removed or 'none'}; "
            f"{len(cert['fallback_grids'])} grid points on the scripted set point, {len(cert['left_out'])} left out"
        )
    if not evaluate:
        return
    protocol = PROTOCOLS[budget or "small"]
    front = evaluate_front(trained.deploy, protocol, cell)
    metrics = front_metrics(front, MC_SAMPLES)
    result = {
        "algorithm": algo,
        "seed": seed,
        "ticks": trained.ticks,
        "wall_s": trained.wall_s,
        "metrics": metrics,
        "points": front.points.tolist(),
        "preferences": front.preferences.tolist(),
    }
    (out / "evaluation.json").write_text(json.dumps(result, indent=2))
    console.print(
        f"held-out evaluation ({protocol.n_preferences} preferences x {protocol.episodes} episodes): "
        f"HV {metrics['hypervolume']:.4f} (pymoo {metrics['hypervolume_pymoo']:.4f}, Monte Carlo "
        f"{metrics['hypervolume_mc']:.4f}), EUM {metrics['eum']:.4f}, cardinality {metrics['cardinality']}"
    )


def certify(
    run_dir: Annotated[Path, typer.Argument(help="A finished APO-MORL run directory (run.json, snapshots.pt).")],
    episodes: Annotated[
        int, typer.Option(min=2, max=30, help="Held-out episodes (20010 ..) screening each policy for collisions.")
    ] = 30,
    estimate: Annotated[
        int, typer.Option(min=2, help="Of those, the episodes behind each stored estimate.")
    ] = CERTIFICATION_ESTIMATE,
    reference: Annotated[
        int,
        typer.Option(
            min=0,
            max=200,
            help="Episodes of the scripted set point on the reference block (75000 ..) for the control "
            "variate; 0 stores plain means.",
        ),
    ] = 200,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = 2,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Certify a run's archive on held-out seeds: unbiased estimates, colliding policies replaced.

    Rewrites RUN_DIR/run.json's archive (the race's rows stay as `archive_race`); export afterwards.
    """
    _need_train_extra()
    from tqdm import tqdm

    from training.certify import certify_run, format_report
    from training.seeds import CERTIFICATION_SEEDS, REFERENCE_SEEDS

    if not (run_dir / "run.json").exists() or not (run_dir / "snapshots.pt").exists():
        raise typer.BadParameter(f"{run_dir} has no run.json and snapshots.pt: train it first", param_hint="RUN_DIR")
    if estimate > episodes:
        raise typer.BadParameter(f"--estimate {estimate} exceeds --episodes {episodes}", param_hint="--estimate")
    if reference == 1:
        raise typer.BadParameter("the control variate needs 0 (off) or at least 2 episodes", param_hint="--reference")
    bar = tqdm(desc="certify", unit="episode", disable=not progress, dynamic_ncols=True)

    def tick(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        report = certify_run(
            run_dir, workers, CERTIFICATION_SEEDS[:episodes], estimate, tick, REFERENCE_SEEDS[:reference]
        )
    finally:
        bar.close()
    console.print(format_report(report))
    console.print(f"rewrote {run_dir}/run.json (the race's rows kept as archive_race); export it next")


def export(
    run_dir: Annotated[Path, typer.Argument(help="An APO-MORL run directory (run.json, snapshots.pt).")],
    out: Annotated[Path, typer.Option(help="Archive directory to write (manifest.json + ONNX files).")],
) -> None:
    """Export a run's Pareto archive as ONNX policies with a manifest."""
    _need_train_extra()
    from training.export import export_run

    if not (run_dir / "run.json").exists():
        raise typer.BadParameter(
            f"{run_dir} has no run.json: train it first with `apo-morl train`", param_hint="RUN_DIR"
        )
    manifest = export_run(run_dir, out)
    files = {e.file for e in manifest.entries}
    size = sum((out / f).stat().st_size for f in files) / 1e6
    console.print(
        f"wrote {out}/manifest.json: {len(manifest.entries)} entries in {len(files)} ONNX files "
        f"({size:.1f} MB); torch/ORT parity {manifest.training['parity_max_abs_error']:.1e}"
    )


def parse_overrides(items: list[str]) -> dict[str, str]:
    """KEY=VALUE pairs, checked against the APO-MORL config's fields."""
    from dataclasses import fields

    from training.config import ApoMorlConfig

    known = {f.name for f in fields(ApoMorlConfig)}
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key.strip() not in known:
            raise typer.BadParameter(
                f"{item!r}: expected KEY=VALUE with KEY one of the fields in training/config.py",
                param_hint="--apo-set",
            )
        out[key.strip()] = value.strip()
    return out


def compare(
    algos: Annotated[str, typer.Option(help="Comma-separated algorithms, or 'all'.")] = "all",
    seeds: Annotated[int, typer.Option(min=1, help="Seeds 0 .. K-1 for every algorithm.")] = 5,
    budget: Annotated[str, typer.Option(help="smoke, small or full.")] = "small",
    out: Annotated[Path, typer.Option(help="Results directory.")] = Path("results"),
    workers: Annotated[int, typer.Option(min=1, help="Local worker processes.")] = 2,
    ray_address: Annotated[str | None, typer.Option(help="Run on this Ray cluster (e.g. ray://head:10001).")] = None,
    ray: Annotated[bool, typer.Option("--ray", help="Run on a local Ray instance.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    rescore: Annotated[
        bool,
        typer.Option(help="First recompute the metrics of finished runs from their stored fronts (no retraining)."),
    ] = False,
    apo_set: Annotated[
        list[str] | None,
        typer.Option(help="KEY=VALUE: set an APO-MORL config field for this comparison (training/config.py)."),
    ] = None,
    run: Annotated[
        bool,
        typer.Option(
            help="Run the missing (algorithm, seed) pairs; --no-run writes the tables of the finished ones only."
        ),
    ] = True,
    redeploy_from: Annotated[
        Path | None,
        typer.Option(
            help="Do not train: deploy this earlier comparison's runs (its --out) again on this checkout's cell, "
            "with the same test seeds, and write the tables of that (training/redeploy.py)."
        ),
    ] = None,
) -> None:
    """Every algorithm x seed on one budget: raw JSON, Markdown/CSV tables and PNG plots."""
    _need_train_extra()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from training.algorithms import ALGORITHMS
    from training.compare import NoResultsError
    from training.compare import compare as run_compare

    names = list(ALGO_NAMES) if algos == "all" else [a.strip() for a in algos.split(",") if a.strip()]
    unknown = [a for a in names if a not in ALGORITHMS]
    if unknown:
        raise typer.BadParameter(
            f"unknown algorithms {unknown}; choose from {', '.join(ALGO_NAMES)}", param_hint="--algos"
        )
    overrides = parse_overrides(apo_set or [])
    if redeploy_from is not None:
        from training.redeploy import REDEPLOYABLE

        if not (redeploy_from / "raw").is_dir():
            raise typer.BadParameter(
                f"{redeploy_from} has no raw/: give an earlier compare's --out", param_hint="--redeploy-from"
            )
        if redeploy_from.resolve() == out.resolve():
            raise typer.BadParameter(
                "give another --out: redeploying writes new raw files", param_hint="--redeploy-from"
            )
        if overrides:
            raise typer.BadParameter("--apo-set changes training; redeploying trains nothing", param_hint="--apo-set")
        if cannot := [a for a in names if a not in REDEPLOYABLE]:
            raise typer.BadParameter(
                f"{', '.join(cannot)} cannot be deployed again without training; choose from {', '.join(REDEPLOYABLE)}",
                param_hint="--algos",
            )
    command = "apo-morl " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        summary = run_compare(
            names,
            list(range(seeds)),
            budget,
            out,
            workers,
            ray_address,
            ray,
            command,
            progress,
            rescore,
            overrides,
            run,
            redeploy_from,
        )
    except NoResultsError as exc:
        console.print(f"[red]{exc}")
        raise typer.Exit(1) from exc
    for algo, row in sorted(summary["algorithms"].items(), key=lambda kv: -kv[1]["hv_mean"]):
        console.print(f"{algo:10s} HV {row['hv_mean']:.4f} ± {row['hv_std']:.4f}  EUM {row['eum_mean']:.4f}")
    console.print(f"tables and plots in {out}/ (results.md, results.csv, *.png)")


def assess(
    archive: Annotated[Path, typer.Argument(help="An exported archive directory (manifest.json + ONNX files).")],
    seeds: Annotated[
        int,
        typer.Option(
            min=2,
            max=100,
            help=f"Fresh seeds ({CALIBRATION_SEEDS[0]} ..) per entry. At 100 a calibrated 30-episode CI "
            "covers the fresh mean about 92 % of the time; at 30 only about 84 %.",
        ),
    ] = 100,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = 2,
    out: Annotated[Path | None, typer.Option(help="Write the full result as JSON here.")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """An archive on fresh seeds as deployed: calibration, variance split, ceilings, collisions."""
    from tqdm import tqdm

    from training.assess import assess as run_assess
    from training.assess import format_report, write

    if not (archive / "manifest.json").exists():
        raise typer.BadParameter(f"{archive} has no manifest.json: export a run first", param_hint="ARCHIVE")
    bar = tqdm(desc="assess", unit="policy", disable=not progress)

    def tick(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    result = run_assess(archive, CALIBRATION_SEEDS[:seeds], workers, tick)
    bar.close()
    console.print(format_report(result))
    if out is not None:
        write(result, out)
        console.print(f"wrote {out}")
    if any(result["collisions"].values()):
        raise typer.Exit(1)
