"""Export a training run's Pareto archive as ONNX policies plus a manifest.

Each distinct actor snapshot becomes one ONNX file (opset 18): input `obs`
(batch x observation), output `action` (batch x 5), with the observation
normalisation and the tanh bound inside the graph; a constant set point is
written as the constant it computes (a few kB, not the 0.6 MB MLP that
multiplies its output by zero). Entries that share a
snapshot share the file and differ only in their conditioning weights, which
the service writes into the observation. Export checks torch/ONNX Runtime
parity on 1,000 random observations per file.
"""

from __future__ import annotations

import json
import subprocess
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch
from numpy.typing import NDArray

from policy_store.manifest import (
    SCHEMA_VERSION,
    ActionLayoutSpec,
    Entry,
    Layouts,
    LayoutSpec,
    Manifest,
    ObjectiveEstimate,
    sha256_file,
    write_manifest,
)
from sim_client import layout
from training.interface import run_constants
from training.nets import Actor, ConstantActor

PARITY_TOLERANCE = 1e-5
PARITY_SAMPLES = 1000


def manifest_layouts() -> Layouts:
    """The cell's layouts in the manifest schema."""
    d = layout.layouts_dict()
    return Layouts(
        observation=LayoutSpec(**{k: d["observation"][k] for k in ("names", "units", "low", "high")}),
        action=ActionLayoutSpec(
            **{k: d["action"][k] for k in ("names", "units", "low", "high", "physical_low", "physical_high")}
        ),
        objectives=list(d["objectives"]),
    )


def source_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=Path(__file__).parent
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


#: How far a constant actor's tanh(prior) may sit from its exact set point: the prior holds
#: arctanh of the action clipped to +-0.999 (Actor.make_constant), so a bound is 0.001 off.
SETPOINT_TOLERANCE = 2e-3


def _action(setpoint: NDArray[np.floating]) -> NDArray[np.float32]:
    """A set point as the float32 action in [-1, 1] that the graph returns."""
    return np.clip(np.asarray(setpoint, dtype=np.float32), -1.0, 1.0)


def export_actor(actor: Actor, path: Path, setpoint: NDArray[np.floating] | None = None) -> None:
    """Write one actor as an ONNX graph with a dynamic batch dimension.

    A constant actor (a set point) is written as the constant it computes, or as
    `setpoint`, the exact action the race and the certification ran (run.json's
    `constants`): the actor's prior stops 0.001 short of a bound, and that difference
    is enough to change an episode.
    """
    actor = actor.eval()
    module: torch.nn.Module = ConstantActor(actor).eval() if actor.is_constant() else actor
    if setpoint is not None:
        if not isinstance(module, ConstantActor):
            raise ValueError(f"{path.name}: a set point was given for an actor that depends on its observation")
        exact = torch.as_tensor(_action(setpoint))
        off = float(torch.max(torch.abs(exact - module.constant))) if exact.shape == module.constant.shape else np.inf
        if off > SETPOINT_TOLERANCE:
            raise ValueError(f"{path.name}: run.json's set point is {off:.3g} from the snapshot's constant")
        module.constant.copy_(exact)
    example = torch.zeros(1, layout.OBSERVATION.size)
    batch = torch.export.Dim("batch", min=1, max=4096)
    torch.onnx.export(
        module,
        (example,),
        str(path),
        input_names=["obs"],
        output_names=["action"],
        dynamic_shapes={"obs": {0: batch}},
        opset_version=18,
        dynamo=True,
        external_data=False,
        verbose=False,
    )


def random_observations(n: int, seed: int = 0) -> NDArray[np.float32]:
    rng = np.random.default_rng(seed)
    low, high = layout.OBSERVATION.low, layout.OBSERVATION.high
    return rng.uniform(low, high, size=(n, len(low))).astype(np.float32)


