"""Synthetic archives: random-weight ONNX MLPs and a valid manifest, without torch.

For tests and the benchmark (and the service's tests): the graphs have the
shape and the cost of a real exported policy, but their actions mean nothing.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

import numpy as np
import onnx
from numpy.typing import NDArray
from onnx import TensorProto, helper, numpy_helper

from policy_store.index import LayoutsLike, coerce_layouts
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
from policy_store.weights import N_OBJECTIVES

OBJECTIVES: Final = ("throughput", "cycle_time", "energy", "precision", "wear", "safety")
OPSET: Final = 17
IR_VERSION: Final = 8  # the IR of opset 17; any ONNX Runtime >= 1.14 reads it
INPUT_NAME: Final = "obs"
OUTPUT_NAME: Final = "action"


def synthetic_layouts(n_obs: int = 49, n_action: int = 10) -> Layouts:
    """Generic layouts: `x.i` in [-1, 1], then `weights.0..5` in [0, 1]; actions `a.i` in [-1, 1].

    49 observations and 10 actions match the size of the sorting cell's layouts.
    """
    if n_obs < N_OBJECTIVES + 1 or n_action < 1:
        raise ValueError(f"need n_obs > {N_OBJECTIVES} and n_action >= 1, got {n_obs}, {n_action}")
    n_x = n_obs - N_OBJECTIVES
    obs = LayoutSpec(
        names=[f"x.{i}" for i in range(n_x)] + [f"weights.{j}" for j in range(N_OBJECTIVES)],
        units=["1"] * n_obs,
        low=[-1.0] * n_x + [0.0] * N_OBJECTIVES,
        high=[1.0] * n_obs,
    )
    act = ActionLayoutSpec(
        names=[f"a.{i}" for i in range(n_action)],
        units=["1"] * n_action,
        low=[-1.0] * n_action,
        high=[1.0] * n_action,
        physical_low=[0.0] * n_action,
        physical_high=[1.0] * n_action,
    )
    return Layouts(observation=obs, action=act, objectives=list(OBJECTIVES))


def mlp_model(
    n_obs: int,
    n_action: int,
    hidden: Sequence[int] = (256, 256, 256),
    rng: np.random.Generator | None = None,
    *,
    nan_output: bool = False,
    output_scale: float = 1.0,
    batch: str | int = "batch",
) -> onnx.ModelProto:
    """Gemm+ReLU hidden layers, Gemm+Tanh output, times `output_scale` when it is not 1.

    `nan_output` puts a NaN in the last bias (every action becomes NaN);
    `output_scale` > 1 produces out-of-bounds actions. Both exist to test refusals.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    sizes = [n_obs, *hidden, n_action]
    inits: list[TensorProto] = []
    nodes: list[onnx.NodeProto] = []
    x = INPUT_NAME
    for k, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
        last = k == len(sizes) - 2
        # He init for ReLU layers; a small last layer keeps tanh out of saturation.
        std = (0.1 if last else np.sqrt(2.0)) / np.sqrt(fan_in)
        w = (rng.standard_normal((fan_in, fan_out)) * std).astype(np.float32)
        b = (rng.standard_normal(fan_out) * 0.01).astype(np.float32)
        if last and nan_output:
            b[0] = np.nan
        inits += [numpy_helper.from_array(w, f"W{k}"), numpy_helper.from_array(b, f"b{k}")]
        y = f"h{k}"
        nodes.append(helper.make_node("Gemm", [x, f"W{k}", f"b{k}"], [y], name=f"gemm{k}"))
        x = y
        if not last:
            nodes.append(helper.make_node("Relu", [x], [f"r{k}"], name=f"relu{k}"))
            x = f"r{k}"
    if output_scale == 1.0:
        nodes.append(helper.make_node("Tanh", [x], [OUTPUT_NAME], name="tanh"))
    else:
        nodes.append(helper.make_node("Tanh", [x], ["t"], name="tanh"))
        inits.append(numpy_helper.from_array(np.array(output_scale, dtype=np.float32), "scale"))
        nodes.append(helper.make_node("Mul", ["t", "scale"], [OUTPUT_NAME], name="scale"))
    graph = helper.make_graph(
        nodes,
        "mlp_policy",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, [batch, n_obs])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, [batch, n_action])],
        initializer=inits,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], ir_version=IR_VERSION, producer_name="policy_store"
    )
    onnx.checker.check_model(model)
    return model


