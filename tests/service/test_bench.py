"""The latency benchmark: its numpy floor computes what ONNX Runtime computes, and a short run reports."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from service.bench import (
    Load,
    _graph_program,
    _numpy_forward,
    format_table,
    inference_by_file,
    pick_targets,
    policy_file_sizes,
    summarise,
)
from tests.service.conftest import make_archive

DEFAULT_ARCHIVE = Path(__file__).resolve().parents[2] / "policy_store" / "default_archive"


def test_numpy_forward_matches_onnxruntime(tmp_path: Path) -> None:
    archive = make_archive(tmp_path / "a", 1)
    path = next((archive / "policies").glob("*.onnx"))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(3).uniform(-2, 2, size=(16, sess.get_inputs()[0].shape[1])).astype(np.float32)
    want = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    got = _numpy_forward(_graph_program(path))(x)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_numpy_forward_runs_the_trained_actor_graph(tmp_path: Path) -> None:
    """The trainer's actor is a DAG (a set-point branch on the weights plus a residual on the state)."""
    torch = pytest.importorskip("torch")
    from training.export import export_actor
    from training.nets import Actor

    torch.manual_seed(4)
    path = tmp_path / "actor.onnx"
    export_actor(Actor(), path)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(4).uniform(0, 1, size=(8, sess.get_inputs()[0].shape[1])).astype(np.float32)
    want = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    np.testing.assert_allclose(_numpy_forward(_graph_program(path))(x), want, atol=1e-5)


def test_numpy_forward_runs_a_constant_set_point_graph() -> None:
    """The default archive's set points are exported as constants (Shape, Concat, Expand)."""
    path = sorted(DEFAULT_ARCHIVE.glob("*.onnx"))[0]
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 5):
        x = np.random.default_rng(5).uniform(0, 1, size=(batch, sess.get_inputs()[0].shape[1])).astype(np.float32)
        want = sess.run(None, {sess.get_inputs()[0].name: x})[0]
        got = _numpy_forward(_graph_program(path))(x)
        assert got.shape == want.shape == (batch, 5)
        np.testing.assert_allclose(got, want, atol=1e-7)


def test_summarise_percentiles() -> None:
    s = summarise(np.arange(1, 1001) / 1000.0)  # 1 ms .. 1000 ms
    assert s["n"] == 1000
    assert s["max"] == 1000.0
    assert abs(s["p50"] - 500.5) < 1e-9
    assert 990 < s["p99"] < 991
    assert summarise([]) == {"n": 0}


def test_switch_targets_put_the_largest_policy_file_in_the_loop() -> None:
    entries = [
        {"id": "e0", "file": "a.onnx"},
        {"id": "e1", "file": "a.onnx"},
        {"id": "e2", "file": "b.onnx"},
        {"id": "e3", "file": "big.onnx"},
        {"id": "e4", "file": "c.onnx"},
        {"id": "e5", "file": "big.onnx"},
    ]
    picked = [e["id"] for e in pick_targets(entries, {"a.onnx": 10, "b.onnx": 10, "c.onnx": 10, "big.onnx": 600})]
    assert picked == ["e3", "e0", "e2", "e4"]  # distinct files, the largest first, then archive order
    # Fewer distinct files than targets: the rest are other entries, still four distinct ones.
    two = [{"id": f"e{i}", "file": "a.onnx" if i % 2 else "b.onnx"} for i in range(5)]
    assert [e["id"] for e in pick_targets(two, {})] == ["e0", "e1", "e2", "e3"]
    with pytest.raises(RuntimeError, match="at least 4 entries"):
        pick_targets(two[:3], {})


def test_file_sizes_are_keyed_as_the_manifest_names_files() -> None:
    manifest = json.loads((DEFAULT_ARCHIVE / "manifest.json").read_text())
    files = {e["file"] for e in manifest["entries"]}
    sizes = policy_file_sizes(DEFAULT_ARCHIVE)
    assert files <= set(sizes)
    assert all(sizes[f] == (DEFAULT_ARCHIVE / f).stat().st_size > 0 for f in files)


def test_in_loop_inference_is_split_by_the_entry_that_ran_each_tick() -> None:
    load = Load(first_entry="const", files={"const": "c.onnx", "actor": "actor.onnx", "const2": "c.onnx"})
    nan = float("nan")
    # Ticks 10..17; the policy decided on every other tick. A switch to the actor's entry
    # takes effect at tick 12, and back to a constant at tick 16.
    inference = [1.0, nan, 5.0, nan, 5.0, nan, 2.0, nan]
    load.ticks = [(3.0, 0.0, v) for v in inference]
    load.tick_ids = list(range(10, 18))
    load.switched_to = [(16, "const2"), (12, "actor")]  # as the collector may read them: any order
    split = inference_by_file(load)
    assert set(split) == {"c.onnx", "actor.onnx"}
    np.testing.assert_array_equal(split["actor.onnx"], [5.0, 5.0])
    np.testing.assert_array_equal(split["c.onnx"], [1.0, 2.0])


def test_short_run_reports_every_series(tmp_path: Path) -> None:
    archive = make_archive(tmp_path / "a", 8)
    out = tmp_path / "lat.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "apo_morl",
            "bench",
            "latency",
            "--archive",
            str(archive),
            "--duration",
            "6",
            "--warmup",
            "1",
            "--subscribers",
            "2",
            "--rate",
            "10",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert "switch, OPC UA" in r.stdout and "missed deadlines" in r.stdout
    res = json.loads(out.read_text())
    assert res["inference_ms"]["onnxruntime"]["n"] == 20_000
    # Every deciding tick is attributed to the file of the entry that ran it.
    by_file = res["tick_inference_by_file_ms"]
    assert len(by_file) >= 2, by_file
    assert sum(s["n"] for s in by_file.values()) == res["tick_inference_ms"]["n"]
    assert res["tick_compute_ms"]["n"] >= 80  # about 120 ticks in 6 s
    assert res["switch_rest_ms"]["n"] >= 3 and res["switch_opcua_ms"]["n"] >= 3
    assert 0 < res["switch_rest_ms"]["max"] < 1000
    assert res["rest_request_ms"]["n"] >= 50 and res["rest_errors"] == 0
    assert len(res["opcua_notifications_per_subscriber"]) == 2
    assert min(res["opcua_notifications_per_subscriber"]) > 50
    assert 50 < res["rss_mb"]["max"] < 2048
    assert "inference, ONNX Runtime" in format_table(res)