def parity(actor: Actor, path: Path, n: int = PARITY_SAMPLES, setpoint: NDArray[np.floating] | None = None) -> float:
    """Largest |torch - ONNX Runtime| over n random observations (against `setpoint` if given)."""
    obs = random_observations(n)
    with torch.no_grad():
        ref = actor.eval()(torch.as_tensor(obs)).numpy()
    if setpoint is not None:
        ref = np.broadcast_to(_action(setpoint), ref.shape)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    out = np.asarray(sess.run(["action"], {"obs": obs})[0])
    return float(np.max(np.abs(out - ref)))


def export_run(run_dir: Path, out_dir: Path, hidden: tuple[int, ...] | None = None) -> Manifest:
    """Export `run_dir` (run.json + snapshots.pt) into the archive directory `out_dir`."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    summary: dict[str, Any] = json.loads((run_dir / "run.json").read_text())
    snapshots: dict[int, dict[str, torch.Tensor]] = torch.load(run_dir / "snapshots.pt", weights_only=True)
    rows = summary["archive"]
    if not rows:
        raise ValueError(f"{run_dir} has an empty Pareto archive: nothing to export")
    hidden = hidden or tuple(summary["config"]["actor_hidden"])
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob("policy_*.onnx"):
        stale.unlink()
    # The exact set points the race and the certification ran; older runs lack them.
    setpoints = run_constants(summary)
    files: dict[int, tuple[str, str, float]] = {}
    for sid in sorted({int(r["snapshot"]) for r in rows}):
        actor = Actor(hidden)
        actor.load_state_dict(snapshots[sid])
        name = f"policy_{sid:05d}.onnx"
        setpoint = setpoints.get(sid) if actor.is_constant() else None
        export_actor(actor, out_dir / name, setpoint)
        err = parity(actor, out_dir / name, setpoint=setpoint)
        if err > PARITY_TOLERANCE:
            raise RuntimeError(f"torch/ONNX parity {err:.2e} exceeds {PARITY_TOLERANCE:.0e} for {name}")
        files[sid] = (name, sha256_file(out_dir / name), err)
    # One entry per archive grid preference, in grid order: g00-g05 put one objective
    # first, g06 is equal weights, the rest spread over the simplex.
    entries = []
    for i, r in enumerate(rows):
        name, digest, _ = files[int(r["snapshot"])]
        w = np.asarray(r["weights"], dtype=np.float64)
        w = w / w.sum()
        entries.append(
            Entry(
                id=f"g{int(r.get('grid', i)):02d}-s{int(r['snapshot'])}",
                file=name,
                sha256=digest,
                weights=w.tolist(),
                objectives=ObjectiveEstimate(mean=list(r["mean"]), ci95=list(r["ci95"])),
                kpis={k: (None if v is None else float(v)) for k, v in r["kpis"].items()},
                episodes=int(r["episodes"]),
            )
        )
    manifest = Manifest(
        schema_version=SCHEMA_VERSION,
        created_at=datetime.now(UTC),
        source_commit=source_commit(),
        env_config_hash=summary["cell_config_hash"],
        algorithm=summary.get("algorithm", "apo-morl"),
        layouts=manifest_layouts(),
        entries=entries,
        training={
            "config": summary["config"],
            "episodes": summary["episodes"],
            "ticks": summary["ticks"],
            "wall_s": summary["wall_s"],
            "final_archive_hv": summary.get("final_archive_hv"),
            "selection_ticks": summary.get("selection_ticks"),
            "selection_seeds": (summary.get("archive_race") or rows)[0].get("seeds"),
            "certification": _certification_brief(summary.get("certification")),
            "entry_kinds": {f"g{int(r.get('grid', i)):02d}": r.get("label", "") for i, r in enumerate(rows)},
            "parity_max_abs_error": max(e for _, _, e in files.values()),
            "run_dir": str(run_dir),
        },
    )
    write_manifest(manifest, out_dir / "manifest.json")
    return manifest


def _certification_brief(report: dict[str, Any] | None) -> dict[str, Any] | None:
    """The manifest's record of the certification (training.certify): seeds, what it removed, the fallback."""
    if report is None:
        return None
    return {
        "seeds": report["seeds"],
        "estimate_seeds": report["estimate_seeds"],
        "removed": report["removed"],
        "fallback_grids": report["fallback_grids"],
        "left_out": report["left_out"],
    }