def write_mlp(path: str | Path, model: onnx.ModelProto) -> str:
    """Write the model and return its sha256."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(model.SerializeToString())
    return sha256_file(p)


def mlp_layers(model: onnx.ModelProto) -> list[tuple[NDArray[np.float32], NDArray[np.float32]]] | None:
    """(W, b) of each Gemm, when the graph is exactly the chain `mlp_model` builds; else None.

    Lets the benchmark rebuild the same network in torch without guessing.
    """
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    ops = [n.op_type for n in model.graph.node]
    n_gemm = ops.count("Gemm")
    if n_gemm < 1 or ops != ["Gemm", "Relu"] * (n_gemm - 1) + ["Gemm", "Tanh"]:
        return None
    layers = []
    for n in model.graph.node:
        if n.op_type != "Gemm":
            continue
        if any(a.name in ("transA", "transB") and a.i for a in n.attribute):
            return None
        if len(n.input) != 3 or n.input[1] not in inits or n.input[2] not in inits:
            return None
        layers.append((inits[n.input[1]].astype(np.float32), inits[n.input[2]].astype(np.float32)))
    return layers


def _file_count(n_entries: int, share_files: bool | int) -> int:
    if share_files is True:
        return 1
    if share_files is False or share_files <= 0:
        return n_entries
    return min(int(share_files), n_entries)


def build_archive(
    directory: str | Path,
    n_entries: int,
    layouts: LayoutsLike | None = None,
    hidden: Sequence[int] = (256, 256, 256),
    seed: int = 0,
    share_files: bool | int = False,
    nan_output: bool = False,
    *,
    id_prefix: str = "p",
    env_config_hash: str = "synthetic",
    algorithm: str = "synthetic-mlp",
    created_at: datetime | None = None,
    training: Mapping[str, Any] | None = None,
) -> Manifest:
    """Write `n_entries` entries (ONNX MLPs + `manifest.json`) into `directory`; return the manifest.

    share_files: False = one file per entry, True = one file for all, k = k files
    assigned round-robin (entries sharing a file differ only by their weights).
    """
    if n_entries < 1:
        raise ValueError("n_entries must be >= 1")
    root = Path(directory)
    root.mkdir(parents=True, exist_ok=True)
    lay = coerce_layouts(layouts) if layouts is not None else synthetic_layouts()
    rng = np.random.default_rng(seed)
    n_files = _file_count(n_entries, share_files)
    digests: list[tuple[str, str]] = []
    for k in range(n_files):
        name = f"policies/{id_prefix}{k:03d}.onnx"
        model = mlp_model(lay.observation.size, lay.action.size, hidden, rng, nan_output=nan_output)
        digests.append((name, write_mlp(root / name, model)))
    entries = []
    for i in range(n_entries):
        w = rng.dirichlet(np.ones(N_OBJECTIVES))
        w = w / w.sum()
        # Objectives loosely follow the weights, so utility mode has something to find.
        mean = 0.3 + 0.6 * w + rng.normal(0.0, 0.03, N_OBJECTIVES)
        file, digest = digests[i % n_files]
        entries.append(
            Entry(
                id=f"{id_prefix}{i:03d}",
                file=file,
                sha256=digest,
                weights=[float(x) for x in w],
                objectives=ObjectiveEstimate(
                    mean=[float(x) for x in mean], ci95=[float(x) for x in rng.uniform(0.005, 0.03, N_OBJECTIVES)]
                ),
                kpis={
                    "placements_per_hour": float(600 + 400 * w[0]),
                    "energy_per_placement_j": float(90 - 40 * w[2]),
                    "collisions": 0.0,
                },
                episodes=20,
            )
        )
    manifest = Manifest(
        schema_version=SCHEMA_VERSION,
        created_at=created_at or datetime.now(UTC),
        source_commit="synthetic",
        env_config_hash=env_config_hash,
        algorithm=algorithm,
        layouts=lay,
        entries=entries,
        training=dict(training or {"seed": seed, "hidden": list(hidden)}),
    )
    write_manifest(manifest, root)
    return manifest
