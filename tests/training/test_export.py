"""ONNX export: torch and ONNX Runtime agree, and the manifest round-trips into the policy store."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from policy_store.manifest import read_manifest, write_manifest
from sim_client import layout
from training.export import export_actor, export_run, manifest_layouts, parity, random_observations
from training.nets import Actor


def _fake_run(run_dir: Path, n_snapshots: int = 2) -> None:
    torch.manual_seed(0)
    snapshots, rows = {}, []
    rng = np.random.default_rng(0)
    for sid in range(n_snapshots):
        actor = Actor()
        snapshots[sid * 10] = actor.state_dict()
        for _ in range(3):
            w = rng.dirichlet(np.ones(6))
            rows.append(
                {
                    "snapshot": sid * 10,
                    "weights": w.tolist(),
                    "mean": rng.uniform(0, 1, 6).tolist(),
                    "ci95": rng.uniform(0, 0.05, 6).tolist(),
                    "kpis": {"cycle_time_s": 3.9, "x": None},
                    "episodes": 2,
                    "episode": sid * 10,
                }
            )
    torch.save(snapshots, run_dir / "snapshots.pt")
    summary = {
        "algorithm": "apo-morl",
        "config": {"actor_hidden": [256, 256, 256]},
        "episodes": 20,
        "ticks": 26000,
        "wall_s": 100.0,
        "archive": rows,
        "cell_config_hash": "abc123",
        "final_archive_hv": 0.1,
    }
    (run_dir / "run.json").write_text(json.dumps(summary))


def test_exported_graph_matches_torch_on_random_observations(tmp_path: Path) -> None:
    torch.manual_seed(3)
    actor = Actor()
    path = tmp_path / "p.onnx"
    export_actor(actor, path)
    assert parity(actor, path, n=1000) <= 1e-5
    import onnx

    model = onnx.load(str(path))
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    inp, out = model.graph.input[0], model.graph.output[0]
    assert inp.name == "obs" and out.name == "action"
    assert inp.type.tensor_type.shape.dim[1].dim_value == layout.OBSERVATION.size
    assert out.type.tensor_type.shape.dim[1].dim_value == layout.ACTION.size


def test_a_constant_actor_is_exported_as_its_constant(tmp_path: Path) -> None:
    import onnx
    import onnxruntime as ort

    action = np.linspace(-0.6, 0.6, layout.ACTION.size)
    actor = Actor().make_constant(action)
    assert actor.is_constant() and not Actor(prior=np.zeros(layout.ACTION.size)).is_constant()
    path = tmp_path / "c.onnx"
    export_actor(actor, path)
    assert parity(actor, path, n=1000) <= 1e-6  # against the whole actor, not the folded module
    model = onnx.load(str(path))
    assert not any(n.op_type in ("Gemm", "MatMul") for n in model.graph.node)
    assert model.graph.output[0].type.tensor_type.shape.dim[1].dim_value == layout.ACTION.size
    sess = ort.InferenceSession(str(path))
    for batch in (1, 7):
        out = sess.run(["action"], {"obs": random_observations(batch)})[0]
        np.testing.assert_allclose(out, np.tile(action, (batch, 1)), atol=1e-6)


def test_actions_are_bounded_inside_the_graph(tmp_path: Path) -> None:
    import onnxruntime as ort

    actor = Actor()
    with torch.no_grad():
        for p in actor.parameters():
            p.mul_(50.0)  # saturate the tanh
    export_actor(actor, tmp_path / "p.onnx")
    sess = ort.InferenceSession(str(tmp_path / "p.onnx"))
    out = sess.run(["action"], {"obs": random_observations(200)})[0]
    assert np.all(np.abs(out) <= 1.0)


def test_export_run_writes_a_valid_archive(tmp_path: Path) -> None:
    run, arch = tmp_path / "run", tmp_path / "archive"
    run.mkdir()
    _fake_run(run)
    manifest = export_run(run, arch)
    files = {e.file for e in manifest.entries}
    assert len(manifest.entries) == 6 and len(files) == 2  # entries share a snapshot's file
    assert manifest.training["parity_max_abs_error"] <= 1e-5
    again = read_manifest(arch / "manifest.json")
    assert again == manifest
    write_manifest(again, tmp_path / "copy.json")
    assert read_manifest(tmp_path / "copy.json") == manifest
    from policy_store.store import PolicyStore

    store = PolicyStore(manifest_layouts(), expected_config_hash="abc123")
    store.load(arch)
    assert len(store.active.entries) == 6


def test_export_refuses_an_empty_archive(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"archive": [], "config": {}}))
    torch.save({}, run / "snapshots.pt")
    with pytest.raises(ValueError, match="empty Pareto archive"):
        export_run(run, tmp_path / "out")


#: A set point with a component at its bound, as the race often finds (5 of the default
#: archive's 8 distinct set points of 2026-12-24 sit at -1 in one component).
AT_BOUND = np.array([0.37358540296554565, -0.7492097, -0.39502242, -1.0, -0.7872884], dtype=np.float32)


def test_a_set_point_at_a_bound_is_exported_exactly(tmp_path: Path) -> None:
    import onnxruntime as ort

    actor = Actor().make_constant(AT_BOUND.astype(np.float64))
    path = tmp_path / "c.onnx"
    export_actor(actor, path)  # from the actor alone: its prior stops short of the bound
    short = ort.InferenceSession(str(path)).run(["action"], {"obs": random_observations(1)})[0][0]
    assert short[3] == pytest.approx(-0.999, abs=1e-6)
    export_actor(actor, path, AT_BOUND)
    exact = ort.InferenceSession(str(path)).run(["action"], {"obs": random_observations(3)})[0]
    np.testing.assert_array_equal(exact, np.tile(AT_BOUND, (3, 1)))
    assert parity(actor, path, n=100, setpoint=AT_BOUND) == 0.0


def test_a_set_point_that_is_not_the_snapshot_is_refused(tmp_path: Path) -> None:
    actor = Actor().make_constant(AT_BOUND.astype(np.float64))
    with pytest.raises(ValueError, match=r"set point is 0\.1 from the snapshot's constant"):
        export_actor(actor, tmp_path / "c.onnx", AT_BOUND + np.float32(0.1) * (np.arange(5) == 0))
    with pytest.raises(ValueError, match="depends on its observation"):
        export_actor(Actor(), tmp_path / "a.onnx", AT_BOUND)


def test_export_run_deploys_the_set_point_the_race_ran(tmp_path: Path) -> None:
    """The entry the service loads scores, seed for seed, what the trainer's race and certification
    scored for that set point (training.selection_pool.run_one on ("constant", action))."""
    from policy_store.archive import LoadedArchive
    from policy_store.store import PolicyStore
    from sim_client.cell import Cell
    from sim_client.config import CellConfig
    from training.evaluate import run_episodes
    from training.selection_pool import run_one

    run, arch = tmp_path / "run", tmp_path / "archive"
    run.mkdir()
    w = np.full(6, 1 / 6)
    torch.save({7: Actor().make_constant(AT_BOUND.astype(np.float64)).state_dict()}, run / "snapshots.pt")
    row = {"snapshot": 7, "weights": w.tolist(), "mean": [0.5] * 6, "ci95": [0.01] * 6, "kpis": {}, "episodes": 30}
    summary = {
        "algorithm": "apo-morl",
        "config": {"actor_hidden": [256, 256, 256]},
        "episodes": 1,
        "ticks": 1,
        "wall_s": 1.0,
        "archive": [row],
        "constants": {"7": AT_BOUND.tolist()},
        "cell_config_hash": CellConfig().config_hash(),
    }
    (run / "run.json").write_text(json.dumps(summary))
    export_run(run, arch)
    store = PolicyStore(manifest_layouts(), expected_config_hash=CellConfig().config_hash())
    loaded = store.load(arch)
    assert isinstance(loaded, LoadedArchive)  # a store with sessions: its entries can act
    entry = loaded.entries[0]
    np.testing.assert_array_equal(entry.act_raw(random_observations(1)[0]), AT_BOUND)
    seed = 20_010
    raced = run_one(("constant", AT_BOUND), w, seed, Cell(CellConfig()))
    ((deployed, kpis),) = run_episodes(entry, entry.weights, [seed], Cell(CellConfig()))
    np.testing.assert_array_equal(deployed, raced[0])
    assert kpis["collisions"] == raced[1]["collisions"]
